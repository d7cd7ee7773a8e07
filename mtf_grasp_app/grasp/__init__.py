"""The grasp core: rectangles, targets, decoding, the metric, training, model files and networks.

No Flower import here: the apps and commands build on it, never the other way round.
"""

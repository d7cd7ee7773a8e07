"""quickstart-mtf: MTF-Grasp's multi-tier strategy in a small Flower / PyTorch app."""

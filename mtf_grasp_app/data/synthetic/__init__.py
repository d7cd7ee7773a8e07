"""The built-in synthetic grasp dataset, in Cornell's own on-disk layout.

Every command's default data: no download, deterministic for a seed, readable by
:func:`~mtf_grasp_app.data.cornell.read_cornell` (object ids from its ``z.txt``) and
:func:`~mtf_grasp_app.data.categories.read_categories_csv` (its ``categories.csv``).

Modules: :mod:`.objects` (the seven object families and their grasps), :mod:`.scene` (which
objects, and each view rendered), :mod:`.writer` (the files, and the cached default set).

Scene model (``docs/data.md`` has the figures)
----------------------------------------------
* A camera looks down on a table 0.5-0.7 m away; the table plane is tilted a little, its colour
  texture is one of a dozen backgrounds (wood, cloth, speckled, plain), lit with a gradient.
* One object per image, from a family proper to its class (the paper's 7 Cornell classes):
  wearables (shoe, glasses, cap, watch), tools (screwdriver, hammer, stapler, scissors, pen),
  bottles and boxes (box, lying bottle, upright can), kitchen items (mug, pan, spoon, bowl),
  bathroom items (soap bar, toothbrush, hairbrush, tube), eatery (round fruit, banana, ellipsoid
  fruit, carrot), others (irregular blobs). Objects are unions of analytic parts (rectangles,
  super-ellipses, rings, blobs), each with a height profile (flat, cylinder, dome), raised a few cm
  above the table in depth, Lambert-shaded in colour, casting a soft shadow.
* 2-5 consecutive images are views of one object (random pose, mirror, position near the image
  centre, small scale change, new table tilt and light), as in Cornell.
* Positive rectangles follow from the geometry: the closing axis crosses a graspable part (a
  handle, a rim, a body narrower than the gripper), the opening is the part's measured chord
  times 1.15-1.35 plus a few pixels; 3-10 per image, drawn from 6-14 per object, with a little
  annotation jitter (generator version 2 adds each labelled round rim's grasps all around it:
  :func:`~.scene.render_view`). Negatives: a positive turned 90 degrees with too small an opening, turned
  35-55 degrees, or moved off the object.
* Depth noise (Gaussian, 0.25 mm) and quantisation to 2^-10 m (0.98 mm), colour sensor noise.

Files: ``NN/pcdXXXXr.png`` (640x480 RGB), ``NN/pcdXXXXd.tiff`` (480x640 float32 metres, LZW with
the floating-point predictor), ``NN/pcdXXXXcpos.txt`` / ``cneg.txt`` (Cornell's CRLF text),
``z.txt`` (one line per rectangle: image id, object id, description, background id),
``categories.csv`` and ``synthetic.json`` (seed, generator version, class counts).

Sizes: the default set is the paper's 885 images; :func:`class_counts_for_images` splits any
number of images (7 to 9 900) over the classes in the same proportions, and
:func:`ensure_synthetic` caches each size and seed in its own folder.
"""

from mtf_grasp_app.data.synthetic.objects import MAX_OPENING
from mtf_grasp_app.data.synthetic.scene import (
    DEFAULT_GENERATOR_VERSION,
    GENERATOR_VERSIONS,
    IMAGE_SHAPE,
    MAX_IMAGES,
    SyntheticView,
    class_counts_for_images,
    iter_synthetic_views,
    scaled_class_counts,
)
from mtf_grasp_app.data.synthetic.writer import (
    DEFAULT_IMAGES,
    ensure_synthetic,
    generate_synthetic,
    synthetic_cache_folder,
)

__all__ = [
    "DEFAULT_GENERATOR_VERSION",
    "DEFAULT_IMAGES",
    "GENERATOR_VERSIONS",
    "IMAGE_SHAPE",
    "MAX_IMAGES",
    "MAX_OPENING",
    "SyntheticView",
    "class_counts_for_images",
    "ensure_synthetic",
    "generate_synthetic",
    "iter_synthetic_views",
    "scaled_class_counts",
    "synthetic_cache_folder",
]

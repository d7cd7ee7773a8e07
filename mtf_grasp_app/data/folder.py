"""A robot's own RGB-D recordings: the ``"folder"`` dataset.

Layout read (see ``docs/own-data.md``)::

    root/<name>_rgb.png                 colour image (PNG)
    root/<name>_depth.png               depth, one of: a 16-bit PNG of millimetres (0 = no reading),
    root/<name>_depth.tiff (or .tif)      a float TIFF of metres,
    root/<name>_depth.npy                 a float (H, W) array of metres
    root/<name>_grasps.cornell.txt      grasps, one of: Cornell rectangles (4 lines ``x y`` each),
    root/<name>_grasps.jacquard.txt       Jacquard lines ``x;y;theta_deg;opening;jaw``
    root/categories.csv                 optional, ``sample_id,category`` (sample id = ``<name>``)

* A sample is a ``<name>_rgb.png`` at any depth under ``root`` (linked folders followed, each real
  folder read once); its depth and grasp files lie beside it: exactly one of each.
* Its sample id is ``<name>``, unique under ``root``. Its object id is the name of the folder holding it
  (one folder per object keeps an object's views on one side of an object-wise split, and
  ``monday/mug`` and ``tuesday/mug`` are one object), or ``<name>`` itself directly in ``root``.
* The grasp format is in the file name because the two formats cannot be told apart reliably by their
  numbers; a bare ``<name>_grasps.txt`` is refused with that hint. Rectangles with NaN, or off the image,
  are left out with a warning (as in Cornell's reader); a sample left with none is left out with a warning.
* Depth units follow the file type (:func:`~mtf_grasp_app.data.images.read_depth`): a 16-bit PNG is
  divided by 1000, so the same scene saved as a Cornell metre TIFF or as a millimetre PNG gives the
  network the same input to the PNG's 0.5 mm rounding.

Images are preprocessed as Cornell's: a ``crop-size`` square centred on the grasps, resized to
``image-size``.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np

from mtf_grasp_app.data.annotations import png_shape
from mtf_grasp_app.data.cornell import read_rectangles
from mtf_grasp_app.data.images import DEPTH_SUFFIXES
from mtf_grasp_app.data.jacquard import read_jacquard_grasps
from mtf_grasp_app.data.samples import SampleFiles
from mtf_grasp_app.data.walk import walk_files
from mtf_grasp_app.errors import DataError

__all__ = ["GRASP_SUFFIXES", "find_folder_images", "read_folder", "read_folder_sample"]

logger = logging.getLogger(__name__)

#: Grasp file name endings and the format each holds.
GRASP_SUFFIXES = {"_grasps.cornell.txt": "cornell", "_grasps.jacquard.txt": "jacquard"}

_RGB_NAME = re.compile(r"^(?P<name>.+)_rgb\.png$")
# The files of a sample other than its RGB image; one without an RGB image beside it is reported.
_PART_NAME = re.compile(r"^(?P<name>.+)_(depth\.(png|tiff|tif|npy)|grasps(\.cornell|\.jacquard)?\.txt)$")


def find_folder_images(root: Path) -> dict[str, Path]:
    """``sample id -> <name>_rgb.png`` under ``root`` (any depth, linked folders followed), sorted by id.

    A depth or grasp file without its ``<name>_rgb.png`` is ignored with a warning.

    Raises
    ------
    DataError
        A name appears twice, or there is no ``*_rgb.png`` at all.
    """
    root = Path(root)
    files = walk_files(root)
    rgb_paths: dict[str, Path] = {}
    for path in files:
        match = _RGB_NAME.match(path.name)
        if match is None:
            continue
        name = match.group("name")
        if name in rgb_paths:
            raise DataError(f"sample {name} appears twice: {rgb_paths[name]} and {path}; names must be unique "
                             f"under {root}")
        rgb_paths[name] = path
    if not rgb_paths:
        raise DataError(f"no robot-folder images (<name>_rgb.png) found under {root}")
    images = set(rgb_paths.values())
    for path in files:
        match = _PART_NAME.match(path.name)
        if match is not None and path.parent / f"{match.group('name')}_rgb.png" not in images:
            logger.warning("%s: no %s_rgb.png beside it; file ignored", path, match.group("name"))
    return dict(sorted(rgb_paths.items()))


def _one_file(rgb_path: Path, name: str, endings: list[str], what: str, hint: str) -> Path:
    """The one existing ``<name><ending>`` beside ``rgb_path``.

    Raises
    ------
    FileNotFoundError
        None exists (the message lists the names tried and ``hint``).
    DataError
        More than one exists.
    """
    folder = rgb_path.parent
    present = [folder / f"{name}{ending}" for ending in endings if (folder / f"{name}{ending}").is_file()]
    if len(present) > 1:
        raise DataError(f"sample {name}: {len(present)} {what} files ({', '.join(str(p) for p in present)}); "
                         f"keep one")
    if not present:
        tried = ", ".join(f"{name}{ending}" for ending in endings)
        raise FileNotFoundError(f"sample {name}: no {what} file beside {rgb_path} (one of {tried}){hint}")
    return present[0]


def _read_grasps(path: Path, image_shape: tuple[int, int] | None) -> np.ndarray:
    """The usable rectangles of a grasp file in the format its name gives, NaN ones warned about."""
    if path.name.endswith("_grasps.jacquard.txt"):
        return read_jacquard_grasps(path, image_shape)
    rectangles, n_nan = read_rectangles(path, image_shape)
    if n_nan:
        logger.warning("%s: skipped %d rectangle(s) containing NaN", path, n_nan)
    return rectangles


def read_folder_sample(sample_id: str, rgb_path: Path, root: Path) -> SampleFiles | None:
    """The record of one image (its grasp file read), or None (with a warning) when no grasp is usable.

    Raises
    ------
    FileNotFoundError
        Its depth or grasp file is missing.
    DataError
        Two depth or two grasp files, or a malformed grasp file (the message names the file and line).
    """
    rgb_path = Path(rgb_path)
    depth_path = _one_file(rgb_path, sample_id, [f"_depth{suffix}" for suffix in DEPTH_SUFFIXES], "depth", "")
    bare = rgb_path.parent / f"{sample_id}_grasps.txt"
    hint = (f"; {bare.name} is there, but its format is not in its name: rename it {sample_id}_grasps.cornell.txt "
            f"(4 corner lines 'x y' per rectangle) or {sample_id}_grasps.jacquard.txt (lines "
            f"'x;y;theta;opening;jaw')" if bare.is_file() else "")
    grasp_path = _one_file(rgb_path, sample_id, list(GRASP_SUFFIXES), "grasp", hint)
    grasps = _read_grasps(grasp_path, png_shape(rgb_path))
    if len(grasps) == 0:
        logger.warning("%s: no usable grasp, sample %s left out", grasp_path, sample_id)
        return None
    object_id = sample_id if rgb_path.parent == Path(root) else rgb_path.parent.name
    return SampleFiles(sample_id=sample_id, rgb_path=rgb_path, depth_path=depth_path, grasps=grasps,
                       object_id=object_id)


def read_folder(root: Path) -> list[SampleFiles]:
    """Index a robot's folder of recordings (the layout above).

    Returns
    -------
    list of SampleFiles
        Sorted by sample id. Samples without a usable grasp are left out with a warning.

    Raises
    ------
    FileNotFoundError
        ``root``, or a sample's depth or grasp file, is missing.
    DataError
        No ``*_rgb.png``, a name appears twice, a sample has two depth or grasp files, or a grasp file
        is malformed.
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"robot data folder not found: {root}")
    records = []
    rgb_paths = find_folder_images(root)
    for sample_id, rgb_path in rgb_paths.items():
        record = read_folder_sample(sample_id, rgb_path, root)
        if record is not None:
            records.append(record)
    left_out = len(rgb_paths) - len(records)
    logger.info("robot folder %s: %d sample(s)%s", root, len(records),
                f", {left_out} left out without a usable grasp" if left_out else "")
    return records

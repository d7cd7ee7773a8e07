"""Jacquard dataset reader.

Layout read (see ``docs/data.md``)::

    root/<shapenet-id>/<k>_<shapenet-id>_RGB.png             1024x1024 colour
    root/<shapenet-id>/<k>_<shapenet-id>_perfect_depth.tiff  float32 metres, LZW
    root/<shapenet-id>/<k>_<shapenet-id>_stereo_depth.tiff   float32 metres, -1 = missing
    root/<shapenet-id>/<k>_<shapenet-id>_mask.png            object mask (not read)
    root/<shapenet-id>/<k>_<shapenet-id>_grasps.txt          x;y;theta_deg;opening;jaw per line

``x`` is the column, ``y`` the row, ``theta`` in degrees measured with the image's downward y axis,
i.e. clockwise on screen; our :class:`~mtf_grasp_app.grasp.geometry.Grasp` angle is counter-clockwise on
screen, hence ``angle = -radians(theta)``. ``opening`` is the gripper opening (our ``length``),
``jaw`` the jaw size (our ``width``). Each (x, y, theta, opening) appears once per jaw size; every
line is kept as its own ground-truth rectangle; a line that cannot lie on the view's image
(centre off it, or longer than its diagonal) is left out with a warning.

An object folder may be a symbolic link (``root/<shapenet-id> -> /disks/jacquard/<shapenet-id>``), and
so may ``root`` itself: the views are one folder below ``root``, so there is no link cycle to guard.
"""

from __future__ import annotations

import logging
import math
import re
from pathlib import Path

import numpy as np

from mtf_grasp_app.data.annotations import drawable_in_image, png_shape, warn_left_out
from mtf_grasp_app.data.samples import SampleFiles
from mtf_grasp_app.errors import DataError
from mtf_grasp_app.grasp.geometry import Grasp, wrap_angle

__all__ = ["find_jacquard_views", "jacquard_line_to_grasp", "read_jacquard", "read_jacquard_grasps",
           "read_jacquard_view"]

logger = logging.getLogger(__name__)

_GRASPS_NAME = re.compile(r"^(\d+)_(.+)_grasps\.txt$")
_DEPTH_KINDS = ("perfect", "stereo")


def jacquard_line_to_grasp(x: float, y: float, theta_deg: float, opening: float, jaw: float) -> Grasp:
    """Convert one Jacquard annotation to our :class:`Grasp` (angle counter-clockwise on screen)."""
    return Grasp(
        x=float(x),
        y=float(y),
        angle=float(wrap_angle(-math.radians(theta_deg))),
        length=float(opening),
        width=float(jaw),
    )


def read_jacquard_grasps(path: Path, image_shape: tuple[int, int] | None = None) -> np.ndarray:
    """Read a Jacquard ``grasps.txt`` into rectangle corners ``(N, 4, 2)`` float32.

    Parameters
    ----------
    path : Path
        The grasp file.
    image_shape : (rows, columns), optional
        The view's image size: grasps that cannot lie on it (centre off the image, or longer than
        its diagonal, e.g. ``x = 1e30``) are left out with a warning naming the file and lines.

    Raises
    ------
    FileNotFoundError
        ``path`` does not exist.
    ValueError
        A line is not five ``;``-separated finite numbers (the message names the file and the
        1-based line number).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Jacquard grasp file not found: {path}")
    corners: list[np.ndarray] = []
    line_numbers: list[int] = []
    text = path.read_bytes().decode("ascii", errors="replace")
    for line_number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        fields = line.strip().split(";")
        try:
            values = [float(field) for field in fields]
        except ValueError:
            values = []
        if len(values) != 5 or not all(math.isfinite(v) for v in values):
            # what is wrong, never the line itself (a message may travel to whoever submitted the run)
            problem = (f"{len(fields)} field(s)" if len(fields) != 5 else
                       "a field that is not a number" if not values else "a number that is not finite")
            raise DataError(
                f"{path}:{line_number}: expected 'x;y;theta_deg;opening;jaw' (5 finite numbers), got {problem}"
            )
        corners.append(jacquard_line_to_grasp(*values).corners())
        line_numbers.append(line_number)
    if not corners:
        return np.zeros((0, 4, 2), dtype=np.float32)
    stacked = np.stack(corners)
    if image_shape is not None:
        keep = drawable_in_image(stacked, image_shape)
        warn_left_out(path, [n for n, k in zip(line_numbers, keep, strict=True) if not k], image_shape)
        stacked = stacked[keep]
    return stacked.astype(np.float32)


def read_jacquard(root: Path, depth: str = "perfect") -> list[SampleFiles]:
    """Index a Jacquard dataset (or a part of it).

    Parameters
    ----------
    root : Path
        Folder holding one sub-folder per ShapeNet object id.
    depth : {"perfect", "stereo"}
        Which depth image each record points at. Stereo depth's missing pixels (-1) are inpainted
        by :func:`~mtf_grasp_app.data.images.load_rgbd`.

    Returns
    -------
    list of SampleFiles
        One per view, ``sample_id = "<k>_<shapenet-id>"``, ``object_id = <shapenet-id>``, sorted by
        object id, then view number. A view whose grasp file holds no grasp is left out with a warning.

    Raises
    ------
    FileNotFoundError
        ``root`` or a view's RGB / depth file is missing.
    ValueError
        ``depth`` is not a known kind, no ``*_grasps.txt`` is found, or a grasp file is malformed.
    """
    if depth not in _DEPTH_KINDS:
        raise ValueError(f"depth must be one of {', '.join(_DEPTH_KINDS)}, got {depth!r}")
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"Jacquard dataset folder not found: {root}")
    records: list[SampleFiles] = []
    left_out = 0
    for grasp_path, view, object_id in find_jacquard_views(root):
        record = read_jacquard_view(grasp_path, view, object_id, depth)
        if record is None:
            left_out += 1
        else:
            records.append(record)
    # Views of one object stay together, numbered views in numeric order ("2_" before "10_").
    records.sort(key=lambda record: (record.object_id, int(record.sample_id.split("_", 1)[0])))
    if left_out:
        logger.info("Jacquard %s: %d view(s), %s depth, %d left out without grasps",
                    root, len(records), depth, left_out)
    else:
        logger.info("Jacquard %s: %d view(s), %s depth", root, len(records), depth)
    return records


def find_jacquard_views(root: Path) -> list[tuple[Path, str, str]]:
    """``(grasp file, view, object id)`` of every view under ``root``, sorted by grasp file.

    The grasp files are ``root/<id>/<k>_<id>_grasps.txt``; ``root/<id>`` may be a linked folder (a
    one-level glob follows links). A file whose id is not its folder's is ignored with a warning.

    Raises
    ------
    ValueError
        No such grasp file under ``root``.
    """
    views = [(grasp_path, *ids) for grasp_path in sorted(Path(root).glob("*/*_grasps.txt"))
             if (ids := _view_ids(grasp_path)) is not None]
    if not views:
        raise DataError(f"no Jacquard grasp files (<root>/<id>/<k>_<id>_grasps.txt) under {root}")
    return views


def _view_ids(grasp_path: Path) -> tuple[str, str] | None:
    """``(view, object id)`` from a ``<k>_<id>_grasps.txt`` name.

    None when the name is no view's, or (with a warning) when its id is not its folder's.
    """
    match = _GRASPS_NAME.match(grasp_path.name)
    if match is None:
        return None
    view, object_id = match.group(1), match.group(2)
    if object_id != grasp_path.parent.name:
        logger.warning("%s: object id differs from its folder name, file ignored", grasp_path)
        return None
    return view, object_id


def read_jacquard_view(grasp_path: Path, view: str, object_id: str, depth: str = "perfect") -> SampleFiles | None:
    """The record of one view (its grasp file read), or None (warned) when its grasp file holds no grasp.

    Raises
    ------
    FileNotFoundError
        The view's RGB or depth image is missing.
    ValueError
        Its grasp file is malformed (the message names the file and line).
    """
    stem = grasp_path.parent / f"{view}_{object_id}"
    rgb_path = Path(f"{stem}_RGB.png")
    depth_path = Path(f"{stem}_{depth}_depth.tiff")
    for needed in (rgb_path, depth_path):
        if not needed.is_file():
            raise FileNotFoundError(f"Jacquard view {view}_{object_id}: {needed} not found")
    grasps = read_jacquard_grasps(grasp_path, png_shape(rgb_path))
    if len(grasps) == 0:
        logger.warning("%s: no grasp, view left out", grasp_path)
        return None
    return SampleFiles(
        sample_id=f"{view}_{object_id}",
        rgb_path=rgb_path,
        depth_path=depth_path,
        grasps=grasps,
        object_id=object_id,
    )

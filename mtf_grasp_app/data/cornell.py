"""Cornell Grasping Dataset reader (and of anything in its layout, e.g. the synthetic dataset).

Layout read (see ``docs/data.md``)::

    root/01/pcd0100r.png        RGB, 640x480
    root/01/pcd0100d.tiff       depth, float32 metres (optional: else the point cloud below)
    root/01/pcd0100.txt         point cloud, PCD v0.7 ASCII (used only when the TIFF is absent)
    root/01/pcd0100cpos.txt     positive rectangles, 4 lines ``x y`` each
    root/01/pcd0100cneg.txt     negative rectangles (not read: the reference pipelines ignore them)
    root/z.txt                  optional, Cornell's per-rectangle object table (object ids)
    root/backgrounds/...        ignored

Images are found by the name ``pcdXXXXr.png`` in any sub-folder of ``root``, linked folders
included (:func:`~mtf_grasp_app.data.walk.walk_files`: ``root/01 -> /disks/cornell/01`` is read, a link
cycle is not followed round).
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np

from mtf_grasp_app.data.annotations import drawable_in_image, png_shape, warn_left_out
from mtf_grasp_app.data.categories import object_ids_from_z_txt
from mtf_grasp_app.data.samples import SampleFiles
from mtf_grasp_app.data.walk import walk_files
from mtf_grasp_app.errors import DataError

__all__ = ["find_cornell_images", "read_cornell", "read_cornell_sample", "read_rectangles"]

logger = logging.getLogger(__name__)

_RGB_NAME = re.compile(r"^pcd(\d{4})r\.png$")
_IGNORED_FOLDERS = {"backgrounds"}


def read_rectangles(path: Path, image_shape: tuple[int, int] | None = None) -> tuple[np.ndarray, int]:
    """Read a Cornell rectangle file (``cpos.txt`` / ``cneg.txt``).

    Four lines per rectangle, each ``x y`` (column, row; floats). CRLF line endings, trailing
    spaces and blank lines are accepted. A rectangle with a NaN (or infinite) coordinate is skipped
    and counted. With ``image_shape`` ``(rows, columns)``, a finite rectangle that cannot lie on
    that image (centre off it, or a side longer than its diagonal) is left out with a warning that
    names the file and the rectangle's first line.

    Returns
    -------
    rectangles : np.ndarray
        ``(N, 4, 2)`` float32, the usable rectangles in file order.
    n_skipped : int
        Rectangles left out because they contain NaN.

    Raises
    ------
    FileNotFoundError
        ``path`` does not exist.
    ValueError
        A line is not two numbers, or the number of lines is not a multiple of 4 (the message names
        the file and the 1-based line number).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"rectangle file not found: {path}")
    text = path.read_bytes().decode("ascii", errors="replace")
    points: list[tuple[float, float]] = []
    line_numbers: list[int] = []
    for line_number, line in enumerate(text.splitlines(), start=1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) != 2:
            raise DataError(f"{path}:{line_number}: expected 'x y', got {len(parts)} field(s)")
        try:
            x, y = float(parts[0]), float(parts[1])
        except ValueError:
            raise DataError(
                f"{path}:{line_number}: expected two numbers 'x y', got a field that is not a number"
            ) from None
        points.append((x, y))
        line_numbers.append(line_number)
    if len(points) % 4:
        first_incomplete = line_numbers[len(points) - len(points) % 4]
        raise DataError(
            f"{path}:{first_incomplete}: incomplete rectangle ({len(points) % 4} of 4 corner lines);"
            f" the file has {len(points)} corner lines, not a multiple of 4"
        )
    corners = np.asarray(points, dtype=np.float64).reshape(-1, 4, 2)
    finite = np.isfinite(corners).all(axis=(1, 2))
    usable = finite
    if image_shape is not None:
        usable = finite & drawable_in_image(corners, image_shape)
        off_image = finite & ~usable
        warn_left_out(path, [line_numbers[4 * i] for i in np.flatnonzero(off_image)], image_shape)
    return corners[usable].astype(np.float32), int((~finite).sum())


def read_cornell(root: Path, z_txt: Path | None = None) -> list[SampleFiles]:
    """Index a dataset in Cornell's layout.

    Parameters
    ----------
    root : Path
        Dataset folder (holding ``01/``, ``02/``, ...).
    z_txt : Path, optional
        Cornell's ``z.txt`` giving each image's object id. When None, ``root/z.txt`` is used if it
        exists. Without one, each image is its own object (``object_id = sample_id``), so
        object-wise splits degrade to image-wise splits.

    Returns
    -------
    list of SampleFiles
        Sorted by sample id (``"pcd0100"``, ...). Samples without a usable positive rectangle are
        left out with a warning; rectangles containing NaN, or off the sample's image, are skipped
        with a warning per file.

    Raises
    ------
    FileNotFoundError
        ``root`` or a sample's ``cpos.txt`` / depth source (``d.tiff`` or point cloud) is missing.
    ValueError
        No ``pcdXXXXr.png`` under ``root``, an id appears twice, or a rectangle file is malformed.
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"Cornell dataset folder not found: {root}")
    rgb_paths = find_cornell_images(root)
    if z_txt is None and (root / "z.txt").is_file():
        z_txt = root / "z.txt"
    object_ids = object_ids_from_z_txt(z_txt) if z_txt is not None else {}

    records: list[SampleFiles] = []
    n_left_out = 0
    for sample_id in sorted(rgb_paths):
        record = read_cornell_sample(sample_id, rgb_paths[sample_id], object_ids)
        if record is None:
            n_left_out += 1
        else:
            records.append(record)
    if z_txt is not None:
        missing = [r.sample_id for r in records if r.sample_id not in object_ids]
        _warn_images_without_object(z_txt, missing)
    if n_left_out:
        logger.info("Cornell layout %s: %d sample(s), %d left out without positive rectangles",
                    root, len(records), n_left_out)
    else:
        logger.info("Cornell layout %s: %d sample(s)", root, len(records))
    return records


def find_cornell_images(root: Path) -> dict[str, Path]:
    """``sample_id -> pcdXXXXr.png`` under ``root`` (any depth, linked folders followed, ``backgrounds/`` left out).

    Raises
    ------
    ValueError
        An id appears twice, or there is no such image at all.
    """
    rgb_paths: dict[str, Path] = {}
    for rgb_path in walk_files(root, skip_folders=_IGNORED_FOLDERS):
        match = _RGB_NAME.match(rgb_path.name)
        if match is None:
            continue
        sample_id = f"pcd{match.group(1)}"
        if sample_id in rgb_paths:
            raise DataError(
                f"sample {sample_id} appears twice: {rgb_paths[sample_id]} and {rgb_path}"
            )
        rgb_paths[sample_id] = rgb_path
    if not rgb_paths:
        raise DataError(f"no Cornell images (pcdXXXXr.png) found under {root}: give data-dir a folder in Cornell's "
                        "layout (pcdXXXXr.png, pcdXXXXd.tiff or pcdXXXX.txt, pcdXXXXcpos.txt)")
    return rgb_paths


def read_cornell_sample(sample_id: str, rgb_path: Path, object_ids: dict[str, str]) -> SampleFiles | None:
    """The record of one image (its ``cpos.txt`` read), or None (with a warning) when it has no usable positive.

    Raises
    ------
    FileNotFoundError
        Its ``cpos.txt`` or its depth source is missing.
    ValueError
        Its ``cpos.txt`` is malformed (the message names the file and line).
    """
    grasps = _read_positives(rgb_path.parent / f"{sample_id}cpos.txt", sample_id, png_shape(rgb_path))
    if grasps is None:
        return None
    depth_path, pointcloud_path = _depth_source(rgb_path.parent, sample_id)
    return SampleFiles(
        sample_id=sample_id,
        rgb_path=rgb_path,
        depth_path=depth_path,
        grasps=grasps,
        object_id=object_ids.get(sample_id, sample_id),
        pointcloud_path=pointcloud_path,
    )


def _read_positives(cpos_path: Path, sample_id: str, image_shape: tuple[int, int] | None) -> np.ndarray | None:
    """The usable positive rectangles of ``cpos_path`` on its image, or None when there is none."""
    grasps, n_nan = read_rectangles(cpos_path, image_shape)
    if n_nan:
        logger.warning("%s: skipped %d rectangle(s) containing NaN", cpos_path, n_nan)
    if len(grasps) == 0:
        logger.warning("%s: no usable positive rectangle, sample %s left out", cpos_path, sample_id)
        return None
    return grasps


def _depth_source(folder: Path, sample_id: str) -> tuple[Path | None, Path | None]:
    """``(depth_path, pointcloud_path)``: the depth TIFF when there is one, else the point cloud.

    Raises
    ------
    FileNotFoundError
        Neither exists.
    """
    depth_path = folder / f"{sample_id}d.tiff"
    if depth_path.is_file():
        return depth_path, None
    pointcloud_path = folder / f"{sample_id}.txt"
    if not pointcloud_path.is_file():
        raise FileNotFoundError(
            f"sample {sample_id}: no depth, neither {depth_path} nor {pointcloud_path} exists"
        )
    return None, pointcloud_path


def _warn_images_without_object(z_txt: Path, sample_ids: list[str]) -> None:
    """Images that ``z.txt`` does not list keep their own id as object id: say so once."""
    if sample_ids:
        logger.warning(
            "%s: no entry for %d image(s) (%s); each is treated as its own object",
            z_txt, len(sample_ids), _first_few(sample_ids),
        )


def _first_few(ids: list[str], n: int = 5) -> str:
    shown = ", ".join(ids[:n])
    return shown + (f", ... ({len(ids)} in all)" if len(ids) > n else "")

"""Cornell Grasping Dataset reader (and of anything in its layout, e.g. the synthetic dataset).

Layout read (see ``docs/data.md``)::

    root/01/pcd0100r.png        RGB, 640x480
    root/01/pcd0100d.tiff       depth, float32 metres (optional: else the point cloud below)
    root/01/pcd0100.txt         point cloud, PCD v0.7 ASCII (used only when the TIFF is absent)
    root/01/pcd0100cpos.txt     positive rectangles, 4 lines ``x y`` each
    root/01/pcd0100cneg.txt     negative rectangles (not read: the reference pipelines ignore them)
    root/z.txt                  optional, Cornell's per-rectangle object table (object ids)
    root/backgrounds/...        ignored

Images are found by the name ``pcdXXXXr.png`` in any sub-folder of ``root``.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np
from flwr.common import log

from mtf_grasp_app.data.categories import object_ids_from_z_txt
from mtf_grasp_app.data.samples import SampleFiles

__all__ = ["read_cornell", "read_rectangles"]

_RGB_NAME = re.compile(r"^pcd(\d{4})r\.png$")
_IGNORED_FOLDERS = {"backgrounds"}


def read_rectangles(path: Path) -> tuple[np.ndarray, int]:
    """Read a Cornell rectangle file (``cpos.txt`` / ``cneg.txt``).

    Four lines per rectangle, each ``x y`` (column, row; floats). CRLF line endings, trailing
    spaces and blank lines are accepted. A rectangle with a NaN (or infinite) coordinate is skipped
    and counted.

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
            raise ValueError(f"{path}:{line_number}: expected 'x y', got {line.strip()!r}")
        try:
            x, y = float(parts[0]), float(parts[1])
        except ValueError:
            raise ValueError(
                f"{path}:{line_number}: expected two numbers 'x y', got {line.strip()!r}"
            ) from None
        points.append((x, y))
        line_numbers.append(line_number)
    if len(points) % 4:
        first_incomplete = line_numbers[len(points) - len(points) % 4]
        raise ValueError(
            f"{path}:{first_incomplete}: incomplete rectangle ({len(points) % 4} of 4 corner lines);"
            f" the file has {len(points)} corner lines, not a multiple of 4"
        )
    corners = np.asarray(points, dtype=np.float64).reshape(-1, 4, 2)
    usable = np.isfinite(corners).all(axis=(1, 2))
    return corners[usable].astype(np.float32), int((~usable).sum())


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
        left out with a warning; rectangles containing NaN are skipped with a warning per file.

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
    rgb_paths: dict[str, Path] = {}
    for rgb_path in sorted(root.rglob("pcd*r.png")):
        if _IGNORED_FOLDERS.intersection(rgb_path.relative_to(root).parts[:-1]):
            continue
        match = _RGB_NAME.match(rgb_path.name)
        if match is None:
            continue
        sample_id = f"pcd{match.group(1)}"
        if sample_id in rgb_paths:
            raise ValueError(f"sample {sample_id} appears twice: {rgb_paths[sample_id]} and {rgb_path}")
        rgb_paths[sample_id] = rgb_path
    if not rgb_paths:
        raise ValueError(f"no Cornell images (pcdXXXXr.png) found under {root}")

    if z_txt is None and (root / "z.txt").is_file():
        z_txt = root / "z.txt"
    object_ids = object_ids_from_z_txt(z_txt) if z_txt is not None else {}

    records: list[SampleFiles] = []
    left_out: list[str] = []
    without_object: list[str] = []
    for sample_id in sorted(rgb_paths):
        rgb_path = rgb_paths[sample_id]
        folder = rgb_path.parent
        cpos_path = folder / f"{sample_id}cpos.txt"
        grasps, n_nan = read_rectangles(cpos_path)
        if n_nan:
            log(logging.WARNING, f"{cpos_path}: skipped {n_nan} rectangle(s) containing NaN")
        if len(grasps) == 0:
            log(
                logging.WARNING,
                f"{cpos_path}: no usable positive rectangle, sample {sample_id} left out",
            )
            left_out.append(sample_id)
            continue
        depth_path: Path | None = folder / f"{sample_id}d.tiff"
        pointcloud_path: Path | None = None
        if not depth_path.is_file():
            depth_path = None
            pointcloud_path = folder / f"{sample_id}.txt"
            if not pointcloud_path.is_file():
                raise FileNotFoundError(
                    f"sample {sample_id}: no depth, neither {folder / (sample_id + 'd.tiff')}"
                    f" nor {pointcloud_path} exists"
                )
        if z_txt is not None and sample_id not in object_ids:
            without_object.append(sample_id)
        records.append(
            SampleFiles(
                sample_id=sample_id,
                rgb_path=rgb_path,
                depth_path=depth_path,
                grasps=grasps,
                object_id=object_ids.get(sample_id, sample_id),
                pointcloud_path=pointcloud_path,
            )
        )
    if without_object:
        log(
            logging.WARNING,
            f"{z_txt}: no entry for {len(without_object)} image(s) ({_first_few(without_object)});"
            " each is treated as its own object",
        )
    log(
        logging.INFO,
        f"Cornell layout {root}: {len(records)} sample(s)"
        + (f", {len(left_out)} left out without positive rectangles" if left_out else ""),
    )
    return records


def _first_few(ids: list[str], n: int = 5) -> str:
    shown = ", ".join(ids[:n])
    return shown + (f", ... ({len(ids)} in all)" if len(ids) > n else "")

"""Pixels of one sample: RGB and metric depth, read at load time.

Readers (:mod:`mtf_grasp_app.data.cornell`, :mod:`mtf_grasp_app.data.jacquard`) only index files;
:func:`load_rgbd` reads them. Depth always comes back as float32 metres with every pixel valid:

* depth TIFFs (Cornell's ``pcdXXXXd.tiff``, uncompressed; Jacquard's LZW-compressed
  ``*_perfect_depth.tiff`` / ``*_stereo_depth.tiff``; the synthetic data's LZW TIFFs) are read
  with OpenCV (``cv2.IMREAD_UNCHANGED`` keeps the float32 samples); they hold floating-point metres,
  and a TIFF of integers (millimetres, most likely) is refused rather than read as metres;
* 16-bit PNGs (a robot folder's ``<name>_depth.png``, :mod:`mtf_grasp_app.data.folder`) hold
  millimetres, as RealSense and Azure Kinect tools save depth, 0 where the camera had no reading;
  they are divided by 1000, so a scene gives the network the same input as a metre TIFF of it (to
  the 0.5 mm rounding of the PNG);
* ``.npy`` arrays (a robot folder's ``<name>_depth.npy``) hold floating-point metres, ``(H, W)``;
* Cornell point clouds (``pcdXXXX.txt``, PCD v0.7 ASCII) are turned into a depth image: each point's
  ``index`` gives its pixel (row = index // 640, col = index % 640) and its depth is the distance
  ``sqrt(x² + y² + z²) / 1000`` m;
* pixels without a valid depth (NaN, inf, zero or negative -- Jacquard's stereo depth marks them
  with -1, a point cloud leaves them at 0) are filled by OpenCV's Navier-Stokes inpainting.
"""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np

from mtf_grasp_app.data.samples import SampleFiles
from mtf_grasp_app.errors import DataError

__all__ = [
    "CORNELL_IMAGE_SHAPE",
    "depth_from_pointcloud",
    "fill_missing_depth",
    "DEPTH_SUFFIXES",
    "MILLIMETRES_PER_METRE",
    "load_rgbd",
    "read_depth",
    "read_depth_npy",
    "read_depth_png",
    "read_depth_tiff",
    "read_rgb",
]

logger = logging.getLogger(__name__)

#: (rows, columns) of Cornell's images; point-cloud indices are laid out on this grid.
CORNELL_IMAGE_SHAPE = (480, 640)

# Navier-Stokes inpainting neighbourhood (pixels); holes are filled from their rim inwards.
_INPAINT_RADIUS = 1

#: A 16-bit depth PNG's unit is the millimetre.
MILLIMETRES_PER_METRE = 1000.0
#: Depth file suffixes :func:`read_depth` reads, and the unit each holds.
DEPTH_SUFFIXES = {".png": "16-bit millimetres", ".tiff": "float metres", ".tif": "float metres",
                  ".npy": "float metres"}


def _imread(path: Path, flag: int, what: str) -> np.ndarray:
    """``cv2.imread(path, flag)`` with errors that name ``what`` and the file.

    Raises
    ------
    FileNotFoundError
        ``path`` does not exist.
    ValueError
        OpenCV cannot decode it.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {path}")
    image = cv2.imread(str(path), flag)
    if image is None:
        raise DataError(f"cannot decode {what} {path}")
    return image


def read_rgb(path: Path) -> np.ndarray:
    """Read a colour image as RGB ``uint8`` ``(H, W, 3)``.

    Raises
    ------
    FileNotFoundError
        ``path`` does not exist.
    ValueError
        OpenCV cannot decode it.
    """
    bgr = _imread(path, cv2.IMREAD_COLOR, "RGB image")
    return np.ascontiguousarray(bgr[:, :, ::-1])


def read_depth_tiff(path: Path) -> np.ndarray:
    """Read a single-channel depth TIFF (metres) as float32, missing pixels filled.

    Raises
    ------
    FileNotFoundError
        ``path`` does not exist.
    ValueError
        OpenCV cannot decode it, it is not single-channel, or no pixel holds a valid depth.
    """
    # IMREAD_UNCHANGED keeps the float32 samples (the default flag would convert to 8-bit BGR).
    depth = _imread(path, cv2.IMREAD_UNCHANGED, "depth image")
    if depth.ndim != 2:
        raise DataError(f"depth image {path} has shape {depth.shape}, expected one channel (H, W)")
    if not np.issubdtype(depth.dtype, np.floating):
        raise DataError(f"depth image {path} holds {depth.dtype} integers: a depth TIFF must hold metres as floats"
                         " (save millimetres as a 16-bit PNG instead)")
    return fill_missing_depth(depth.astype(np.float32, copy=False), source=path)


def read_depth_png(path: Path) -> np.ndarray:
    """Read a 16-bit single-channel depth PNG in millimetres as float32 metres, missing pixels (0) filled.

    Raises
    ------
    FileNotFoundError
        ``path`` does not exist.
    ValueError
        OpenCV cannot decode it, it is not a single-channel 16-bit PNG, or every pixel is 0.
    """
    raw = _imread(path, cv2.IMREAD_UNCHANGED, "depth image")
    if raw.ndim != 2 or raw.dtype != np.uint16:
        channels = 1 if raw.ndim == 2 else raw.shape[2]
        raise DataError(f"depth image {path} is a {channels}-channel {raw.dtype} PNG, expected one 16-bit channel"
                         " of millimetres")
    metres = (raw.astype(np.float64) / MILLIMETRES_PER_METRE).astype(np.float32)
    return fill_missing_depth(metres, source=path)


def read_depth_npy(path: Path) -> np.ndarray:
    """Read an ``(H, W)`` floating-point ``.npy`` array of metres as float32, missing pixels filled.

    Raises
    ------
    FileNotFoundError
        ``path`` does not exist.
    ValueError
        It is no ``.npy`` array, not two-dimensional, not floating-point, or holds no valid depth.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"depth image not found: {path}")
    try:
        depth = np.load(path, allow_pickle=False)
    except (ValueError, OSError) as error:
        raise DataError(f"cannot read depth array {path}: {error}") from None
    if not isinstance(depth, np.ndarray) or depth.ndim != 2:
        raise DataError(f"depth array {path} has shape {getattr(depth, 'shape', None)}, expected (H, W)")
    if not np.issubdtype(depth.dtype, np.floating):
        raise DataError(f"depth array {path} holds {depth.dtype} values: it must hold metres as floats"
                         " (save millimetres as a 16-bit PNG instead)")
    return fill_missing_depth(depth.astype(np.float32), source=path)


def read_depth(path: Path) -> np.ndarray:
    """Read a depth file by its suffix (:data:`DEPTH_SUFFIXES`) as float32 metres, missing pixels filled.

    ``.png``: 16-bit millimetres (:func:`read_depth_png`); ``.npy``: float metres (:func:`read_depth_npy`);
    ``.tiff`` / ``.tif`` and anything else: a float TIFF of metres (:func:`read_depth_tiff`).

    Raises
    ------
    FileNotFoundError
        ``path`` does not exist.
    ValueError
        As the reader of its format.
    """
    suffix = Path(path).suffix.lower()
    if suffix == ".png":
        return read_depth_png(path)
    if suffix == ".npy":
        return read_depth_npy(path)
    return read_depth_tiff(path)


def depth_from_pointcloud(path: Path, shape: tuple[int, int] = CORNELL_IMAGE_SHAPE) -> np.ndarray:
    """Build a depth image (metres, float32) from a Cornell PCD v0.7 ASCII point cloud.

    The header ends with the ``DATA ascii`` line; its ``FIELDS`` line says which columns hold
    ``x y z`` (millimetres) and ``index`` (Cornell: ``x y z rgb index``). Pixels that no point
    covers are inpainted (see :func:`fill_missing_depth`).

    Raises
    ------
    FileNotFoundError
        ``path`` does not exist.
    ValueError
        The header lacks ``DATA ascii``, a needed field, or a data line is malformed or points
        outside the image.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"point cloud not found: {path}")
    lines = path.read_text(encoding="ascii", errors="replace").splitlines()
    fields, data_start = _read_pcd_header(path, lines)
    values = _read_pcd_points(path, lines, data_start, len(fields))
    xyz = values[:, [fields.index("x"), fields.index("y"), fields.index("z")]]
    index = values[:, fields.index("index")]
    depth = _project_points(path, xyz, index, shape)
    return fill_missing_depth(depth, source=path)


def _read_pcd_header(path: Path, lines: list[str]) -> tuple[list[str], int]:
    """The ``FIELDS`` of a PCD ASCII header and the 0-based index of its first data line.

    A header without ``FIELDS`` is taken to have Cornell's ``x y z rgb index``.

    Raises
    ------
    ValueError
        No ``DATA ascii`` line, or ``FIELDS`` lacks one of ``x y z index``.
    """
    fields: list[str] | None = None
    data_start: int | None = None
    for line_number, line in enumerate(lines, start=1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        key, _, rest = stripped.partition(" ")
        key = key.upper()
        if key == "FIELDS":
            fields = rest.split()
        elif key == "DATA":
            if rest.strip().lower() != "ascii":
                raise DataError(
                    f"{path}:{line_number}: only 'DATA ascii' point clouds are supported"
                )
            data_start = line_number  # 0-based index of the first data line
            break
    if data_start is None:
        raise DataError(f"{path}: no 'DATA ascii' line, not a PCD ASCII point cloud")
    if fields is None:
        fields = ["x", "y", "z", "rgb", "index"]  # Cornell's layout
    missing_fields = [name for name in ("x", "y", "z", "index") if name not in fields]
    if missing_fields:
        raise DataError(
            f"{path}: FIELDS line lacks {', '.join(missing_fields)} (it names {len(fields)} field(s))"
        )
    return fields, data_start


def _read_pcd_points(path: Path, lines: list[str], data_start: int, n_fields: int) -> np.ndarray:
    """The data lines from ``data_start`` on as an ``(N, n_fields)`` float64 array.

    Raises
    ------
    ValueError
        A data line is not ``n_fields`` numbers (the message names its line number).
    """
    data_lines = [ln for ln in lines[data_start:] if ln.strip()]
    try:
        # One parse of the whole block, not line by line (up to 640x480 points); only
        # on failure does the slow path below look for the line to report.
        values = np.array(" ".join(data_lines).split(), dtype=np.float64)
    except ValueError:
        values = None
    if values is None or values.size != n_fields * len(data_lines):
        _raise_first_bad_pcd_line(path, lines, data_start, n_fields)
    return values.reshape(len(data_lines), n_fields)


def _project_points(
    path: Path, xyz: np.ndarray, index: np.ndarray, shape: tuple[int, int]
) -> np.ndarray:
    """Depth image ``shape`` with each point's distance at its pixel ``index``; 0 where none.

    Raises
    ------
    ValueError
        An index is not an integer inside the image.
    """
    rows, cols = shape
    bad = (index < 0) | (index >= rows * cols) | (index != np.floor(index))
    if bad.any():
        first = int(np.flatnonzero(bad)[0])
        raise DataError(
            f"{path}: point {first + 1} has an index outside a {rows}x{cols} image"
        )
    depth = np.zeros(rows * cols, dtype=np.float32)
    distance = np.sqrt(np.sum(xyz * xyz, axis=1)) / 1000.0  # millimetres -> metres
    depth[index.astype(np.int64)] = distance.astype(np.float32)
    return depth.reshape(rows, cols)


def _raise_first_bad_pcd_line(path: Path, lines: list[str], data_start: int, n_fields: int) -> None:
    """Find and report the first data line that is not ``n_fields`` numbers."""
    for offset, line in enumerate(lines[data_start:]):
        if not line.strip():
            continue
        parts = line.split()
        try:
            [float(p) for p in parts]
        except ValueError:
            parts = []
        if len(parts) != n_fields:
            raise DataError(
                f"{path}:{data_start + offset + 1}: expected {n_fields} numbers, got {len(line.split())} field(s)"
                f"{'' if parts else ', not all numbers'}"
            )
    raise DataError(f"{path}: malformed point data")  # pragma: no cover - the loop always finds one


def fill_missing_depth(depth: np.ndarray, source: Path | str = "<array>") -> np.ndarray:
    """Return ``depth`` with invalid pixels (NaN, inf, ``<= 0``) inpainted (Navier-Stokes).

    OpenCV's inpainting works on float32 images directly; depth is scaled to ``[0, 1]`` first so
    the result does not depend on the unit and unscaled afterwards.

    Raises
    ------
    ValueError
        No pixel holds a valid depth.
    """
    depth = np.asarray(depth, dtype=np.float32)
    missing = ~np.isfinite(depth) | (depth <= 0)
    if not missing.any():
        return depth
    if missing.all():
        raise DataError(f"{source}: no pixel holds a valid depth")
    scale = float(np.max(depth[~missing]))
    normalised = np.where(missing, 0.0, depth / scale).astype(np.float32)
    # A one-pixel border lets holes touching the image edge be filled like interior ones.
    padded = cv2.copyMakeBorder(normalised, 1, 1, 1, 1, cv2.BORDER_REPLICATE)
    padded_mask = cv2.copyMakeBorder(missing.astype(np.uint8), 1, 1, 1, 1, cv2.BORDER_REPLICATE)
    filled = cv2.inpaint(padded, padded_mask, _INPAINT_RADIUS, cv2.INPAINT_NS)[1:-1, 1:-1]
    result = np.where(missing, filled * scale, depth).astype(np.float32)
    logger.debug("%s: inpainted %d missing depth pixel(s)", source, int(missing.sum()))
    if not np.isfinite(result).all():  # pragma: no cover - inpainting of finite data is finite
        raise DataError(f"{source}: depth inpainting left non-finite pixels")
    return result


def load_rgbd(record: SampleFiles) -> tuple[np.ndarray, np.ndarray]:
    """Read one sample's pixels.

    Returns
    -------
    rgb : np.ndarray
        ``(H, W, 3)`` uint8, RGB channel order.
    depth : np.ndarray
        ``(H, W)`` float32 metres, every pixel finite and positive.

    Raises
    ------
    FileNotFoundError
        A file the record names is missing.
    ValueError
        A file cannot be decoded, the record names no depth source, or RGB and depth sizes differ.
    """
    rgb = read_rgb(record.rgb_path)
    if record.depth_path is not None:
        depth = read_depth(record.depth_path)
        depth_source = record.depth_path
    elif record.pointcloud_path is not None:
        depth = depth_from_pointcloud(record.pointcloud_path, shape=rgb.shape[:2])
        depth_source = record.pointcloud_path
    else:
        raise ValueError(f"sample {record.sample_id}: neither depth_path nor pointcloud_path is set")
    if depth.shape != rgb.shape[:2]:
        raise DataError(
            f"sample {record.sample_id}: depth {depth_source} is {depth.shape[1]}x{depth.shape[0]}"
            f" but RGB {record.rgb_path} is {rgb.shape[1]}x{rgb.shape[0]}"
        )
    return rgb, depth

"""Reference preprocessing: crop, resize and normalise RGB-D samples into model inputs, with a disk cache.

Pipeline (GG-CNN / GR-ConvNet semantics; ``docs/pipeline.md``, section "Preprocessing"):

* **Cornell** (``crop_size`` an int): a ``crop_size`` square centred on the mean of all positive
  rectangle vertices is cut out (edge pixels are replicated where it leaves the image), then resized
  to ``image_size``.
* **Jacquard** (``crop_size=None``): no crop, the whole image is resized to ``image_size`` (an image
  that is not square is first padded to a centred square, replicating its edges).
* Depth: subtract its mean, clip to ``[-1, 1]``. RGB: ``/ 255``, subtract the image mean (one
  scalar over all three channels). Both after resizing, as in the reference.
* Input = ``(4, S, S)`` float32, channel 0 depth, 1..3 RGB.

Rectangles are mapped into model-input pixels with the same crop and scale. Pixel centres sit at
integer coordinates (OpenCV's convention, also used by :func:`mtf_grasp_app.grasp.targets.render_targets`),
so a point ``p`` of the original image goes to ``(p - offset + 0.5) * scale - 0.5``.

Prepared samples are cached under ``cache_dir()/prepared/<key>/``; the key hashes a fingerprint of
the records (ids, paths, file sizes and mtimes, rectangles), every preprocessing parameter and
:data:`FORMAT_VERSION`, so changing any of them prepares afresh. The inputs array is stored as a
``.npy`` file and opened memory-mapped, so even 224-pixel inputs of a whole dataset do not have to
fit in memory.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import shutil
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from mtf_grasp_app.data.paths import cache_dir
from mtf_grasp_app.data.samples import SampleFiles

__all__ = [
    "FORMAT_VERSION",
    "PreparedArrays",
    "crop_image",
    "crop_window",
    "image_to_model",
    "model_to_image",
    "normalise_depth",
    "normalise_rgb",
    "preprocess_sample",
    "prepare",
    "records_fingerprint",
]

logger = logging.getLogger(__name__)

#: Bump whenever the preprocessing or the cache layout changes: old cache folders are then ignored.
FORMAT_VERSION = 1

_CACHE_SUBDIR = "prepared"


# --------------------------------------------------------------------------------------------------
# Geometry: one transform per sample, (offset_x, offset_y, scale)
# --------------------------------------------------------------------------------------------------


def crop_window(
    image_shape: tuple[int, int], centre: tuple[float, float] | None, crop_size: int | None
) -> tuple[int, int, int]:
    """Integer square window ``(left, top, side)`` of a crop, in original image pixels.

    Parameters
    ----------
    image_shape : tuple of int
        ``(height, width)`` of the image.
    centre : tuple of float or None
        ``(x, y)`` the crop is centred on; None = the image centre.
    crop_size : int or None
        Side of the square crop; None = the whole image (its longer side, centred).

    Returns
    -------
    tuple of int
        Column and row of the window's top-left pixel (may be negative or run past the image:
        the crop then replicates edge pixels) and its side.
    """
    height, width = image_shape
    if crop_size is None:
        side = max(height, width)
        centre = ((width - 1) / 2.0, (height - 1) / 2.0)
    else:
        if crop_size <= 0:
            raise ValueError(f"crop_size must be positive, got {crop_size}")
        side = int(crop_size)
        if centre is None:
            centre = ((width - 1) / 2.0, (height - 1) / 2.0)
    # The window [left, left + side) has its centre at left + (side - 1) / 2; halves round up.
    left = math.floor(centre[0] - (side - 1) / 2.0 + 0.5)
    top = math.floor(centre[1] - (side - 1) / 2.0 + 0.5)
    return left, top, side


def image_to_model(points: np.ndarray, transform: Sequence[float]) -> np.ndarray:
    """Map ``(..., 2)`` original-image pixels ``(x, y)`` into model-input pixels.

    ``transform`` is ``(offset_x, offset_y, scale)`` as stored in :attr:`PreparedArrays.transforms`.
    """
    offset = np.asarray(transform[:2], dtype=np.float64)
    scale = float(transform[2])
    return (np.asarray(points, dtype=np.float64) - offset + 0.5) * scale - 0.5


def model_to_image(points: np.ndarray, transform: Sequence[float]) -> np.ndarray:
    """Inverse of :func:`image_to_model`: model-input pixels back to original-image pixels."""
    offset = np.asarray(transform[:2], dtype=np.float64)
    scale = float(transform[2])
    return (np.asarray(points, dtype=np.float64) + 0.5) / scale - 0.5 + offset


def crop_image(image: np.ndarray, left: int, top: int, side: int) -> np.ndarray:
    """Cut a ``side`` square at ``(left, top)``, replicating edge pixels outside the image."""
    height, width = image.shape[:2]
    x0, y0 = max(left, 0), max(top, 0)
    x1, y1 = min(left + side, width), min(top + side, height)
    if x0 >= x1 or y0 >= y1:
        raise ValueError(
            f"crop window left={left} top={top} side={side} misses the {width}x{height} image"
        )
    inside = image[y0:y1, x0:x1]
    pad = (y0 - top, top + side - y1, x0 - left, left + side - x1)
    if any(pad):
        inside = cv2.copyMakeBorder(inside, *pad, borderType=cv2.BORDER_REPLICATE)
    return inside


def _resize(image: np.ndarray, size: int) -> np.ndarray:
    # Area averaging when shrinking (no aliasing), bilinear when enlarging.
    interpolation = cv2.INTER_AREA if size < image.shape[0] else cv2.INTER_LINEAR
    return cv2.resize(image, (size, size), interpolation=interpolation)


# --------------------------------------------------------------------------------------------------
# Normalisation
# --------------------------------------------------------------------------------------------------


def normalise_depth(depth: np.ndarray) -> np.ndarray:
    """Depth in metres -> mean-centred, clipped to ``[-1, 1]``, float32.

    Non-finite pixels (should a reader leave any) take the mean, i.e. become 0.
    """
    depth = np.asarray(depth, dtype=np.float32)
    finite = np.isfinite(depth)
    if not finite.any():
        raise ValueError("depth image has no finite pixel")
    mean = float(depth[finite].mean())
    centred = np.where(finite, depth - mean, 0.0).astype(np.float32)
    return np.clip(centred, -1.0, 1.0)


def normalise_rgb(rgb: np.ndarray) -> np.ndarray:
    """RGB uint8 ``(H, W, 3)`` -> ``(3, H, W)`` float32, ``/ 255`` minus the image's mean."""
    scaled = np.asarray(rgb, dtype=np.float32) / 255.0
    scaled -= scaled.mean()
    return np.ascontiguousarray(np.moveaxis(scaled, -1, 0))


def preprocess_sample(
    rgb: np.ndarray,
    depth: np.ndarray,
    image_size: int,
    crop_size: int | None,
    centre: tuple[float, float] | None = None,
) -> tuple[np.ndarray, tuple[float, float, float]]:
    """Crop, resize and normalise one RGB-D image.

    Parameters
    ----------
    rgb : np.ndarray
        ``(H, W, 3)`` uint8, RGB order.
    depth : np.ndarray
        ``(H, W)`` float32 metres.
    image_size : int
        Side ``S`` of the model input.
    crop_size : int or None
        Side of the square crop in original pixels; None = whole image (Jacquard).
    centre : tuple of float or None
        ``(x, y)`` crop centre (Cornell: the mean of the positive rectangles' vertices);
        None = the image centre. Ignored when ``crop_size`` is None.

    Returns
    -------
    tuple
        The input ``(4, S, S)`` float32 (depth first) and its transform
        ``(offset_x, offset_y, scale)`` for :func:`image_to_model` / :func:`model_to_image`.
    """
    if image_size <= 0:
        raise ValueError(f"image_size must be positive, got {image_size}")
    if rgb.ndim != 3 or rgb.shape[2] != 3 or depth.shape != rgb.shape[:2]:
        raise ValueError(
            f"expected RGB (H, W, 3) and depth (H, W) of one size, got {rgb.shape} and {depth.shape}"
        )
    left, top, side = crop_window(depth.shape, centre, crop_size)
    rgb_small = _resize(crop_image(rgb, left, top, side), image_size)
    depth_small = _resize(crop_image(np.asarray(depth, dtype=np.float32), left, top, side), image_size)
    sample = np.empty((4, image_size, image_size), dtype=np.float32)
    sample[0] = normalise_depth(depth_small)
    sample[1:] = normalise_rgb(rgb_small)
    return sample, (float(left), float(top), image_size / side)


# --------------------------------------------------------------------------------------------------
# The prepared dataset
# --------------------------------------------------------------------------------------------------


@dataclass
class PreparedArrays:
    """Model-ready samples of one dataset, in the reader's order.

    Attributes
    ----------
    inputs : np.ndarray
        ``(N, 4, S, S)`` float32 inputs (depth first); a read-only memory map when loaded from the
        cache.
    grasps : list of np.ndarray
        Per sample, its positive rectangles ``(k, 4, 2)`` float32 in model-input pixels.
    sample_ids, object_ids : list of str
        From the records.
    categories : list of str or None
        Category of each sample, when known.
    image_size : int
        ``S``.
    crop_size : int or None
        Crop side in original pixels; None = whole image.
    transforms : np.ndarray
        ``(N, 3)`` float64 ``(offset_x, offset_y, scale)`` per sample, see :func:`image_to_model`.
    cache_path : Path or None
        Folder the samples were read from / written to; None when not cached.
    """

    inputs: np.ndarray
    grasps: list[np.ndarray]
    sample_ids: list[str]
    object_ids: list[str]
    categories: list[str] | None
    image_size: int
    crop_size: int | None
    transforms: np.ndarray
    cache_path: Path | None = None

    def __post_init__(self) -> None:
        n = len(self.inputs)
        expected = (n, 4, self.image_size, self.image_size)
        if tuple(self.inputs.shape) != expected:
            raise ValueError(f"inputs have shape {tuple(self.inputs.shape)}, expected {expected}")
        lengths = {
            "grasps": len(self.grasps),
            "sample_ids": len(self.sample_ids),
            "object_ids": len(self.object_ids),
            "transforms": len(self.transforms),
        }
        if self.categories is not None:
            lengths["categories"] = len(self.categories)
        wrong = {name: size for name, size in lengths.items() if size != n}
        if wrong:
            raise ValueError(f"PreparedArrays has {n} inputs but {wrong}")

    def __len__(self) -> int:
        return len(self.inputs)

    def subset(self, indices: Sequence[int] | np.ndarray) -> PreparedArrays:
        """The samples at ``indices`` (in that order) as a new dataset.

        A contiguous ascending range stays a view of the (possibly memory-mapped) inputs; any
        other selection copies those rows into memory.
        """
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        if len(idx) and (idx.min() < 0 or idx.max() >= len(self)):
            raise IndexError(f"subset indices out of range 0..{len(self) - 1}")
        if len(idx) and np.array_equal(idx, np.arange(idx[0], idx[0] + len(idx))):
            inputs = self.inputs[idx[0] : idx[0] + len(idx)]
        else:
            inputs = np.asarray(self.inputs[idx])
        pick = idx.tolist()
        return PreparedArrays(
            inputs=inputs,
            grasps=[self.grasps[i] for i in pick],
            sample_ids=[self.sample_ids[i] for i in pick],
            object_ids=[self.object_ids[i] for i in pick],
            categories=None if self.categories is None else [self.categories[i] for i in pick],
            image_size=self.image_size,
            crop_size=self.crop_size,
            transforms=self.transforms[idx],
            cache_path=self.cache_path,
        )


# --------------------------------------------------------------------------------------------------
# Cache key
# --------------------------------------------------------------------------------------------------


def _file_stamp(path: Path | None) -> list[object]:
    if path is None:
        return [None]
    stat = Path(path).stat()  # FileNotFoundError names the path
    return [str(path), stat.st_size, stat.st_mtime_ns]


def records_fingerprint(records: Sequence[SampleFiles]) -> str:
    """Hex digest of everything about ``records`` that preprocessing reads.

    Ids, file paths with their sizes and modification times, and the rectangles: touching an image
    or an annotation changes the fingerprint.
    """
    digest = hashlib.sha256()
    for record in records:
        grasps = np.ascontiguousarray(record.grasps, dtype=np.float32)
        entry = [
            record.sample_id,
            record.object_id,
            _file_stamp(record.rgb_path),
            _file_stamp(record.depth_path),
            _file_stamp(record.pointcloud_path),
            list(grasps.shape),
        ]
        digest.update(json.dumps(entry).encode())
        digest.update(grasps.tobytes())
    return digest.hexdigest()


def _cache_key(records: Sequence[SampleFiles], params: dict[str, object]) -> str:
    payload = json.dumps(
        {"format": FORMAT_VERSION, "params": params, "records": records_fingerprint(records)},
        sort_keys=True,
    )
    return hashlib.sha256(payload.encode()).hexdigest()[:24]


# --------------------------------------------------------------------------------------------------
# Preparing, writing and reading the cache
# --------------------------------------------------------------------------------------------------


def _rectangle_centre(record: SampleFiles) -> tuple[float, float]:
    grasps = np.asarray(record.grasps, dtype=np.float64)
    if grasps.ndim != 3 or grasps.shape[1:] != (4, 2) or len(grasps) == 0:
        raise ValueError(
            f"sample {record.sample_id} ({record.rgb_path}): needs at least one positive "
            f"rectangle of shape (4, 2), got grasps of shape {grasps.shape}"
        )
    if not np.isfinite(grasps).all():
        raise ValueError(f"sample {record.sample_id} ({record.rgb_path}): non-finite rectangle")
    centre = grasps.reshape(-1, 2).mean(axis=0)
    return float(centre[0]), float(centre[1])


def _fill(
    records: Sequence[SampleFiles],
    inputs: np.ndarray,
    image_size: int,
    crop_size: int | None,
) -> tuple[list[np.ndarray], np.ndarray]:
    """Decode and preprocess every record into ``inputs``; return rectangles and transforms."""
    from mtf_grasp_app.data.images import load_rgbd  # imported late: only a cache miss needs it

    grasps: list[np.ndarray] = []
    transforms = np.empty((len(records), 3), dtype=np.float64)
    for index, record in enumerate(records):
        centre = _rectangle_centre(record) if crop_size is not None else None
        rgb, depth = load_rgbd(record)
        inputs[index], transform = preprocess_sample(rgb, depth, image_size, crop_size, centre)
        transforms[index] = transform
        grasps.append(image_to_model(record.grasps, transform).astype(np.float32))
    return grasps, transforms


def _write_cache(
    folder: Path,
    records: Sequence[SampleFiles],
    image_size: int,
    crop_size: int | None,
    params: dict[str, object],
) -> None:
    """Prepare into a temporary folder next to ``folder``, then rename it into place."""
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", dir=folder.parent))
    try:
        tmp.chmod(0o755)  # mkdtemp makes it private; the cache may be shared
        shape = (len(records), 4, image_size, image_size)
        # Filled sample by sample straight into the file: memory stays flat at any image size.
        inputs = np.lib.format.open_memmap(tmp / "inputs.npy", mode="w+", dtype=np.float32, shape=shape)
        grasps, transforms = _fill(records, inputs, image_size, crop_size)
        inputs.flush()
        del inputs
        counts = np.array([len(g) for g in grasps], dtype=np.int64)
        flat = np.concatenate(grasps) if grasps else np.empty((0, 4, 2), np.float32)
        np.save(tmp / "grasps.npy", flat)
        np.save(tmp / "grasp_counts.npy", counts)
        np.save(tmp / "transforms.npy", transforms)
        meta = {
            "format": FORMAT_VERSION,
            "params": params,
            "sample_ids": [r.sample_id for r in records],
            "object_ids": [r.object_id for r in records],
        }
        # meta.json last: its presence marks a complete folder.
        (tmp / "meta.json").write_text(json.dumps(meta))
        try:
            os.rename(tmp, folder)
        except OSError:
            if not (folder / "meta.json").is_file():
                raise
            # Another process finished the same key first; its folder is equivalent.
            shutil.rmtree(tmp, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _read_cache(folder: Path, categories: list[str] | None) -> PreparedArrays:
    meta = json.loads((folder / "meta.json").read_text())
    if meta.get("format") != FORMAT_VERSION:
        raise ValueError(f"{folder / 'meta.json'}: format {meta.get('format')}, need {FORMAT_VERSION}")
    params = meta["params"]
    counts = np.load(folder / "grasp_counts.npy")
    flat = np.load(folder / "grasps.npy")
    bounds = np.concatenate([[0], np.cumsum(counts)])
    grasps = [flat[bounds[i] : bounds[i + 1]] for i in range(len(counts))]
    return PreparedArrays(
        inputs=np.load(folder / "inputs.npy", mmap_mode="r"),
        grasps=grasps,
        sample_ids=list(meta["sample_ids"]),
        object_ids=list(meta["object_ids"]),
        categories=categories,
        image_size=int(params["image_size"]),
        crop_size=params["crop_size"],
        transforms=np.load(folder / "transforms.npy"),
        cache_path=folder,
    )


def prepare(
    records: Sequence[SampleFiles],
    image_size: int = 96,
    crop_size: int | None = 224,
    categories: Sequence[str] | None = None,
    cache: bool = True,
) -> PreparedArrays:
    """Preprocess ``records`` into model inputs, reusing the on-disk cache when it matches.

    Parameters
    ----------
    records : sequence of SampleFiles
        Samples to prepare, in order.
    image_size : int
        Side ``S`` of the model input (default 96).
    crop_size : int or None
        Cornell-style crop side in original pixels centred on the rectangles (default 224);
        None = resize the whole image (Jacquard).
    categories : sequence of str or None
        Category per record, attached to the result (not part of the cache key).
    cache : bool
        Read and write ``cache_dir()/prepared/<key>/``. False prepares in memory.

    Returns
    -------
    PreparedArrays

    Raises
    ------
    ValueError
        No records, bad sizes, a record without a valid rectangle, or mismatched categories.
    FileNotFoundError
        An image named by a record is missing.
    """
    _check_prepare_arguments(records, image_size, crop_size, categories)
    image_size = int(image_size)
    crop_size = None if crop_size is None else int(crop_size)
    labels = None if categories is None else [str(c) for c in categories]
    if not cache:
        return _prepare_in_memory(records, image_size, crop_size, labels)
    return _prepare_cached(records, image_size, crop_size, labels)


def _check_prepare_arguments(
    records: Sequence[SampleFiles],
    image_size: int,
    crop_size: int | None,
    categories: Sequence[str] | None,
) -> None:
    if len(records) == 0:
        raise ValueError("prepare() got no records")
    if image_size <= 0:
        raise ValueError(f"image_size must be positive, got {image_size}")
    if crop_size is not None and crop_size <= 0:
        raise ValueError(f"crop_size must be positive or None, got {crop_size}")
    if categories is not None and len(categories) != len(records):
        raise ValueError(f"{len(categories)} categories for {len(records)} records")


def _parameters(image_size: int, crop_size: int | None) -> dict[str, object]:
    """Every preprocessing choice, by name: part of the cache key and of the cache's meta.json."""
    return {
        "image_size": image_size,
        "crop_size": crop_size,
        "crop_centre": "rectangle-vertex-mean" if crop_size is not None else "whole-image",
        "depth": "minus-mean-clip-1",
        "rgb": "div255-minus-mean",
        "resize": "area-down-linear-up",
    }


def _prepare_in_memory(
    records: Sequence[SampleFiles],
    image_size: int,
    crop_size: int | None,
    labels: list[str] | None,
) -> PreparedArrays:
    started = time.perf_counter()
    inputs = np.empty((len(records), 4, image_size, image_size), dtype=np.float32)
    grasps, transforms = _fill(records, inputs, image_size, crop_size)
    logger.info(
        "Prepared %d samples at %dpx in memory (%.1f s, cache off)",
        len(records), image_size, time.perf_counter() - started,
    )
    return PreparedArrays(
        inputs, grasps, [r.sample_id for r in records], [r.object_id for r in records],
        labels, image_size, crop_size, transforms,
    )


def _prepare_cached(
    records: Sequence[SampleFiles],
    image_size: int,
    crop_size: int | None,
    labels: list[str] | None,
) -> PreparedArrays:
    """Read the cache folder of these records and parameters, writing it first on a miss."""
    started = time.perf_counter()
    params = _parameters(image_size, crop_size)
    folder = cache_dir() / _CACHE_SUBDIR / _cache_key(records, params)
    if (folder / "meta.json").is_file():
        prepared = _read_cache(folder, labels)
        logger.info(
            "Loaded %d prepared samples from cache %s (%.2f s, no image decoded)",
            len(prepared), folder, time.perf_counter() - started,
        )
        return prepared
    _write_cache(folder, records, image_size, crop_size, params)
    prepared = _read_cache(folder, labels)
    logger.info(
        "Decoded and prepared %d samples at %dpx (%.1f s), cached in %s",
        len(prepared), image_size, time.perf_counter() - started, folder,
    )
    return prepared

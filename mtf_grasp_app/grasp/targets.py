"""Training targets: the four per-pixel grasp maps a model learns to predict.

For an input crop of ``S x S`` pixels the target is ``(4, S, S)`` float32:

0. grasp quality, 1 inside a positive grasp's centre region and 0 elsewhere;
1. ``cos 2θ`` and 2. ``sin 2θ`` of the grasp angle (the doubled angle makes θ and θ + π, the same
   parallel-jaw grasp, one value);
3. the gripper opening, normalised: ``opening_px / width_scale(S)``, clipped to ``[0, 1]``.

Only the centre third of each rectangle along its closing axis is filled (its full jaw size across),
as in the reference pipeline: pixels near the rectangle's ends are poor grasp centres.

Overlap rule: rectangles are painted in the order given and a later rectangle overwrites *all four*
maps wherever it overlaps an earlier one, so every filled pixel carries the angle and opening of one
single rectangle (never a blend of two). The reference also lets later rectangles win, implicitly;
here it is the documented, tested contract. Averaging the angles of overlapping rectangles instead
would teach angles that belong to no annotated grasp.

The width constant ``WIDTH_FRACTION`` is the only one: :func:`width_scale` normalises openings here
and :mod:`mtf_grasp_app.grasp.decode` multiplies by the same :func:`width_scale` when decoding.
"""

from __future__ import annotations

import cv2
import numpy as np

from mtf_grasp_app.grasp.geometry import corners_of, grasps_from_corners

__all__ = ["WIDTH_FRACTION", "width_scale", "render_targets"]

#: Openings are normalised by this fraction of the input size (GG-CNN: 150 px at 300 px = 0.5).
WIDTH_FRACTION = 0.5

# Sub-pixel precision of polygon filling: cv2.fillPoly takes fixed-point corners with this many
# fractional bits, so rectangles are not snapped to whole pixels.
_FILL_SHIFT = 4


def width_scale(image_size: int) -> float:
    """Pixels of opening that the normalised width value 1.0 stands for, at input size ``S``.

    Parameters
    ----------
    image_size : int
        Side ``S`` of the square model input, pixels.

    Returns
    -------
    float
        ``WIDTH_FRACTION * image_size``.
    """
    if image_size <= 0:
        raise ValueError(f"image_size must be positive, got {image_size}")
    return WIDTH_FRACTION * float(image_size)


def _check_grasps(grasps: np.ndarray) -> np.ndarray:
    arr = np.asarray(grasps, dtype=np.float64)
    if arr.ndim == 2 and arr.shape == (4, 2):
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[1:] != (4, 2):
        raise ValueError(f"grasps must have shape (N, 4, 2), got {np.shape(grasps)}")
    bad = ~np.isfinite(arr).all(axis=(1, 2))
    if bad.any():
        raise ValueError(
            f"grasp rectangles {np.flatnonzero(bad).tolist()} contain NaN/inf corners; "
            "the dataset reader must drop them"
        )
    return arr


def render_targets(grasps: np.ndarray, size: int) -> np.ndarray:
    """Render the quality, cos 2θ, sin 2θ and width maps of a sample's positive rectangles.

    Parameters
    ----------
    grasps : np.ndarray
        Positive rectangles ``(N, 4, 2)`` in the input crop's pixels (``N`` may be 0).
    size : int
        Side ``S`` of the square input crop.

    Returns
    -------
    np.ndarray
        ``(4, S, S)`` float32: quality, cos 2θ, sin 2θ, normalised width. Pixels outside every
        rectangle are 0 in all four maps. Later rectangles overwrite earlier ones (all four maps).

    Raises
    ------
    ValueError
        On a wrong shape, a non-positive size or non-finite corners.
    """
    if size <= 0:
        raise ValueError(f"size must be positive, got {size}")
    rects = _check_grasps(grasps)
    if len(rects) == 0:
        return np.zeros((4, size, size), dtype=np.float32)

    arrays = grasps_from_corners(rects)
    # the centre third along the closing axis, full jaw size across
    inner = corners_of(arrays.centre, arrays.angle, arrays.length / 3.0, arrays.width)
    polygons = np.round(inner * float(1 << _FILL_SHIFT)).astype(np.int32)

    # Paint each rectangle's index + 1 into one label image (later ones overwrite), then look the
    # four values up per pixel: one fillPoly per rectangle instead of four.
    labels = np.zeros((size, size), dtype=np.int32)
    for index, polygon in enumerate(polygons, start=1):
        cv2.fillPoly(labels, [polygon], index, lineType=cv2.LINE_8, shift=_FILL_SHIFT)
    values = np.zeros((len(rects) + 1, 4), dtype=np.float32)  # row 0 = background
    values[1:, 0] = 1.0
    values[1:, 1] = np.cos(2.0 * arrays.angle)
    values[1:, 2] = np.sin(2.0 * arrays.angle)
    values[1:, 3] = np.clip(arrays.length / width_scale(size), 0.0, 1.0)
    # (4, N + 1) table gathered by label: a contiguous (4, S, S) float32 array
    return np.take(np.ascontiguousarray(values.T), labels, axis=1)

"""Checks that grasp annotations can be drawn on their image at all.

A rectangle whose centre lies outside the image, or one longer than the image's diagonal, is no
grasp a robot could take in that view: a file carrying one is corrupt or from another image (a
Jacquard line at ``x = 1e30``, a rectangle copied from a larger scan). The readers leave such
rectangles out with a warning naming the file and its lines, instead of letting them blow up
the target maps.
"""

from __future__ import annotations

import logging
import struct
from collections.abc import Sequence
from pathlib import Path

import numpy as np

__all__ = ["drawable_in_image", "png_shape", "warn_left_out"]

logger = logging.getLogger(__name__)

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_SHOWN_LINES = 5


def png_shape(path: Path) -> tuple[int, int] | None:
    """``(rows, columns)`` of a PNG from its header (24 bytes read), None when it is no PNG."""
    try:
        with Path(path).open("rb") as handle:
            head = handle.read(24)
    except OSError:
        return None
    if len(head) < 24 or head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR":
        return None
    width, height = struct.unpack(">II", head[16:24])
    return (int(height), int(width)) if width and height else None


def drawable_in_image(corners: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Which rectangles ``(N, 4, 2)`` (x, y) can lie on an image of ``shape`` ``(rows, columns)``.

    Those whose centre is inside the image and no side longer than its diagonal; a non-finite
    rectangle never can.
    """
    corners = np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2)
    rows, cols = shape
    with np.errstate(invalid="ignore", over="ignore"):
        centre = corners.mean(axis=1)
        sides = np.linalg.norm(corners - np.roll(corners, 1, axis=1), axis=2)
        inside = (centre[:, 0] >= 0) & (centre[:, 0] < cols) & (centre[:, 1] >= 0) & (centre[:, 1] < rows)
        sized = sides.max(axis=1) <= float(np.hypot(rows, cols))
    return np.isfinite(corners).all(axis=(1, 2)) & inside & sized


def warn_left_out(path: Path, lines: Sequence[int], shape: tuple[int, int]) -> None:
    """One warning for the rectangles of ``path`` (1-based ``lines``) that lie off the image."""
    if not lines:
        return
    shown = ", ".join(str(n) for n in lines[:_SHOWN_LINES]) + (", ..." if len(lines) > _SHOWN_LINES else "")
    logger.warning("%s:%d: %d grasp rectangle(s) off the %dx%d image left out (line %s)", path, lines[0],
                   len(lines), shape[1], shape[0], shown)

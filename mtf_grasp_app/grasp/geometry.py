"""Grasp rectangles: the one geometric convention used everywhere in the project.

A grasp rectangle is stored as its four corners ``(4, 2)`` in image pixels, each row ``(x, y)`` =
``(column, row)``, exactly as Cornell's ``cpos.txt`` lists them. Edge ``p0 -> p1`` is the gripper's
closing axis (its length is the *opening*), edge ``p1 -> p2`` is the jaw size (*width*).

The angle ``theta`` is the closing axis' direction measured counter-clockwise as seen on screen.
Image rows grow downwards, so the y difference is negated. A grasp is symmetric under a half turn,
so ``theta`` is wrapped to ``[-pi/2, pi/2)``.

Rectangles of one sample are handled as arrays of shape ``(N, 4, 2)`` (float32).
:func:`grasps_from_corners` and :func:`corners_of` are the vectorised forms of
:meth:`Grasp.from_corners` and :meth:`Grasp.corners` for such arrays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

__all__ = ["Grasp", "GraspArrays", "closing_angle", "corners_of", "grasps_from_corners", "wrap_angle"]


def wrap_angle(theta: float | np.ndarray) -> float | np.ndarray:
    """Wrap an angle (radians) to ``[-pi/2, pi/2)``, the period of a parallel-jaw grasp."""
    return (theta + math.pi / 2) % math.pi - math.pi / 2


def closing_angle(corners: np.ndarray) -> float:
    """Angle of the closing axis ``p0 -> p1`` of corners ``(4, 2)``, in ``[-pi/2, pi/2)``."""
    dx, dy = corners[1] - corners[0]
    return float(wrap_angle(math.atan2(-dy, dx)))


@dataclass(frozen=True)
class Grasp:
    """A planar parallel-jaw grasp in image pixels.

    Attributes
    ----------
    x, y : float
        Centre, column and row.
    angle : float
        Closing-axis direction in radians, counter-clockwise on screen, in ``[-pi/2, pi/2)``.
    length : float
        Gripper opening along the closing axis, pixels.
    width : float
        Jaw size across the closing axis, pixels.
    """

    x: float
    y: float
    angle: float
    length: float
    width: float

    @classmethod
    def from_corners(cls, corners: np.ndarray) -> Grasp:
        """Build a grasp from four corners ``(4, 2)`` ordered as in Cornell's files."""
        pts = np.asarray(corners, dtype=np.float64).reshape(4, 2)
        centre = pts.mean(axis=0)
        dx, dy = pts[1] - pts[0]
        length = float(math.hypot(dx, dy))
        width = float(np.linalg.norm(pts[2] - pts[1]))
        return cls(float(centre[0]), float(centre[1]), closing_angle(pts), length, width)

    def corners(self) -> np.ndarray:
        """Return the four corners ``(4, 2)`` float64 ordered ``p0, p1, p2, p3``."""
        closing = np.array([math.cos(self.angle), -math.sin(self.angle)])  # p0 -> p1
        jaw = np.array([math.sin(self.angle), math.cos(self.angle)])  # p1 -> p2
        centre = np.array([self.x, self.y])
        half_l = closing * self.length / 2
        half_w = jaw * self.width / 2
        return np.stack(
            [
                centre - half_l - half_w,
                centre + half_l - half_w,
                centre + half_l + half_w,
                centre - half_l + half_w,
            ]
        )


class GraspArrays(NamedTuple):
    """``N`` grasps as arrays, the vectorised :class:`Grasp`.

    Attributes
    ----------
    centre : np.ndarray
        ``(N, 2)`` centres ``(x, y)``.
    angle : np.ndarray
        ``(N,)`` closing-axis directions in ``[-pi/2, pi/2)``.
    length : np.ndarray
        ``(N,)`` openings along the closing axis.
    width : np.ndarray
        ``(N,)`` jaw sizes across it.
    """

    centre: np.ndarray
    angle: np.ndarray
    length: np.ndarray
    width: np.ndarray


def grasps_from_corners(corners: np.ndarray) -> GraspArrays:
    """:meth:`Grasp.from_corners` for ``N`` rectangles at once.

    Parameters
    ----------
    corners : np.ndarray
        ``(N, 4, 2)`` corners in Cornell's order.

    Returns
    -------
    GraspArrays
        float64 arrays.
    """
    rects = np.asarray(corners, dtype=np.float64)
    if rects.ndim != 3 or rects.shape[1:] != (4, 2):
        raise ValueError(f"corners must have shape (N, 4, 2), got {rects.shape}")
    closing = rects[:, 1] - rects[:, 0]
    return GraspArrays(
        centre=rects.mean(axis=1),
        angle=wrap_angle(np.arctan2(-closing[:, 1], closing[:, 0])),
        length=np.hypot(closing[:, 0], closing[:, 1]),
        width=np.linalg.norm(rects[:, 2] - rects[:, 1], axis=1),
    )


def corners_of(centre: np.ndarray, angle: np.ndarray, length: np.ndarray, width: np.ndarray) -> np.ndarray:
    """:meth:`Grasp.corners` for ``N`` grasps at once.

    Parameters
    ----------
    centre : np.ndarray
        ``(N, 2)`` centres.
    angle, length, width : np.ndarray
        ``(N,)`` each, as in :class:`GraspArrays`.

    Returns
    -------
    np.ndarray
        ``(N, 4, 2)`` float64 corners ordered ``p0, p1, p2, p3``.
    """
    centre = np.asarray(centre, dtype=np.float64)
    angle = np.asarray(angle, dtype=np.float64)
    half_length = np.stack([np.cos(angle), -np.sin(angle)], axis=1) * (np.asarray(length) / 2.0)[:, None]
    half_width = np.stack([np.sin(angle), np.cos(angle)], axis=1) * (np.asarray(width) / 2.0)[:, None]
    return np.stack(
        [
            centre - half_length - half_width,
            centre + half_length - half_width,
            centre + half_length + half_width,
            centre - half_length + half_width,
        ],
        axis=1,
    )

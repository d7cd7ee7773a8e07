"""What a dataset reader produces: one :class:`SampleFiles` per annotated image.

Records are light (paths and rectangles); pixels are read only by
:func:`~mtf_grasp_app.data.images.load_rgbd`, so a reader can index a whole dataset without holding
its images in memory.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["SampleFiles"]


@dataclass(frozen=True)
class SampleFiles:
    """One annotated RGB-D grasp image on disk.

    Attributes
    ----------
    sample_id : str
        Identifier unique within the dataset, e.g. ``"pcd0100"`` (Cornell) or
        ``"0_1a9fa4c2..."`` (Jacquard). Categories files are keyed by it.
    rgb_path : Path
        Colour image (PNG).
    depth_path : Path or None
        Depth image, read by its suffix (:func:`~mtf_grasp_app.data.images.read_depth`): a float TIFF
        or ``.npy`` of metres, or a 16-bit PNG of millimetres; None when depth comes from a point cloud.
    grasps : np.ndarray
        Positive grasp rectangles, ``(N, 4, 2)`` float32, ``(x, y)`` pixels, ``N >= 1``
        (see :mod:`mtf_grasp_app.grasp.geometry` for the corner order).
    object_id : str
        The physical object shown; consecutive views of one object share it. Object-wise splits
        keep every view of an object on one side.
    pointcloud_path : Path or None
        Cornell point cloud (PCD ASCII) used when ``depth_path`` is None.
    """

    sample_id: str
    rgb_path: Path
    depth_path: Path | None
    grasps: np.ndarray = field(repr=False)
    object_id: str
    pointcloud_path: Path | None = None

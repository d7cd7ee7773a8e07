"""The torch training dataset: prepared inputs, optional exact augmentation, rendered targets.

Augmentation follows the reference pipeline without its interpolation: a random multiple of 90°
rotation is done with ``np.rot90`` (exact, no resampling) and the rectangles are rotated exactly
about the image centre; an optional left-right mirror (``mirror``) flips half the reads, exactly,
which with the quarter turns gives all eight symmetries of the square (a top-down grasp scene seen
in a mirror is another scene with the mirrored grasps); an optional centre zoom keeps a random
fraction ``z`` of the image side (``z < 1`` magnifies by ``1 / z``) and scales the rectangles about
the centre. The inputs are re-centred after a zoom (depth and RGB means subtracted again) because
the reference normalises after zooming.

Targets are always rendered from the (augmented) rectangles with
:func:`mtf_grasp_app.grasp.targets.render_targets`, so input and target can never disagree.

Random draws are reproducible: the ``n``-th time item ``i`` is read, its augmentation comes from a
generator seeded with ``(seed, row of i in the prepared set, n)``. A fresh dataset with the same
seed therefore replays the same augmentations epoch after epoch, whatever the read order. Callers
that rebuild the dataset every federated round should pass a different seed per round (e.g.
``seed + round``). With a multi-process ``DataLoader`` each worker counts its own reads.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from mtf_grasp_app.data.preprocess import PreparedArrays
from mtf_grasp_app.grasp.targets import render_targets

__all__ = ["GraspDataset", "mirror_grasps", "mirror_sample", "rotate_sample", "rotate_grasps", "zoom_sample"]


def rotate_grasps(grasps: np.ndarray, quarter_turns: int, size: int) -> np.ndarray:
    """Rotate rectangles ``(k, 4, 2)`` like ``np.rot90(image, quarter_turns)`` rotates a square image.

    ``np.rot90`` turns the image counter-clockwise on screen: a point ``(x, y)`` goes to
    ``(y, S - 1 - x)`` per quarter turn, which adds 90° to a grasp's angle.
    """
    out = np.asarray(grasps, dtype=np.float32).copy()
    last = float(size - 1)
    for _ in range(quarter_turns % 4):
        x, y = out[..., 0].copy(), out[..., 1].copy()
        out[..., 0] = y
        out[..., 1] = last - x
    return out


def rotate_sample(
    sample: np.ndarray, grasps: np.ndarray, quarter_turns: int
) -> tuple[np.ndarray, np.ndarray]:
    """Rotate an input ``(C, S, S)`` and its rectangles by ``quarter_turns`` × 90° counter-clockwise."""
    rotated = np.ascontiguousarray(np.rot90(sample, quarter_turns, axes=(1, 2)))
    return rotated, rotate_grasps(grasps, quarter_turns, sample.shape[-1])


def mirror_grasps(grasps: np.ndarray, size: int) -> np.ndarray:
    """Mirror rectangles ``(k, 4, 2)`` left-right like ``sample[..., ::-1]`` mirrors a square image.

    A point ``(x, y)`` goes to ``(S - 1 - x, y)``, which negates a grasp's angle.
    """
    out = np.asarray(grasps, dtype=np.float32).copy()
    out[..., 0] = float(size - 1) - out[..., 0]
    return out


def mirror_sample(sample: np.ndarray, grasps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mirror an input ``(C, S, S)`` and its rectangles left-right (exact, no resampling)."""
    return np.ascontiguousarray(sample[:, :, ::-1]), mirror_grasps(grasps, sample.shape[-1])


def _recentre(sample: np.ndarray) -> np.ndarray:
    # The same normalisation as preprocessing, applied to the zoomed view.
    sample[0] = np.clip(sample[0] - sample[0].mean(), -1.0, 1.0)
    sample[1:] -= sample[1:].mean()
    return sample


def zoom_sample(
    sample: np.ndarray, grasps: np.ndarray, zoom: float
) -> tuple[np.ndarray, np.ndarray]:
    """Centre zoom keeping a ``zoom`` fraction of the side; rectangles are scaled about the centre.

    Parameters
    ----------
    sample : np.ndarray
        ``(C, S, S)`` float32 input.
    grasps : np.ndarray
        ``(k, 4, 2)`` rectangles in its pixels.
    zoom : float
        Fraction of the side kept; ``0.5`` shows the central half at twice the size. Values above
        1 zoom out (edges are replicated).
    """
    if zoom <= 0:
        raise ValueError(f"zoom must be positive, got {zoom}")
    size = sample.shape[-1]
    magnification = 1.0 / zoom
    centre = (size - 1) / 2.0
    # dst = magnification * (src - centre) + centre, the same map for pixels and rectangles.
    matrix = np.array(
        [[magnification, 0.0, (1.0 - magnification) * centre],
         [0.0, magnification, (1.0 - magnification) * centre]],
        dtype=np.float64,
    )
    zoomed = np.empty_like(sample)
    for channel in range(sample.shape[0]):
        zoomed[channel] = cv2.warpAffine(
            sample[channel], matrix, (size, size),
            flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE,
        )
    scaled = (np.asarray(grasps, dtype=np.float32) - centre) * magnification + centre
    return _recentre(zoomed), scaled.astype(np.float32)


class GraspDataset(Dataset):
    """Items ``(x, y)``: input ``(4, S, S)`` and target maps ``(4, S, S)``, both float32 tensors.

    Parameters
    ----------
    prepared : PreparedArrays
        Source samples.
    indices : sequence of int or None
        Rows of ``prepared`` this dataset exposes, in order; None = all.
    augment : bool
        Random multiple-of-90° rotation (and mirror, when ``mirror``; zoom, when ``zoom`` is given)
        per read.
    mirror : bool
        Mirror left-right in half the reads, drawn after the rotation and the zoom (so the draws
        without it are what they were before it existed). Only used when ``augment``.
    zoom : tuple of float or None
        ``(low, high)`` range of the centre-zoom fraction, e.g. ``(0.5, 1.0)`` as in the
        reference; None = no zoom. Only used when ``augment``.
    seed : int
        Seed of the augmentation draws (see the module docstring).
    """

    def __init__(
        self,
        prepared: PreparedArrays,
        indices: Sequence[int] | np.ndarray | None = None,
        augment: bool = False,
        zoom: tuple[float, float] | None = None,
        seed: int = 0,
        mirror: bool = False,
    ) -> None:
        rows = np.arange(len(prepared)) if indices is None else np.asarray(indices, dtype=np.int64)
        rows = rows.reshape(-1)
        if len(rows) and (rows.min() < 0 or rows.max() >= len(prepared)):
            raise IndexError(f"indices out of range 0..{len(prepared) - 1}")
        if zoom is not None:
            low, high = float(zoom[0]), float(zoom[1])
            if not 0.0 < low <= high:
                raise ValueError(f"zoom range must satisfy 0 < low <= high, got {zoom}")
            zoom = (low, high)
        self.prepared = prepared
        self.indices = rows
        self.augment = bool(augment)
        self.mirror = bool(mirror)
        self.zoom = zoom
        self.seed = int(seed)
        self.image_size = prepared.image_size
        self._reads = np.zeros(len(rows), dtype=np.int64)

    def __len__(self) -> int:
        return len(self.indices)

    def _row(self, index: int) -> int:
        if not -len(self) <= index < len(self):
            raise IndexError(f"item {index} out of range for {len(self)} items")
        return int(self.indices[index])

    def ground_truth(self, index: int) -> np.ndarray:
        """Unaugmented rectangles ``(k, 4, 2)`` of item ``index``, model-input pixels."""
        return self.prepared.grasps[self._row(index)]

    @property
    def categories(self) -> list[str] | None:
        """Category of each item, or None when the prepared set has none."""
        if self.prepared.categories is None:
            return None
        return [self.prepared.categories[int(r)] for r in self.indices]

    @property
    def sample_ids(self) -> list[str]:
        """Sample id of each item."""
        return [self.prepared.sample_ids[int(r)] for r in self.indices]

    def sample(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """Item ``index`` as numpy: input ``(4, S, S)`` and its (augmented) rectangles."""
        row = self._row(index)
        x = np.array(self.prepared.inputs[row], dtype=np.float32)  # own copy (inputs may be mmap)
        grasps = np.asarray(self.prepared.grasps[row], dtype=np.float32)
        if self.augment:
            position = index % len(self)
            rng = np.random.default_rng([self.seed % 2**63, row, int(self._reads[position])])
            self._reads[position] += 1
            x, grasps = rotate_sample(x, grasps, int(rng.integers(4)))
            if self.zoom is not None:
                x, grasps = zoom_sample(x, grasps, float(rng.uniform(*self.zoom)))
            if self.mirror and rng.integers(2):
                x, grasps = mirror_sample(x, grasps)
        return x, grasps

    def __getitem__(self, index: int) -> tuple[torch.Tensor, torch.Tensor]:
        x, grasps = self.sample(index)
        y = render_targets(grasps, self.image_size)
        return torch.from_numpy(x), torch.from_numpy(y)

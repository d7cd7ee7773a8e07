"""Small builders shared by tests."""

from __future__ import annotations

import dataclasses
import functools
import shutil
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import nn

from mtf_grasp_app.data.loading import DataSpec
from mtf_grasp_app.data.synthetic import MAX_OPENING, SyntheticView
from mtf_grasp_app.grasp.geometry import Grasp
from mtf_grasp_app.grasp.targets import render_targets
from mtf_grasp_app.settings import RunSettings


def data_spec(dataset: str = "synthetic", data_dir: str | Path | None = None, categories: str | Path | None = None,
              **changes: object) -> DataSpec:
    """The run's default :class:`DataSpec` with some fields changed (paths may be Paths or None)."""
    return dataclasses.replace(RunSettings().data, dataset=dataset, data_dir=str(data_dir or ""),
                               categories=str(categories or ""), **changes)


def serve_builtin_set_from(folder: Path, monkeypatch) -> list[tuple[int, int]]:
    """Make ``folder`` the built-in set, whatever size and version is asked for; return the (size, version) asked.

    The test gets a fresh in-process data memo (monkeypatch puts the real one back), so no other test sees ``folder``.
    """
    import mtf_grasp_app.data.loading as loading

    asked: list[tuple[int, int]] = []

    def fake_ensure(seed: int = 0, root: Path | None = None, num_images: int = 0, version: int = 0,
                    **_: object) -> Path:
        asked.append((num_images, version))
        return folder

    monkeypatch.setattr(loading, "ensure_synthetic", fake_ensure)
    monkeypatch.setattr(loading, "_load_resolved", functools.cache(loading._load_resolved.__wrapped__))
    return asked


def tiny_run_config(num_robots: int, **changes: object) -> dict[str, object]:
    """A few-second in-process run: 32 px, one epoch per tier, β = 0.8, 2 rounds, no per-robot evaluation."""
    return {"image-size": 32, "batch-size": 8, "num-top": 2, "partitioning": "quantity", "beta": 0.8,
            "top-epochs": 1, "low-epochs": 1, "local-epochs": 1, "seed": 3, "min-robots": num_robots,
            "node-timeout": 5.0, "phase-timeout": 60.0, "evaluate-robots": False, "num-server-rounds": 2, **changes}


def sgd_for_fednova(strategy: object) -> dict[str, object]:
    """Run-config keys a test run of ``strategy`` needs: FedNova strategies train with SGD (they refuse Adam)."""
    return {"optimizer": "sgd", "lr": 0.1} if str(strategy).endswith("nova") else {}


class FixedMaps(nn.Module):
    """A "model" whose output is the target maps of one known grasp, whatever the input."""

    def __init__(self, grasp: Grasp, size: int) -> None:
        super().__init__()
        self.maps = torch.from_numpy(render_targets(grasp.corners()[None], size))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.maps[None].expand(len(x), -1, -1, -1)


def assert_labels_drawable_on_the_object(view: SyntheticView, labels: np.ndarray) -> None:
    """Every rectangle of ``labels`` ``(k, 4, 2)``: in the view's image, centred on its object, within the gripper."""
    rows, cols = view.mask.shape
    for corners in labels:
        assert (corners[:, 0] >= 0).all() and (corners[:, 0] < cols).all(), view.sample_id
        assert (corners[:, 1] >= 0).all() and (corners[:, 1] < rows).all(), view.sample_id
        grasp = Grasp.from_corners(corners)
        assert view.mask[int(round(grasp.y)), int(round(grasp.x))], view.description
        assert grasp.length <= MAX_OPENING


def cornell_as_robot_folder(cornell_folder: Path, out: Path, depth_format: str = "png",
                            sample_ids: list[str] | None = None) -> list[str]:
    """Write Cornell images (``pcdXXXXr.png``, ``d.tiff``, ``cpos.txt``) into ``out`` in the robot-folder layout.

    ``depth_format``: ``"png"`` the depth in whole millimetres as a 16-bit PNG (0 where the TIFF holds no
    valid depth), ``"tiff"`` / ``"npy"`` the TIFF's float32 metres unchanged. The RGB PNG and the rectangle
    file are copied as they are, a ``categories.csv`` beside the images too. Returns the sample ids written.
    """
    out.mkdir(parents=True, exist_ok=True)
    ids = sample_ids or sorted(p.name[:-len("r.png")] for p in cornell_folder.glob("pcd*r.png"))
    for sample_id in ids:
        shutil.copyfile(cornell_folder / f"{sample_id}r.png", out / f"{sample_id}_rgb.png")
        shutil.copyfile(cornell_folder / f"{sample_id}cpos.txt", out / f"{sample_id}_grasps.cornell.txt")
        metres = cv2.imread(str(cornell_folder / f"{sample_id}d.tiff"), cv2.IMREAD_UNCHANGED)
        if depth_format == "png":
            valid = np.isfinite(metres) & (metres > 0)
            millimetres = np.where(valid, np.round(np.where(valid, metres, 0) * 1000.0), 0).astype(np.uint16)
            assert cv2.imwrite(str(out / f"{sample_id}_depth.png"), millimetres)
        elif depth_format == "tiff":
            assert cv2.imwrite(str(out / f"{sample_id}_depth.tiff"), metres)
        else:
            np.save(out / f"{sample_id}_depth.npy", metres)
    if (cornell_folder / "categories.csv").is_file():
        shutil.copyfile(cornell_folder / "categories.csv", out / "categories.csv")
    return ids

"""Results of a run: ``results.json``, the final model and per-round checkpoints.

``output-dir/<run name>/`` holds

* ``results.json`` — rewritten (atomically) after every round, so an interrupted run keeps every
  finished round: ``config`` (the fused run config), ``status``, ``ranking``, ``initial``,
  ``rounds`` (``round``, ``accuracy``, ``loss``, ``seconds``, ``bytes`` {``logical``,
  ``physical``}, ``updates``, ``failures``, ``groups``), ``final`` (``accuracy``, ``loss``,
  ``per-robot-accuracy``), ``model-bytes`` (|θ|) and ``model-parameters``;
* ``checkpoint.pt`` — the global model after the last finished round with the strategy's state
  (ranking) and the results so far; ``resume-from`` continues from it;
* ``model.pt`` — the final global model (``state_dict``, ``model``, ``image-size``, ``crop-size``),
  loadable by ``mtf-grasp predict``.

No other state is needed to resume: every random draw of training derives from
(``seed``, round, robot, phase) (see :func:`mtf_grasp_app.federation.robot.derive_seed`).
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import torch
from flwr.app import ArrayRecord

from mtf_grasp_app.settings import RunSettings

__all__ = ["RunRecorder", "load_checkpoint", "run_directory"]

CHECKPOINT_VERSION = 1


def run_directory(settings: RunSettings) -> Path:
    """``output-dir/<run-name>``; the default name tells strategy, partitioning and seed."""
    name = settings.run_name or (
        f"{settings.strategy}-{settings.dataset}-{settings.partitioning}"
        f"{_skew(settings)}-seed{settings.seed}-{time.strftime('%Y%m%d-%H%M%S')}"
    )
    return Path(settings.output_dir).expanduser() / name


def _skew(settings: RunSettings) -> str:
    if settings.partitioning == "quantity":
        return f"-beta{settings.beta:g}"
    if settings.partitioning == "class":
        return f"-alpha{settings.alpha:g}"
    return ""


def _atomic_write(path: Path, write: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


class RunRecorder:
    """Collects a run's figures and writes them as they come."""

    def __init__(self, run_dir: Path, settings: RunSettings, model_bytes: int, model_parameters: int) -> None:
        self.run_dir = run_dir
        self.settings = settings
        self.data: dict[str, Any] = {
            "config": settings.to_run_config(),
            "status": "running",
            "ranking": [],
            "initial": None,
            "rounds": [],
            "final": None,
            "model-bytes": model_bytes,
            "model-parameters": model_parameters,
        }

    @property
    def results_path(self) -> Path:
        """``results.json``."""
        return self.run_dir / "results.json"

    def restore(self, previous: dict[str, Any]) -> None:
        """Carry over the finished rounds of an interrupted run."""
        for key in ("ranking", "initial", "rounds"):
            self.data[key] = previous.get(key, self.data[key])
        self.data["resumed-after-round"] = previous["rounds"][-1]["round"] if previous.get("rounds") else 0

    def set_ranking(self, rows: list[dict[str, Any]]) -> None:
        """Record the robots' scores, tiers and groups."""
        self.data["ranking"] = rows
        self.save()

    def add_round(self, entry: dict[str, Any]) -> None:
        """Record one finished round and write ``results.json``."""
        self.data["rounds"].append(entry)
        self.save()

    def finish(self, final: dict[str, Any], status: str = "completed") -> None:
        """Record the final evaluation and the run's status."""
        self.data["final"] = final
        self.data["status"] = status
        self.save()

    def save(self) -> None:
        """Write ``results.json`` atomically."""
        text = json.dumps(self.data, indent=2, sort_keys=False)
        _atomic_write(self.results_path, lambda tmp: Path(tmp).write_text(text + "\n"))

    def save_checkpoint(self, server_round: int, arrays: ArrayRecord) -> Path:
        """Write ``checkpoint.pt``: the global model after ``server_round`` and the results so far."""
        payload = {
            "version": CHECKPOINT_VERSION,
            "round": server_round,
            "state_dict": arrays.to_torch_state_dict(),
            "results": self.data,
        }
        path = self.run_dir / "checkpoint.pt"
        _atomic_write(path, lambda tmp: torch.save(payload, tmp))
        return path

    def save_model(self, arrays: ArrayRecord) -> Path:
        """Write the final global model, loadable by ``mtf-grasp predict``."""
        payload = {
            "state_dict": arrays.to_torch_state_dict(),
            "model": self.settings.model,
            "image_size": self.settings.image_size,
            "crop_size": self.settings.crop_size,
        }
        path = self.run_dir / "model.pt"
        _atomic_write(path, lambda tmp: torch.save(payload, tmp))
        return path


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read a checkpoint written by :meth:`RunRecorder.save_checkpoint` (a file or its run folder)."""
    path = Path(path).expanduser()
    if path.is_dir():
        path = path / "checkpoint.pt"
    if not path.is_file():
        raise FileNotFoundError(f"resume-from: no checkpoint at {path}")
    payload = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(payload, dict) or payload.get("version") != CHECKPOINT_VERSION:
        raise ValueError(f"resume-from: {path} is not a checkpoint of this version of mtf-grasp")
    return payload

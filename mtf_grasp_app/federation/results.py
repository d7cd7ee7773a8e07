"""Results of a run: ``results.json``, the final model and per-round checkpoints.

``output-dir/<run name>/`` holds

* ``results.json`` — rewritten (atomically) after every round, so an interrupted run keeps every
  finished round: ``config`` (the fused run config), ``status``, ``ranking``, ``initial``,
  ``rounds`` (``round``, ``accuracy``, ``loss``, ``seconds``, ``bytes`` {``logical``,
  ``physical``}, ``updates``, ``failures``, ``groups``), ``final`` (``accuracy``, ``loss``,
  ``per-robot-accuracy``), ``model-bytes`` (|θ|) and ``model-parameters``;
* ``checkpoint.pt`` — the global model after the last finished round with the strategy's state
  (ranking) and the results so far; ``resume-from`` continues from it. It holds only tensors and
  plain values (the results as a JSON string), so it loads with ``weights_only=True``;
* ``model.pt`` — the final global model in the one model-file format of
  :mod:`mtf_grasp_app.grasp.checkpoint`, loadable by ``mtf-grasp predict``.

No other state is needed to resume: every random draw of training derives from
(``seed``, round, robot, phase) (see :func:`mtf_grasp_app.federation.robot.derive_seed`).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from flwr.app import ArrayRecord

from mtf_grasp_app.grasp.checkpoint import MODEL_FILE, atomic_write, load_torch_file, save_model, save_torch_file
from mtf_grasp_app.settings import RunSettings

__all__ = ["RunRecorder", "load_checkpoint", "run_directory"]

#: Layout of checkpoint.pt: 2 keeps the results as a JSON string (1 pickled them as a dict).
CHECKPOINT_VERSION = 2
#: Versions :func:`load_checkpoint` reads; version 1 files load when their results are plain values.
_READABLE_VERSIONS = (1, 2)
CHECKPOINT_FILE = "checkpoint.pt"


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
        atomic_write(self.results_path, lambda tmp: Path(tmp).write_text(text + "\n"))

    def save_checkpoint(self, server_round: int, arrays: ArrayRecord) -> Path:
        """Write ``checkpoint.pt``: the global model after ``server_round`` and the results so far."""
        payload = {
            "version": CHECKPOINT_VERSION,
            "round": int(server_round),
            "state_dict": arrays.to_torch_state_dict(),
            # a JSON string, not the dict: a weights-only load accepts it whatever values it holds
            "results": json.dumps(self.data),
        }
        return save_torch_file(self.run_dir / CHECKPOINT_FILE, payload)

    def save_model(self, arrays: ArrayRecord) -> Path:
        """Write the final global model, loadable by ``mtf-grasp predict``."""
        settings = self.settings
        return save_model(
            self.run_dir / MODEL_FILE, settings.model, arrays.to_torch_state_dict(), settings.image_size,
            settings.data.input_crop_size, dataset=settings.dataset, strategy=settings.strategy,
            rounds=settings.num_server_rounds, seed=settings.seed,
        )


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read a checkpoint written by :meth:`RunRecorder.save_checkpoint` (a file or its run folder).

    Returns
    -------
    dict
        ``version``, ``round``, ``state_dict`` and ``results`` (the results dict).

    Raises
    ------
    FileNotFoundError
        No checkpoint there.
    ValueError
        A corrupt file, one holding anything but tensors and plain values, or one of another
        layout; the message names the file.
    """
    path = Path(path).expanduser()
    if path.is_dir():
        path = path / CHECKPOINT_FILE
    payload = load_torch_file(path, "checkpoint")
    if not isinstance(payload, dict) or payload.get("version") not in _READABLE_VERSIONS:
        raise ValueError(f"resume-from: {path} is not a checkpoint of this version of mtf-grasp")
    results = payload.get("results")
    if isinstance(results, str):
        try:
            results = json.loads(results)
        except json.JSONDecodeError as error:
            raise ValueError(f"resume-from: {path}: its results are not valid JSON ({error})") from error
    if not isinstance(results, dict) or "state_dict" not in payload or "round" not in payload:
        raise ValueError(f"resume-from: {path} is not a checkpoint of this version of mtf-grasp")
    return {**payload, "results": results}

"""Run config ``initial-model``: start from a saved ``model.pt`` instead of freshly initialised weights.

The file is any model file of the project (:mod:`mtf_grasp_app.grasp.checkpoint`: train-central's,
a federated run's, a robot's delivered copy), or a run folder holding one. Its network must be the
run's: the same ``model``, ``image-size`` and ``standardise-input``; the data it was trained on may
differ (that is what starting from it is for). It is read with ``torch.load(weights_only=True)``.

The ServerApp starts the global model from it (simulation, ``flwr run``, deployment: the path is
read where the ServerApp runs), and so does ``mtf-grasp train-central``. Where the start came from,
the file's resolved path and the SHA-256 of its bytes (:meth:`InitialModel.record`), goes into
``results.json`` (``initial-model``), ``history.json`` and the ``model.pt`` trained from it.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from mtf_grasp_app.grasp.checkpoint import MODEL_FILE, load_model
from mtf_grasp_app.settings import ConfigError, RunSettings

if TYPE_CHECKING:
    import torch

__all__ = ["InitialModel", "load_initial_model", "model_file_fields"]

_KEY = "initial-model"


@dataclass(frozen=True)
class InitialModel:
    """A checked starting model: where it is, the digest of its file and its weights."""

    path: Path  # resolved
    sha256: str  # of the file's bytes
    state_dict: dict[str, torch.Tensor]

    def record(self) -> dict[str, str]:
        """Where the start came from, as results.json and history.json record it (``path``, ``sha256``)."""
        return {"path": str(self.path), "sha256": self.sha256}



def model_file_fields(record: Mapping[str, str] | None) -> dict[str, str]:
    """A start's record (:meth:`InitialModel.record`, None from scratch) as extra fields of a model file.

    ``initial_model_path`` and ``initial_model_sha256`` (none from scratch), for
    :func:`mtf_grasp_app.grasp.checkpoint.save_model`.
    """
    return {f"initial_model_{key}": value for key, value in (record or {}).items()}


def _file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def load_initial_model(settings: RunSettings) -> InitialModel | None:
    """The model file ``initial-model`` names, checked against the run; None when it names none.

    Raises
    ------
    ConfigError
        On ``initial-model``: the file is missing, empty, truncated, not a model file, holds
        pickled objects, or its ``model``, ``image-size`` or ``standardise-input`` is not the
        run's (the message names the file and both values).
    """
    if not settings.initial_model:
        return None
    path = Path(settings.initial_model).expanduser()
    if path.is_dir():
        path = path / MODEL_FILE
    try:
        model, meta = load_model(path)
    except (FileNotFoundError, ValueError) as error:
        raise ConfigError(_KEY, str(error)) from None
    file_network = {"model": meta["model"], "image-size": meta["image_size"],
                    "standardise-input": meta.get("standardise_input", False)}
    for key, theirs in file_network.items():
        ours = getattr(settings, key.replace("-", "_"))
        if theirs != ours:
            raise ConfigError(_KEY, f"{path} holds a model with {key} {theirs!r}, but this run's {key} is {ours!r}; "
                                    f"start from a model file of the run's network, or set {key} = {theirs!r}")
    return InitialModel(path.resolve(), _file_sha256(path), model.state_dict())

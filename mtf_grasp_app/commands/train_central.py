"""``mtf-grasp train-central``: one model trained on all training data.

This is the upper bound of every federated result: the same data, preprocessing, split, model and
local training loop (:func:`mtf_grasp_app.grasp.training.train_local`) as the robots use, without
partitioning. Each epoch is one :func:`train_local` call, so Adam restarts every epoch exactly as
it restarts every federated round; the test split is evaluated after every epoch.

Two baselines are reported next to it, the floor any trained model must clear:

* **untrained** — the freshly initialised model (the same weights training starts from);
* **fixed grasp** — always the same grasp: the crop centre, horizontal, with the training set's
  median opening (and the jaw size rule of :mod:`mtf_grasp_app.grasp.decode`).

The data, model, batch size, learning rate, optimiser (and SGD's momentum), seed and augmentation are a run's
:class:`~mtf_grasp_app.settings.RunSettings` (``--run-config`` or the flags, defaults from
pyproject); only the centralised schedule (:class:`CentralSchedule`: epochs, per-epoch learning-rate
schedule, zoom) is its own.

Outputs (``--out``): ``model.pt`` (state dict, model name, image size, crop size, dataset, the built-in
set's generator version, the held-out split's split, test fraction and seed;
:func:`mtf_grasp_app.grasp.checkpoint.save_model`) and ``history.json`` (per-epoch figures and the baselines).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from flwr.common import log

from mtf_grasp_app.commands.options import add_run_config_option, add_setting_options, settings_from_args
from mtf_grasp_app.data.dataset import GraspDataset
from mtf_grasp_app.data.loading import DataSplits, load_data
from mtf_grasp_app.federation.logs import use_flower_console
from mtf_grasp_app.grasp.checkpoint import MODEL_FILE, save_model
from mtf_grasp_app.grasp.decode import JAW_FRACTION
from mtf_grasp_app.grasp.geometry import Grasp
from mtf_grasp_app.grasp.metric import grasp_accuracy
from mtf_grasp_app.grasp.models import build_model
from mtf_grasp_app.grasp.threads import configure_threads
from mtf_grasp_app.grasp.training import EvalStats, evaluate, train_local
from mtf_grasp_app.settings import RunSettings

__all__ = [
    "LR_SCHEDULES",
    "PAPER_SCHEDULE_EPOCHS",
    "CentralResult",
    "CentralSchedule",
    "configure_parser",
    "epoch_learning_rate",
    "fixed_grasp_accuracy",
    "run",
    "train_central",
]

#: Per-epoch learning-rate schedules of :func:`train_central`.
LR_SCHEDULES = ("cosine", "constant")

#: Epochs of the centralised default: the image passes of the federated paper schedule (10 rounds;
#: every round e_r = 15 epochs over the training set by all robots, and e_t = 5 more by the
#: top-level robots holding beta = 0.5 of it): 10 x (15 + 0.5 x 5) = 175 epochs of the 797
#: training images, 139,475 passes. The upper bound gets at least the compute it bounds.
PAPER_SCHEDULE_EPOCHS = 175


def epoch_learning_rate(lr: float, schedule: str, epoch: int, epochs: int) -> float:
    """Learning rate of epoch ``epoch`` (1-based) of ``epochs`` under ``schedule``."""
    if schedule == "constant":
        return lr
    if schedule == "cosine":
        return lr * (1.0 + math.cos(math.pi * (epoch - 1) / epochs)) / 2.0
    raise ValueError(f"unknown lr_schedule {schedule!r}; expected one of {', '.join(LR_SCHEDULES)}")




@dataclass(frozen=True)
class CentralSchedule:
    """What centralised training adds to a run's settings (its defaults were measured in docs/pipeline.md).

    Attributes
    ----------
    epochs : int
        Passes over the whole training split; one :func:`train_local` call each. The default,
        :data:`PAPER_SCHEDULE_EPOCHS`, is the compute of the federated paper schedule.
    lr_schedule : {"constant", "cosine"}
        ``"constant"``: the run's ``lr`` throughout. ``"cosine"`` (the default): epoch ``e``
        (1-based) trains at ``lr * (1 + cos(pi * (e - 1) / epochs)) / 2``, from ``lr`` down towards 0,
        so the last epochs settle instead of swinging by ±5 points as at a constant rate.
    zoom : tuple of float or None
        Random centre-zoom range for training images (e.g. ``(0.5, 1.0)``); None = none.
    eval_batch_size : int
        Images per forward pass when evaluating.
    """

    epochs: int = PAPER_SCHEDULE_EPOCHS
    lr_schedule: str = "cosine"
    zoom: tuple[float, float] | None = None
    eval_batch_size: int = 32

    def __post_init__(self) -> None:
        if self.epochs < 0:
            raise ValueError(f"epochs must be >= 0, got {self.epochs}")
        epoch_learning_rate(1.0, self.lr_schedule, 1, 1)  # rejects an unknown schedule before any work


@dataclass
class CentralResult:
    """What :func:`train_central` measured (``history.json`` is its :func:`dataclasses.asdict`)."""

    config: dict[str, Any]  # the run config and the schedule
    num_train: int
    num_test: int
    baselines: dict[str, Any]  # "untrained" and "fixed_grasp"
    epochs: list[dict[str, float]]  # epoch, train_loss, test_loss, test_accuracy, seconds, lr
    final_accuracy: float
    seconds: float
    checkpoint: str | None = None
    history: str | None = None


def fixed_grasp_accuracy(data: DataSplits) -> tuple[float, dict[str, float]]:
    """Accuracy on the test split of one fixed grasp: crop centre, horizontal, median opening.

    Returns
    -------
    tuple
        The accuracy and the grasp used (``x, y, angle, length, width`` in model-input pixels).
    """
    openings = np.concatenate(
        [np.linalg.norm(g[:, 1] - g[:, 0], axis=-1) for g in data.train.grasps if len(g)]
    )
    opening = float(np.median(openings))
    centre = (data.train.image_size - 1) / 2.0
    grasp = Grasp(centre, centre, 0.0, opening, JAW_FRACTION * opening)
    accuracy = grasp_accuracy([grasp] * len(data.test), data.test.grasps)
    return float(accuracy), {"x": centre, "y": centre, "angle": 0.0, "length": opening, "width": grasp.width}


def _baselines(net: torch.nn.Module, data: DataSplits, test_set: GraspDataset,
               eval_batch_size: int) -> tuple[EvalStats, dict[str, Any]]:
    """The floor: the untrained model and one fixed grasp, on the test split."""
    untrained = evaluate(net, test_set, batch_size=eval_batch_size)
    fixed_accuracy, fixed_grasp = fixed_grasp_accuracy(data)
    return untrained, {
        "untrained": {"test_accuracy": untrained.accuracy, "test_loss": untrained.loss},
        "fixed_grasp": {"test_accuracy": fixed_accuracy, "grasp": fixed_grasp},
    }


def _train_epochs(net: torch.nn.Module, settings: RunSettings, schedule: CentralSchedule, train_set: GraspDataset,
                  test_set: GraspDataset) -> list[dict[str, float]]:
    """One :func:`train_local` call and one test evaluation per epoch."""
    history: list[dict[str, float]] = []
    for epoch in range(1, schedule.epochs + 1):
        epoch_lr = epoch_learning_rate(settings.lr, schedule.lr_schedule, epoch, schedule.epochs)
        stats = train_local(net, train_set, epochs=1, batch_size=settings.batch_size, lr=epoch_lr,
                            seed=settings.seed + epoch, optimizer=settings.optimizer, momentum=settings.momentum)
        result = evaluate(net, test_set, batch_size=schedule.eval_batch_size)
        history.append({"epoch": epoch, "train_loss": stats.loss, "test_loss": result.loss,
                        "test_accuracy": result.accuracy, "seconds": stats.seconds, "lr": epoch_lr})
        log(logging.INFO, "epoch %d/%d: train loss %.4f, test loss %.4f, test accuracy %.1f%% (%.1f s)", epoch,
            schedule.epochs, stats.loss, result.loss, 100 * result.accuracy, stats.seconds)
    return history


def train_central(settings: RunSettings, schedule: CentralSchedule | None = None,
                  out: str | Path | None = None) -> CentralResult:
    """Train one model on the whole training split, evaluating the test split after every epoch.

    Parameters
    ----------
    settings : RunSettings
        The run's data (``settings.data``), ``model``, ``batch_size``, ``lr``, ``optimizer``,
        ``momentum`` (SGD's), ``augment``, ``augment_mirror`` and ``seed`` (which seeds the split, the
        weights, the shuffling and the augmentation).
    schedule : CentralSchedule, optional
        Epochs, learning-rate schedule and zoom (default ``CentralSchedule()``).
    out : str or Path or None
        Folder for ``model.pt`` and ``history.json``; None writes nothing.

    Returns
    -------
    CentralResult
    """
    schedule = schedule or CentralSchedule()
    started = time.perf_counter()
    data = load_data(settings.data)
    train_set = GraspDataset(data.train, augment=settings.augment, zoom=schedule.zoom, seed=settings.seed,
                             mirror=settings.augment_mirror)
    test_set = GraspDataset(data.test, augment=False)
    torch.manual_seed(settings.seed)
    net = build_model(settings.model, standardise_input=settings.standardise_input)
    untrained, baselines = _baselines(net, data, test_set, schedule.eval_batch_size)
    log(logging.INFO, "train-central %s on %s: %d train / %d test images; baselines: untrained %.1f%%, fixed grasp "
        "%.1f%%", settings.model, settings.dataset, len(data.train), len(data.test), 100 * untrained.accuracy,
        100 * baselines["fixed_grasp"]["test_accuracy"])
    history = _train_epochs(net, settings, schedule, train_set, test_set)
    config = {**settings.to_run_config(), **{f"central-{k.replace('_', '-')}": v for k, v in
                                             dataclasses.asdict(schedule).items()}}
    result = CentralResult(config=json.loads(json.dumps(config)), num_train=len(data.train), num_test=len(data.test),
                           baselines=baselines, epochs=history,
                           final_accuracy=history[-1]["test_accuracy"] if history else untrained.accuracy,
                           seconds=time.perf_counter() - started)
    if out is not None:
        _write_outputs(Path(out), net, settings, schedule, data, result)
    return result


def _write_outputs(folder: Path, net: torch.nn.Module, settings: RunSettings, schedule: CentralSchedule,
                   data: DataSplits, result: CentralResult) -> None:
    """``model.pt`` (the one model format) and ``history.json``."""
    checkpoint = save_model(
        folder / MODEL_FILE, settings.model, net.state_dict(), settings.image_size,
        data.train.crop_size,  # None: whole images (Jacquard)
        standardise_input=settings.standardise_input,
        dataset=settings.dataset, synthetic_version=settings.data.builtin_version, epochs=schedule.epochs,
        test_accuracy=float(result.final_accuracy), split=settings.data.split,
        test_fraction=settings.data.test_fraction, seed=settings.seed,
    )
    history_path = folder / "history.json"
    result.checkpoint, result.history = str(checkpoint), str(history_path)
    history_path.write_text(json.dumps(dataclasses.asdict(result), indent=2) + "\n")
    log(logging.INFO, "saved %s and %s", checkpoint, history_path)


#: Run-config keys the command offers as flags (the rest via --run-config).
SETTING_FLAGS = ("dataset", "data-dir", "categories", "synthetic-version", "model", "image-size", "crop-size",
                 "batch-size", "lr", "optimizer", "momentum", "standardise-input", "seed", "split", "test-fraction",
                 "augment", "augment-mirror")


def configure_parser(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``mtf-grasp train-central``."""
    defaults = CentralSchedule()
    add_run_config_option(parser)
    add_setting_options(parser, SETTING_FLAGS)
    parser.add_argument("--epochs", type=int, default=defaults.epochs, help=f"default {defaults.epochs}")
    parser.add_argument("--lr-schedule", choices=LR_SCHEDULES, default=defaults.lr_schedule,
                        help="per-epoch learning rate: cosine decay or constant")
    parser.add_argument("--zoom", type=float, nargs=2, metavar=("LOW", "HIGH"), default=None,
                        help="random centre zoom range, e.g. 0.5 1.0")
    parser.add_argument("--threads", type=int, default=None,
                        help="torch threads (default: MTF_GRASP_THREADS or all cores)")
    parser.add_argument("--out", type=Path, default=Path("outputs/central"),
                        help="folder for model.pt and history.json")


def run(args: argparse.Namespace) -> int:
    """Run ``mtf-grasp train-central``; prints the per-epoch table and the baselines."""
    use_flower_console()
    configure_threads(args.threads)
    settings = settings_from_args(args, SETTING_FLAGS)
    schedule = CentralSchedule(epochs=args.epochs, lr_schedule=args.lr_schedule,
                               zoom=None if args.zoom is None else (args.zoom[0], args.zoom[1]))
    result = train_central(settings, schedule, out=args.out)
    baselines = result.baselines
    print(f"{result.num_train} train / {result.num_test} test images, model {settings.model}")
    print(f"baseline untrained model : accuracy {baselines['untrained']['test_accuracy']:.1%}")
    print(f"baseline fixed grasp     : accuracy {baselines['fixed_grasp']['test_accuracy']:.1%}")
    print(f"{'epoch':>5}  {'train loss':>10}  {'test loss':>9}  {'accuracy':>8}  {'seconds':>7}")
    for row in result.epochs:
        print(f"{row['epoch']:>5}  {row['train_loss']:>10.4f}  {row['test_loss']:>9.4f}  "
              f"{row['test_accuracy']:>8.1%}  {row['seconds']:>7.1f}")
    print(f"final test accuracy {result.final_accuracy:.1%} in {result.seconds:.0f} s")
    if result.checkpoint:
        print(f"checkpoint {result.checkpoint}, history {result.history}")
    return 0

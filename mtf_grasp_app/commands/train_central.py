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

Outputs (``--out``): ``model.pt`` (the weights with the run config whole, the epochs and the final test
accuracy; :func:`mtf_grasp_app.grasp.checkpoint.save_model`) and ``history.json`` (per-epoch figures and the
baselines).

``--initial-model PATH`` (run config ``initial-model``) starts from a saved model of the same network
instead of fresh weights (:mod:`mtf_grasp_app.federation.initial_model`); the "untrained" baseline is
then that model before training, and ``history.json`` and ``model.pt`` record the file's path and SHA-256.

``--folds K [--fold-by image|object]`` (:func:`cross_validate`) measures instead by K-fold cross-validation,
for sets too small for one held-out split to say much: every image is scored once, by a model
trained the same way on the other folds. It prints each fold's accuracy with its 95 % Wilson
interval, the mean over folds with its t interval and the pooled ``k/n`` with its Wilson interval
(:mod:`mtf_grasp_app.grasp.stats`), and writes ``folds.json`` and ``folds.csv`` (no ``model.pt``).
"""

from __future__ import annotations

import argparse
import csv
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
from mtf_grasp_app.data.loading import fold_object_ids as data_fold_object_ids
from mtf_grasp_app.data.preprocess import PreparedArrays
from mtf_grasp_app.data.splits import FOLD_BY, fold_indices
from mtf_grasp_app.federation.initial_model import load_initial_model, model_file_fields
from mtf_grasp_app.federation.logs import use_flower_console
from mtf_grasp_app.grasp.checkpoint import MODEL_FILE, save_model
from mtf_grasp_app.grasp.decode import JAW_FRACTION
from mtf_grasp_app.grasp.geometry import Grasp
from mtf_grasp_app.grasp.metric import grasp_accuracy
from mtf_grasp_app.grasp.models import build_model
from mtf_grasp_app.grasp.stats import describe_share, mean_interval, wilson_interval
from mtf_grasp_app.grasp.threads import configure_threads
from mtf_grasp_app.grasp.training import EvalStats, evaluate, train_local
from mtf_grasp_app.settings import ConfigError, RunSettings

__all__ = [
    "LR_SCHEDULES",
    "PAPER_SCHEDULE_EPOCHS",
    "CentralResult",
    "CentralSchedule",
    "CrossValidation",
    "FoldResult",
    "configure_parser",
    "cross_validate",
    "epoch_learning_rate",
    "fixed_grasp_accuracy",
    "fold_object_ids",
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
    initial_model: dict[str, str] | None = None  # path and sha256 of run config initial-model's file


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
                  out: str | Path | None = None, data: DataSplits | None = None) -> CentralResult:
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
    data : DataSplits, optional
        The train and test parts to use instead of ``settings.data``'s split (one fold of
        :func:`cross_validate`); pass ``out=None`` with it, since ``model.pt`` records the settings' split.

    Returns
    -------
    CentralResult
    """
    schedule = schedule or CentralSchedule()
    started = time.perf_counter()
    initial = load_initial_model(settings)  # before the data: a wrong file stops at once
    data = load_data(settings.data) if data is None else data
    train_set = GraspDataset(data.train, augment=settings.augment, zoom=schedule.zoom, seed=settings.seed,
                             mirror=settings.augment_mirror)
    test_set = GraspDataset(data.test, augment=False)
    torch.manual_seed(settings.seed)
    net = build_model(settings.model, standardise_input=settings.standardise_input)
    if initial is not None:
        net.load_state_dict(initial.state_dict)
        log(logging.INFO, "starting from %s (sha256 %s)", initial.path, initial.sha256[:12])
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
                           seconds=time.perf_counter() - started,
                           initial_model=None if initial is None else initial.record())
    if out is not None:
        _write_outputs(Path(out), net, settings, schedule, data, result)
    return result


def _write_outputs(folder: Path, net: torch.nn.Module, settings: RunSettings, schedule: CentralSchedule,
                   data: DataSplits, result: CentralResult) -> None:
    """``model.pt`` (the one model format) and ``history.json``."""
    checkpoint = save_model(
        folder / MODEL_FILE, net.state_dict(), settings.to_run_config(),
        input_crop_size=data.train.crop_size,  # None: whole images (Jacquard)
        epochs=schedule.epochs, test_accuracy=float(result.final_accuracy), **model_file_fields(result.initial_model),
    )
    history_path = folder / "history.json"
    result.checkpoint, result.history = str(checkpoint), str(history_path)
    history_path.write_text(json.dumps(dataclasses.asdict(result), indent=2) + "\n")
    log(logging.INFO, "saved %s and %s", checkpoint, history_path)


# ----------------------------------------------------------------------------------- cross-validation
@dataclass
class FoldResult:
    """One fold: a model trained on the other folds, scored on this one (its last epoch's accuracy)."""

    fold: int  # 1-based
    num_train: int
    num_test: int
    successes: int
    accuracy: float
    interval: tuple[float, float]  # 95 % Wilson interval of successes / num_test
    test_loss: float
    baselines: dict[str, float]  # "untrained" and "fixed_grasp" accuracy on this fold
    sample_ids: list[str]  # the fold's images
    object_ids: list[str]  # the fold's objects, in order of first appearance
    seconds: float


@dataclass
class CrossValidation:
    """What :func:`cross_validate` measured (``folds.json`` is its :func:`dataclasses.asdict`).

    ``mean_accuracy ± mean_half_width`` is Student's t interval over the folds' accuracies
    (:func:`~mtf_grasp_app.grasp.stats.mean_interval`); ``pooled_*`` count every image once, each
    scored by the model that did not train on it, with the Wilson interval of the pooled share.
    """

    config: dict[str, Any]
    fold_by: str
    num_images: int
    num_objects: int
    folds: list[FoldResult]
    mean_accuracy: float
    mean_half_width: float
    pooled_successes: int
    pooled_count: int
    pooled_interval: tuple[float, float]
    seconds: float
    summary: str | None = None
    table: str | None = None


def _all_images(data: DataSplits) -> PreparedArrays:
    """The train and test parts of ``data`` as one set, in sample-id order."""
    parts = (data.train, data.test)
    rows = [(part, row) for part in parts for row in range(len(part))]
    rows.sort(key=lambda item: item[0].sample_ids[item[1]])
    categories = None if any(part.categories is None for part in parts) else [p.categories[r] for p, r in rows]
    return PreparedArrays(
        inputs=np.stack([np.asarray(p.inputs[r]) for p, r in rows]), grasps=[p.grasps[r] for p, r in rows],
        sample_ids=[p.sample_ids[r] for p, r in rows], object_ids=[p.object_ids[r] for p, r in rows],
        categories=categories, image_size=data.train.image_size, crop_size=data.train.crop_size,
        transforms=np.stack([p.transforms[r] for p, r in rows]), cache_path=data.train.cache_path,
    )


def fold_object_ids(settings: RunSettings, images: PreparedArrays) -> list[str]:
    """Each image's object, as federated folds take it (:func:`mtf_grasp_app.data.loading.fold_object_ids`)."""
    return data_fold_object_ids(settings.data, images)


def cross_validate(settings: RunSettings, folds: int, fold_by: str = "image", schedule: CentralSchedule | None = None,
                   out: str | Path | None = None) -> CrossValidation:
    """K-fold cross-validation of :func:`train_central` on every image of ``settings.data``.

    The images (train and test parts of the settings' split together) are cut into ``folds`` folds
    (:func:`~mtf_grasp_app.data.splits.fold_indices`): ``fold_by="image"`` shuffles them with the
    seed, ``"object"`` keeps every view of one object in one fold (objects from
    :func:`fold_object_ids`). Each fold is scored by a model trained from scratch, with the
    settings and ``schedule``, on the other folds, so every image is scored exactly once.

    Parameters
    ----------
    settings : RunSettings
        As for :func:`train_central`; ``split`` and ``test-fraction`` play no part.
    folds : int
        K, at least 2 and at most the number of images (objects for ``fold_by="object"``).
    fold_by : {"image", "object"}
        What one fold keeps together.
    schedule : CentralSchedule, optional
        Each fold's training schedule (default ``CentralSchedule()``).
    out : str or Path or None
        Folder for ``folds.json`` and ``folds.csv``; None writes nothing. No ``model.pt`` is
        written: a fold's model is only ever scored on its fold, which the model file's held-out
        protocol (split, test fraction, seed) cannot name.

    Returns
    -------
    CrossValidation

    Raises
    ------
    ConfigError
        ``fold_by="object"`` where no image has an object of its own (no ``z.txt``): key ``categories``.
    ValueError
        Fewer images (objects) than folds, or an unknown ``fold_by``.
    """
    schedule = schedule or CentralSchedule()
    started = time.perf_counter()
    data = load_data(settings.data)
    images = _all_images(data)
    object_ids = fold_object_ids(settings, images)
    if fold_by == "object" and object_ids == images.sample_ids:
        raise ConfigError("categories", "object-wise folds need each image's object; give Cornell's z.txt as "
                                        "categories (or put it in data-dir)")
    parts = fold_indices(fold_by, object_ids, folds, settings.seed)
    if settings.initial_model:
        log(logging.WARNING, "every fold starts from %s: images that model trained on are no longer held out",
            settings.initial_model)
    results = []
    for number, test_idx in enumerate(parts, start=1):
        train_idx = np.setdiff1d(np.arange(len(images)), test_idx)
        train, test = images.subset(train_idx), images.subset(test_idx)
        fold_data = dataclasses.replace(data, train=train, test=test, train_categories=list(train.categories or []))
        log(logging.INFO, "fold %d/%d: %d train / %d test images", number, folds, len(train), len(test))
        result = train_central(settings, schedule, out=None, data=fold_data)
        successes = round(result.final_accuracy * result.num_test)  # accuracy is successes / count exactly
        results.append(FoldResult(
            fold=number, num_train=result.num_train, num_test=result.num_test, successes=successes,
            accuracy=successes / result.num_test, interval=wilson_interval(successes, result.num_test),
            test_loss=result.epochs[-1]["test_loss"] if result.epochs else result.baselines["untrained"]["test_loss"],
            baselines={name: row["test_accuracy"] for name, row in result.baselines.items()},
            sample_ids=list(test.sample_ids), object_ids=list(dict.fromkeys(object_ids[i] for i in test_idx)),
            seconds=result.seconds))
    mean, half, _ = mean_interval([r.accuracy for r in results])
    pooled = sum(r.successes for r in results)
    config = {**settings.to_run_config(), "central-folds": folds, "central-fold-by": fold_by,
              **{f"central-{k.replace('_', '-')}": v for k, v in dataclasses.asdict(schedule).items()}}
    validation = CrossValidation(
        config=json.loads(json.dumps(config)), fold_by=fold_by, num_images=len(images),
        num_objects=len(set(object_ids)), folds=results, mean_accuracy=mean, mean_half_width=half,
        pooled_successes=pooled, pooled_count=len(images), pooled_interval=wilson_interval(pooled, len(images)),
        seconds=time.perf_counter() - started)
    if out is not None:
        _write_folds(Path(out), validation)
    return validation


#: Columns of ``folds.csv``: one row per fold, then a ``pooled`` row.
FOLD_CSV_COLUMNS = ("fold", "train_images", "test_images", "successes", "accuracy", "ci95_low", "ci95_high",
                    "objects", "fixed_grasp_accuracy", "untrained_accuracy")


def _write_folds(folder: Path, validation: CrossValidation) -> None:
    """``folds.json`` (everything) and ``folds.csv`` (the per-fold table and the pooled row)."""
    folder.mkdir(parents=True, exist_ok=True)
    summary, table = folder / "folds.json", folder / "folds.csv"
    validation.summary, validation.table = str(summary), str(table)
    with table.open("w", newline="") as handle:
        writer = csv.writer(handle, lineterminator="\n")
        writer.writerow(FOLD_CSV_COLUMNS)
        for r in validation.folds:
            writer.writerow([r.fold, r.num_train, r.num_test, r.successes, r.accuracy, *r.interval,
                             " ".join(r.object_ids), r.baselines["fixed_grasp"], r.baselines["untrained"]])
        pooled = validation.pooled_successes / validation.pooled_count
        writer.writerow(["pooled", "", validation.pooled_count, validation.pooled_successes, pooled,
                         *validation.pooled_interval, "", "", ""])
    summary.write_text(json.dumps(dataclasses.asdict(validation), indent=2) + "\n")
    log(logging.INFO, "saved %s and %s", summary, table)


def _print_folds(validation: CrossValidation, settings: RunSettings, epochs: int) -> None:
    """Each fold's accuracy with its Wilson interval, the mean over folds and the pooled share."""
    count = len(validation.folds)
    print(f"{count}-fold cross-validation by {validation.fold_by} of {validation.num_images} {settings.dataset} "
          f"images ({validation.num_objects} objects), model {settings.model}, {epochs} epochs per fold")
    print(f"{'fold':>4}  {'train':>5}  {'test':>4}  {'objects':>7}  accuracy (95% Wilson interval)")
    for r in validation.folds:
        print(f"{r.fold:>4}  {r.num_train:>5}  {r.num_test:>4}  {len(r.object_ids):>7}  "
              f"{describe_share(r.successes, r.num_test)}")
    if count > 1:
        print(f"mean over {count} folds: {validation.mean_accuracy:.1%} ± {100 * validation.mean_half_width:.1f} "
              f"points (95% t interval, {count - 1} degree{'s' if count > 2 else ''} of freedom)")
    print(f"pooled, every image scored once: {describe_share(validation.pooled_successes, validation.pooled_count)}")
    fixed = sum(round(r.baselines["fixed_grasp"] * r.num_test) for r in validation.folds)
    print(f"baseline fixed grasp, pooled: {describe_share(fixed, validation.pooled_count)}")
    print(f"in {validation.seconds:.0f} s")
    if validation.summary:
        print(f"summary {validation.summary}, table {validation.table}")


#: Run-config keys the command offers as flags (the rest via --run-config).
SETTING_FLAGS = ("dataset", "data-dir", "categories", "synthetic-version", "model", "image-size", "crop-size",
                 "batch-size", "lr", "optimizer", "momentum", "standardise-input", "seed", "split", "test-fraction",
                 "augment", "augment-mirror", "initial-model")


def _fold_count(text: str) -> int:
    """``--folds``: an integer of at least 2."""
    try:
        folds = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if folds < 2:
        raise argparse.ArgumentTypeError(f"cross-validation needs at least 2 folds, got {folds}")
    return folds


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
                        help="folder for model.pt and history.json (with --folds: folds.json and folds.csv)")
    parser.add_argument("--folds", type=_fold_count, default=None, metavar="K",
                        help="K-fold cross-validation instead of one split: K models, each scored on its fold")
    parser.add_argument("--fold-by", choices=FOLD_BY, default="image",
                        help="with --folds: shuffle images with the seed (image), or keep every view of an object "
                             "in one fold (object; objects from Cornell's z.txt: --categories or data-dir)")


def run(args: argparse.Namespace) -> int:
    """Run ``mtf-grasp train-central``; prints the per-epoch table and the baselines."""
    use_flower_console()
    configure_threads(args.threads)
    settings = settings_from_args(args, SETTING_FLAGS)
    schedule = CentralSchedule(epochs=args.epochs, lr_schedule=args.lr_schedule,
                               zoom=None if args.zoom is None else (args.zoom[0], args.zoom[1]))
    if args.folds is not None:
        _print_folds(cross_validate(settings, args.folds, args.fold_by, schedule, out=args.out), settings,
                     schedule.epochs)
        return 0
    result = train_central(settings, schedule, out=args.out)
    baselines = result.baselines
    print(f"{result.num_train} train / {result.num_test} test images, model {settings.model}")
    if result.initial_model is not None:
        print(f"started from {result.initial_model['path']} (sha256 {result.initial_model['sha256'][:12]})")
    start = "initial model   " if result.initial_model is not None else "untrained model "
    print(f"baseline {start}: accuracy {baselines['untrained']['test_accuracy']:.1%}")
    print(f"baseline fixed grasp     : accuracy {baselines['fixed_grasp']['test_accuracy']:.1%}")
    print(f"{'epoch':>5}  {'train loss':>10}  {'test loss':>9}  {'accuracy':>8}  {'seconds':>7}")
    for row in result.epochs:
        print(f"{row['epoch']:>5}  {row['train_loss']:>10.4f}  {row['test_loss']:>9.4f}  "
              f"{row['test_accuracy']:>8.1%}  {row['seconds']:>7.1f}")
    successes = round(result.final_accuracy * result.num_test)
    print(f"final test accuracy {describe_share(successes, result.num_test)} in {result.seconds:.0f} s")
    if result.checkpoint:
        print(f"checkpoint {result.checkpoint}, history {result.history}")
    return 0

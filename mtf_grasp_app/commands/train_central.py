"""``mtf-grasp train-central``: one model trained on all training data.

This is the upper bound of every federated result: the same data, preprocessing, split, model and
local training loop (:func:`mtf_grasp_app.grasp.training.train_local`) as the robots use, without
partitioning. Each epoch is one :func:`train_local` call, so Adam restarts every epoch exactly as
it restarts every federated round; the test split is evaluated after every epoch.

Two baselines are reported next to it, the floor any trained model must clear:

* **untrained** — the freshly initialised model (the same weights training starts from);
* **fixed grasp** — always the same grasp: the crop centre, horizontal, with the training set's
  median opening (and the jaw size rule of :mod:`mtf_grasp_app.grasp.decode`).

Outputs (``--out``): ``model.pt`` (state dict, model name, image size, crop size, dataset;
:func:`mtf_grasp_app.grasp.checkpoint.save_model`) and ``history.json`` (per-epoch figures and the baselines).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import time
from pathlib import Path

import numpy as np
import torch
from flwr.common import log
from torch import nn

from mtf_grasp_app.data.dataset import GraspDataset
from mtf_grasp_app.data.loading import DATASETS, DataSpec, DataSplits, load_data
from mtf_grasp_app.data.splits import SPLITS
from mtf_grasp_app.grasp.checkpoint import MODEL_FILE, load_model, save_model

__all__ = [
    "DEFAULTS",
    "LR_SCHEDULES",
    "epoch_learning_rate",
    "configure_parser",
    "fixed_grasp_accuracy",
    "load_checkpoint",
    "run",
    "save_checkpoint",
    "train_central",
]

#: Defaults of :func:`train_central` and the command (measured in docs/pipeline.md).
DEFAULTS: dict[str, object] = {
    "model": "ggcnn-lite",
    "image_size": 96,
    "crop_size": 224,
    "epochs": 40,
    "batch_size": 8,
    "lr": 1e-3,
    "lr_schedule": "constant",
    "optimizer": "adam",
    "seed": 0,
    "split": "image-wise",
    "test_fraction": 0.1,
}


#: Per-epoch learning-rate schedules of :func:`train_central`.
LR_SCHEDULES = ("cosine", "constant")


def epoch_learning_rate(lr: float, schedule: str, epoch: int, epochs: int) -> float:
    """Learning rate of epoch ``epoch`` (1-based) of ``epochs`` under ``schedule``."""
    if schedule == "constant":
        return lr
    if schedule == "cosine":
        return lr * (1.0 + math.cos(math.pi * (epoch - 1) / epochs)) / 2.0
    raise ValueError(f"unknown lr_schedule {schedule!r}; expected one of {', '.join(LR_SCHEDULES)}")


def save_checkpoint(
    path: Path, model: nn.Module, model_name: str, image_size: int, crop_size: int | None, **extra: object
) -> Path:
    """Write ``model``'s ``model.pt`` with :func:`mtf_grasp_app.grasp.checkpoint.save_model`."""
    return save_model(path, model_name, model.state_dict(), image_size, crop_size, **extra)  # type: ignore[arg-type]


def load_checkpoint(path: str | Path) -> tuple[nn.Module, dict[str, object]]:
    """Rebuild a ``model.pt`` with :func:`mtf_grasp_app.grasp.checkpoint.load_model`."""
    return load_model(path)


def fixed_grasp_accuracy(data: DataSplits) -> tuple[float, dict[str, float]]:
    """Accuracy on the test split of one fixed grasp: crop centre, horizontal, median opening.

    Returns
    -------
    tuple
        The accuracy and the grasp used (``x, y, angle, length, width`` in model-input pixels).
    """
    from mtf_grasp_app.grasp.decode import JAW_FRACTION
    from mtf_grasp_app.grasp.geometry import Grasp
    from mtf_grasp_app.grasp.metric import grasp_accuracy

    openings = np.concatenate(
        [np.linalg.norm(g[:, 1] - g[:, 0], axis=-1) for g in data.train.grasps if len(g)]
    )
    opening = float(np.median(openings))
    centre = (data.train.image_size - 1) / 2.0
    grasp = Grasp(centre, centre, 0.0, opening, JAW_FRACTION * opening)
    accuracy = grasp_accuracy([grasp] * len(data.test), data.test.grasps)
    return float(accuracy), {"x": centre, "y": centre, "angle": 0.0, "length": opening, "width": grasp.width}


def train_central(
    dataset: str = "synthetic",
    data_dir: str | Path | None = None,
    categories: str | Path | None = None,
    model: str = str(DEFAULTS["model"]),
    image_size: int = int(DEFAULTS["image_size"]),  # type: ignore[arg-type]
    crop_size: int = int(DEFAULTS["crop_size"]),  # type: ignore[arg-type]
    epochs: int = int(DEFAULTS["epochs"]),  # type: ignore[arg-type]
    batch_size: int = int(DEFAULTS["batch_size"]),  # type: ignore[arg-type]
    lr: float = float(DEFAULTS["lr"]),  # type: ignore[arg-type]
    lr_schedule: str = str(DEFAULTS["lr_schedule"]),
    optimizer: str = str(DEFAULTS["optimizer"]),
    seed: int = int(DEFAULTS["seed"]),  # type: ignore[arg-type]
    split: str = str(DEFAULTS["split"]),
    test_fraction: float = float(DEFAULTS["test_fraction"]),  # type: ignore[arg-type]
    augment: bool = True,
    zoom: tuple[float, float] | None = None,
    out: str | Path | None = None,
    eval_batch_size: int = 32,
) -> dict[str, object]:
    """Train one model on the whole training split, evaluating the test split after every epoch.

    Parameters
    ----------
    dataset, data_dir, categories, image_size, crop_size, split, test_fraction
        Passed to :func:`mtf_grasp_app.data.loading.load_grasp_data` (``seed`` too).
    model : str
        A name from :data:`mtf_grasp_app.grasp.models.MODEL_NAMES`.
    epochs, batch_size, lr, optimizer
        Training schedule; one :func:`~mtf_grasp_app.grasp.training.train_local` call per epoch.
    lr_schedule : {"constant", "cosine"}
        ``"constant"`` (default): ``lr`` throughout. ``"cosine"``: epoch ``e`` (1-based) trains at
        ``lr * (1 + cos(pi * (e - 1) / epochs)) / 2``, from ``lr`` down towards 0 (on the synthetic
        set it learned less in 30 epochs: the default GG-CNN underfits, see docs/pipeline.md).
    seed : int
        Seeds the split, the weights (``torch.manual_seed``), the shuffling and the augmentation.
    augment : bool
        Random multiple-of-90° rotations of the training images.
    zoom : tuple of float or None
        Random centre-zoom range for training images (e.g. ``(0.5, 1.0)``); None = none.
    out : str or Path or None
        Folder for ``model.pt`` and ``history.json``; None writes nothing.
    eval_batch_size : int
        Images per forward pass when evaluating.

    Returns
    -------
    dict
        ``config``, ``num_train``, ``num_test``, ``baselines`` (``untrained`` and ``fixed_grasp``
        accuracy and loss), ``epochs`` (one dict per epoch: ``epoch``, ``train_loss``,
        ``test_loss``, ``test_accuracy``, ``seconds``), ``final_accuracy``, ``seconds`` and, when
        ``out`` is given, ``checkpoint`` and ``history`` paths.
    """
    from mtf_grasp_app.grasp.models import build_model
    from mtf_grasp_app.grasp.training import evaluate, train_local

    if epochs < 0:
        raise ValueError(f"epochs must be >= 0, got {epochs}")
    epoch_learning_rate(lr, lr_schedule, 1, 1)  # rejects an unknown schedule before any work
    config = {
        "dataset": dataset,
        "data_dir": None if data_dir is None else str(data_dir),
        "categories": None if categories is None else str(categories),
        "model": model,
        "image_size": image_size,
        "crop_size": crop_size,
        "epochs": epochs,
        "batch_size": batch_size,
        "lr": lr,
        "lr_schedule": lr_schedule,
        "optimizer": optimizer,
        "seed": seed,
        "split": split,
        "test_fraction": test_fraction,
        "augment": augment,
        "zoom": None if zoom is None else list(zoom),
    }
    started = time.perf_counter()
    data = load_data(DataSpec(dataset, str(data_dir or ""), str(categories or ""), image_size, crop_size, split,
                               test_fraction, seed))
    train_set = GraspDataset(data.train, augment=augment, zoom=zoom, seed=seed)
    test_set = GraspDataset(data.test, augment=False)

    torch.manual_seed(seed)
    net = build_model(model)
    untrained = evaluate(net, test_set, batch_size=eval_batch_size)
    fixed_accuracy, fixed_grasp = fixed_grasp_accuracy(data)
    baselines = {
        "untrained": {"test_accuracy": untrained.accuracy, "test_loss": untrained.loss},
        "fixed_grasp": {"test_accuracy": fixed_accuracy, "grasp": fixed_grasp},
    }
    log(
        logging.INFO,
        f"train-central {model} on {dataset}: {len(data.train)} train / {len(data.test)} test images; "
        f"baselines: untrained {untrained.accuracy:.1%}, fixed grasp {fixed_accuracy:.1%}",
    )

    history: list[dict[str, float]] = []
    for epoch in range(1, epochs + 1):
        epoch_lr = epoch_learning_rate(lr, lr_schedule, epoch, epochs)
        stats = train_local(
            net, train_set, epochs=1, batch_size=batch_size, lr=epoch_lr, seed=seed + epoch, optimizer=optimizer
        )
        result = evaluate(net, test_set, batch_size=eval_batch_size)
        history.append(
            {
                "epoch": epoch,
                "train_loss": stats.loss,
                "test_loss": result.loss,
                "test_accuracy": result.accuracy,
                "seconds": stats.seconds,
                "lr": epoch_lr,
            }
        )
        log(
            logging.INFO,
            f"epoch {epoch}/{epochs}: train loss {stats.loss:.4f}, test loss {result.loss:.4f}, "
            f"test accuracy {result.accuracy:.1%} ({stats.seconds:.1f} s)",
        )

    summary: dict[str, object] = {
        "config": config,
        "num_train": len(data.train),
        "num_test": len(data.test),
        "baselines": baselines,
        "epochs": history,
        "final_accuracy": history[-1]["test_accuracy"] if history else untrained.accuracy,
        "seconds": time.perf_counter() - started,
    }
    if out is not None:
        folder = Path(out)
        checkpoint = save_model(
            folder / MODEL_FILE, model, net.state_dict(), image_size, data.train.crop_size,  # None: whole images
            dataset=dataset, epochs=epochs, test_accuracy=float(summary["final_accuracy"]),  # type: ignore[arg-type]
        )
        history_path = folder / "history.json"
        summary["checkpoint"] = str(checkpoint)
        summary["history"] = str(history_path)
        history_path.write_text(json.dumps(summary, indent=2) + "\n")
        log(logging.INFO, f"saved {checkpoint} and {history_path}")
    return summary


def configure_parser(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``mtf-grasp train-central``."""
    from mtf_grasp_app.grasp.models import MODEL_NAMES

    parser.add_argument("--dataset", choices=DATASETS, default="synthetic", help="dataset reader (default: synthetic)")
    parser.add_argument("--data-dir", type=Path, default=None, help="dataset folder (default synthetic: the built-in set)")
    parser.add_argument("--categories", type=Path, default=None, help="categories CSV or Cornell z.txt")
    parser.add_argument("--model", choices=MODEL_NAMES, default=DEFAULTS["model"])
    parser.add_argument("--image-size", type=int, default=DEFAULTS["image_size"], help="model input side (px)")
    parser.add_argument("--crop-size", type=int, default=DEFAULTS["crop_size"], help="Cornell crop side (px)")
    parser.add_argument("--epochs", type=int, default=DEFAULTS["epochs"])
    parser.add_argument("--batch-size", type=int, default=DEFAULTS["batch_size"])
    parser.add_argument("--lr", type=float, default=DEFAULTS["lr"], help="(initial) learning rate")
    parser.add_argument("--lr-schedule", choices=LR_SCHEDULES, default=DEFAULTS["lr_schedule"], help="per-epoch learning rate: cosine decay or constant")
    parser.add_argument("--optimizer", choices=("adam", "sgd"), default=DEFAULTS["optimizer"])
    parser.add_argument("--seed", type=int, default=DEFAULTS["seed"])
    parser.add_argument("--split", choices=SPLITS, default=DEFAULTS["split"])
    parser.add_argument("--test-fraction", type=float, default=DEFAULTS["test_fraction"])
    parser.add_argument("--no-augment", action="store_true", help="no random 90° rotations")
    parser.add_argument("--zoom", type=float, nargs=2, metavar=("LOW", "HIGH"), default=None, help="random centre zoom range, e.g. 0.5 1.0")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: MTF_GRASP_THREADS or all cores)")
    parser.add_argument("--out", type=Path, default=Path("outputs/central"), help="folder for model.pt and history.json")


def run(args: argparse.Namespace) -> int:
    """Run ``mtf-grasp train-central``; prints the per-epoch table and the baselines."""
    from mtf_grasp_app.grasp.threads import configure_threads

    configure_threads(args.threads)
    summary = train_central(
        dataset=args.dataset, data_dir=args.data_dir, categories=args.categories, model=args.model,
        image_size=args.image_size, crop_size=args.crop_size, epochs=args.epochs, batch_size=args.batch_size,
        lr=args.lr, lr_schedule=args.lr_schedule, optimizer=args.optimizer, seed=args.seed, split=args.split,
        test_fraction=args.test_fraction, augment=not args.no_augment,
        zoom=None if args.zoom is None else tuple(args.zoom), out=args.out,
    )
    baselines = summary["baselines"]
    print(f"{summary['num_train']} train / {summary['num_test']} test images, model {args.model}")
    print(f"baseline untrained model : accuracy {baselines['untrained']['test_accuracy']:.1%}")  # type: ignore[index]
    print(f"baseline fixed grasp     : accuracy {baselines['fixed_grasp']['test_accuracy']:.1%}")  # type: ignore[index]
    print(f"{'epoch':>5}  {'train loss':>10}  {'test loss':>9}  {'accuracy':>8}  {'seconds':>7}")
    for row in summary["epochs"]:  # type: ignore[union-attr]
        print(
            f"{row['epoch']:>5}  {row['train_loss']:>10.4f}  {row['test_loss']:>9.4f}  "
            f"{row['test_accuracy']:>8.1%}  {row['seconds']:>7.1f}"
        )
    print(f"final test accuracy {summary['final_accuracy']:.1%} in {summary['seconds']:.0f} s")
    if "checkpoint" in summary:
        print(f"checkpoint {summary['checkpoint']}, history {summary['history']}")
    return 0

"""The local training loop shared by centralised training and every federated robot.

* :func:`train_local` runs ``epochs`` epochs of a fresh optimiser over a dataset and reports how
  many optimiser steps it took (FedNova's ``τ``);
* :func:`evaluate` scores a model with the rectangle metric.

Both run on the device their ``device`` argument names (the model is moved there first), else on
the one the model's parameters live on; batches follow the model (pinned host memory and
asynchronous copies for CUDA, :func:`mtf_grasp_app.grasp.devices.loader_options`), and the
optimiser, created after the move, keeps its state there too. (Which device a setting means is
:mod:`mtf_grasp_app.grasp.devices`' business, how many threads a trainer uses
:mod:`mtf_grasp_app.grasp.threads`', which optimisers exist :mod:`mtf_grasp_app.grasp.optim`'s.)

Datasets yield ``(x, y)``: input ``(4, S, S)`` and target maps ``(4, S, S)`` float32 tensors. For
evaluation the dataset also exposes ``ground_truth(i) -> np.ndarray (k, 4, 2)``, the positive
rectangles of item ``i`` in the same ``S x S`` pixel frame as ``x``.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.data import DataLoader, Dataset

from mtf_grasp_app.grasp.decode import decode_grasps
from mtf_grasp_app.grasp.devices import loader_options
from mtf_grasp_app.grasp.metric import is_grasp_success
from mtf_grasp_app.grasp.optim import make_optimizer

__all__ = [
    "grasp_loss",
    "grasp_loss_terms",
    "TrainStats",
    "train_local",
    "EvalStats",
    "evaluate",
    "top_grasp_succeeds",
    "oracle_accuracy",
    "GroundTruthDataset",
]

logger = logging.getLogger(__name__)


def grasp_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Training loss: the sum of :func:`grasp_loss_terms`; each map (quality, cos 2θ, sin 2θ, width) weighs the same."""
    return grasp_loss_terms(pred, target).sum()


def grasp_loss_terms(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Each map's term of :func:`grasp_loss`: smooth L1 (β = 1) averaged over pixels and batch.

    Smooth L1 is GR-ConvNet's choice; with targets in ``[-1, 1]`` it acts as a halved MSE for
    small errors and as L1 for large ones, so early, badly wrong predictions do not dominate.

    Parameters
    ----------
    pred, target : torch.Tensor
        ``(B, 4, S, S)``.

    Returns
    -------
    torch.Tensor
        ``(4,)``: quality, cos 2θ, sin 2θ, width.
    """
    if pred.shape != target.shape or pred.ndim != 4 or pred.shape[1] != 4:
        raise ValueError(
            f"pred and target must both be (B, 4, S, S); got {tuple(pred.shape)} and {tuple(target.shape)}"
        )
    return F.smooth_l1_loss(pred, target, reduction="none", beta=1.0).mean(dim=(0, 2, 3))


@dataclass
class TrainStats:
    """What one call of :func:`train_local` did.

    Attributes
    ----------
    num_steps : int
        Optimiser steps taken (``epochs × ceil(N / batch_size)``), FedNova's ``τ``.
    num_examples : int
        Examples in the local dataset ``N`` (the client weight ``n_i``), not ``N × epochs``.
    loss : float
        Mean training loss over every example seen in this call (NaN when no step was taken).
    seconds : float
        Wall-clock duration.
    """

    num_steps: int
    num_examples: int
    loss: float
    seconds: float


@dataclass
class EvalStats:
    """Result of :func:`evaluate`.

    Attributes
    ----------
    accuracy : float
        Rectangle-metric grasp accuracy of the top-1 grasp per image (an image without a peak,
        or whose predicted maps are not finite, is a failure).
    loss : float
        Mean :func:`grasp_loss` per example against the dataset's target maps.
    num_examples : int
        Images evaluated.
    """

    accuracy: float
    loss: float
    num_examples: int


class GroundTruthDataset(Protocol):
    """What :func:`evaluate` needs from a dataset."""

    def __len__(self) -> int: ...

    def __getitem__(self, index: int) -> tuple[torch.Tensor, torch.Tensor]: ...

    def ground_truth(self, index: int) -> np.ndarray:
        """Positive rectangles ``(k, 4, 2)`` of item ``index``, in its input's pixels."""
        ...


def _model_device(model: nn.Module) -> torch.device:
    try:
        return next(model.parameters()).device
    except StopIteration:
        return torch.device("cpu")


def _place(model: nn.Module, device: torch.device | str | None) -> torch.device:
    """Move ``model`` to ``device`` (None: leave it where it is); return where it now lives."""
    if device is not None:
        model.to(device)
    return _model_device(model)


def train_local(
    model: nn.Module,
    dataset: Dataset,
    epochs: int,
    batch_size: int,
    lr: float,
    seed: int,
    optimizer: str = "adam",
    momentum: float = 0.0,
    weight_decay: float = 0.0,
    device: torch.device | str | None = None,
) -> TrainStats:
    """Train ``model`` in place for ``epochs`` epochs over ``dataset`` with a fresh optimiser.

    Parameters
    ----------
    model : nn.Module
        Trained in place, on ``device`` or else on the device its parameters live on.
    dataset : Dataset
        Items ``(x, y)``, each ``(4, S, S)`` float32.
    epochs : int
        Full passes over the dataset; 0 takes no step.
    batch_size : int
        Examples per step; the last batch of an epoch may be smaller (it is not dropped).
    lr : float
        Learning rate.
    seed : int
        Seeds the shuffling generator: the same seed, model and data give the same weights.
        (Randomness inside the dataset, e.g. augmentation, is the dataset's own.)
    optimizer : str
        ``"adam"`` or ``"sgd"``; created anew each call (no state carried between rounds).
    momentum : float
        SGD momentum ρ in ``[0, 1)``; ignored (with a warning) by Adam.
    weight_decay : float
        L2 penalty passed to the optimiser.
    device : torch.device or str, optional
        Where to train (a resolved device, see :func:`mtf_grasp_app.grasp.devices.resolve_device`);
        the model is moved there and stays there. None trains where the model is.

    Returns
    -------
    TrainStats
    """
    _check_training_arguments(epochs, batch_size, lr, momentum, weight_decay)
    num_examples = len(dataset)
    if num_examples == 0:
        raise ValueError("train_local got an empty dataset")
    placed = _place(model, device)
    # created after the move (its state lives beside the parameters) and before the early return
    # so a bad optimiser name fails even for epochs=0
    opt = make_optimizer(model, optimizer, lr, momentum, weight_decay)

    start = time.perf_counter()
    if epochs == 0:
        return TrainStats(0, num_examples, float("nan"), time.perf_counter() - start)

    generator = torch.Generator().manual_seed(int(seed))
    loader = DataLoader(
        dataset, batch_size=batch_size, shuffle=True, generator=generator, num_workers=0, drop_last=False,
        **loader_options(placed),
    )
    was_training = model.training
    model.train()
    try:
        num_steps, mean_loss = _run_epochs(model, loader, opt, epochs, placed)
    finally:
        model.train(was_training)
    if not math.isfinite(mean_loss):
        logger.warning("local training loss is %s after %d steps (lr=%s)", mean_loss, num_steps, lr)
    return TrainStats(num_steps, num_examples, mean_loss, time.perf_counter() - start)


def _check_training_arguments(
    epochs: int, batch_size: int, lr: float, momentum: float, weight_decay: float
) -> None:
    if epochs < 0:
        raise ValueError(f"epochs must be >= 0, got {epochs}")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if not lr > 0:
        raise ValueError(f"lr must be > 0, got {lr}")
    if not 0.0 <= momentum < 1.0:
        raise ValueError(f"momentum must be in [0, 1), got {momentum}")
    if weight_decay < 0:
        raise ValueError(f"weight_decay must be >= 0, got {weight_decay}")


def _run_epochs(
    model: nn.Module, loader: DataLoader, opt: torch.optim.Optimizer, epochs: int, device: torch.device,
    loss_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] = grasp_loss,
) -> tuple[int, float]:
    """Optimiser steps over ``epochs`` passes of ``loader``: the step count and the mean loss per example.

    The loss is summed on the device in float64 (the same arithmetic as summing Python floats), so
    a GPU is not made to wait for the host after every step. ``loss_fn`` is :func:`grasp_loss` in
    every caller in the app; the loop benchmark passes variants of it.
    """
    num_steps = 0
    loss_sum = torch.zeros((), dtype=torch.float64, device=device)
    seen = 0
    for _ in range(epochs):
        for x, y in loader:
            x = x.to(device, non_blocking=True)
            y = y.to(device, non_blocking=True)
            opt.zero_grad(set_to_none=True)
            loss = loss_fn(model(x), y)
            loss.backward()
            opt.step()
            num_steps += 1
            loss_sum += loss.detach().double() * len(x)
            seen += len(x)
    return num_steps, float(loss_sum) / seen


@torch.no_grad()
def evaluate(model: nn.Module, dataset: GroundTruthDataset, batch_size: int = 32,
             device: torch.device | str | None = None) -> EvalStats:
    """Mean loss and rectangle-metric accuracy of ``model``'s top-1 grasp on every image.

    The dataset is read in order, as given: pass a dataset without augmentation.

    Parameters
    ----------
    model : nn.Module
        Evaluated in eval mode; its previous mode is restored afterwards.
    dataset : GroundTruthDataset
        Items ``(x, y)`` plus ``ground_truth(i) -> (k, 4, 2)`` rectangles in input pixels.
    batch_size : int
        Images per forward pass.
    device : torch.device or str, optional
        Where to evaluate; the model is moved there (None: where it is).

    Returns
    -------
    EvalStats
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    num_examples = len(dataset)
    if num_examples == 0:
        raise ValueError("evaluate got an empty dataset")
    if not callable(getattr(dataset, "ground_truth", None)):
        raise ValueError(f"{type(dataset).__name__} has no ground_truth(i) method, needed for the metric")
    placed = _place(model, device)
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=0, **loader_options(placed))
    was_training = model.training
    model.eval()
    loss_sum = 0.0
    successes = 0
    non_finite = 0
    index = 0
    try:
        for x, y in loader:
            pred = model(x.to(placed, non_blocking=True))
            loss_sum += float(grasp_loss(pred, y.to(placed, non_blocking=True))) * len(x)
            for maps in pred.float().cpu().numpy():
                success = top_grasp_succeeds(maps, dataset.ground_truth(index))
                if success is None:
                    non_finite += 1
                elif success:
                    successes += 1
                index += 1
    finally:
        model.train(was_training)
    if non_finite:
        logger.warning("%d of %d predictions contain NaN/inf, scored as failures", non_finite, num_examples)
    return EvalStats(successes / num_examples, loss_sum / num_examples, num_examples)


def oracle_accuracy(dataset: GroundTruthDataset) -> float:
    """Accuracy of a perfect model: each item's own target maps decoded and scored like a prediction.

    The ceiling the labels allow: the rectangles go through the target rendering, the decoding
    and the rectangle metric exactly as a model's output does in :func:`evaluate`, so anything
    lost between an annotation and its score (a width clipped by the normalisation, an opening
    shrunk by the decoding blur, a peak between two rectangles, a grasp too thin for the
    resolution) shows here as a figure below 1. Pass a dataset without augmentation.

    Parameters
    ----------
    dataset : GroundTruthDataset
        Items ``(x, y)`` (only ``y`` is used) and ``ground_truth(i)``.

    Returns
    -------
    float
        Successes / images.
    """
    if len(dataset) == 0:
        raise ValueError("oracle_accuracy got an empty dataset")
    successes = sum(bool(top_grasp_succeeds(dataset[i][1].numpy(), dataset.ground_truth(i)))
                    for i in range(len(dataset)))
    return successes / len(dataset)


def top_grasp_succeeds(maps: np.ndarray, ground_truth: np.ndarray) -> bool | None:
    """Whether the top-1 grasp decoded from ``maps`` ``(4, S, S)`` matches ``ground_truth``.

    None for maps that are not finite: a diverged model's image is scored as a failure instead
    of aborting the run.
    """
    if not np.isfinite(maps).all():
        return None
    grasps = decode_grasps(maps, max_grasps=1)
    return bool(grasps) and is_grasp_success(grasps[0], ground_truth)

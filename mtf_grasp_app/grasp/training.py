"""The local training loop shared by centralised training and every federated robot.

* :func:`train_local` runs ``epochs`` epochs of a fresh optimiser over a dataset and reports how
  many optimiser steps it took (FedNova's ``τ``);
* :func:`evaluate` scores a model with the rectangle metric;
* :func:`configure_threads` shares the few CPU cores between concurrent trainers.

Datasets yield ``(x, y)``: input ``(4, S, S)`` and target maps ``(4, S, S)`` float32 tensors. For
evaluation the dataset also exposes ``ground_truth(i) -> np.ndarray (k, 4, 2)``, the positive
rectangles of item ``i`` in the same ``S x S`` pixel frame as ``x``.
"""

from __future__ import annotations

import logging
import math
import os
import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch
import torch.nn.functional as F
from flwr.common import log
from torch import nn
from torch.utils.data import DataLoader, Dataset

from mtf_grasp_app.grasp.decode import decode_grasps
from mtf_grasp_app.grasp.metric import is_grasp_success

__all__ = [
    "THREADS_ENV",
    "OPTIMIZERS",
    "configure_threads",
    "grasp_loss",
    "TrainStats",
    "train_local",
    "EvalStats",
    "evaluate",
    "GroundTruthDataset",
]

#: Environment variable that fixes the number of torch threads per trainer.
THREADS_ENV = "MTF_GRASP_THREADS"
#: Local optimisers :func:`train_local` knows.
OPTIMIZERS = ("adam", "sgd")

_interop_threads_set = False


def _available_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))  # respects container / taskset limits
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def configure_threads(num_threads: int | None = None, concurrent_trainers: int = 1) -> int:
    """Set torch's intra-op (and, once, inter-op) thread counts for one trainer.

    Parameters
    ----------
    num_threads : int or None
        Threads to use. None: the ``MTF_GRASP_THREADS`` environment variable if set, else
        ``max(1, cpu_count // concurrent_trainers)``.
    concurrent_trainers : int
        How many trainers share the machine's cores at the same time (e.g. simulated robots).

    Returns
    -------
    int
        The number of intra-op threads now in use.
    """
    if concurrent_trainers < 1:
        raise ValueError(f"concurrent_trainers must be >= 1, got {concurrent_trainers}")
    if num_threads is None:
        env_value = os.environ.get(THREADS_ENV, "").strip()
        if env_value:
            try:
                num_threads = int(env_value)
            except ValueError:
                raise ValueError(f"{THREADS_ENV} must be a positive integer, got {env_value!r}") from None
            if num_threads < 1:
                raise ValueError(f"{THREADS_ENV} must be a positive integer, got {env_value!r}")
        else:
            num_threads = max(1, _available_cpus() // concurrent_trainers)
    if num_threads < 1:
        raise ValueError(f"num_threads must be >= 1, got {num_threads}")
    torch.set_num_threads(num_threads)
    global _interop_threads_set
    if not _interop_threads_set:
        # torch allows this only before the first inter-op parallel work; later calls raise
        try:
            torch.set_num_interop_threads(num_threads)
        except RuntimeError:
            pass
        _interop_threads_set = True
    return torch.get_num_threads()


def grasp_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Training loss: smooth L1 (β = 1) averaged over pixels and batch, summed over the 4 maps.

    Smooth L1 is GR-ConvNet's choice; with targets in ``[-1, 1]`` it acts as a halved MSE for
    small errors and as L1 for large ones, so early, badly wrong predictions do not dominate.
    Each map (quality, cos 2θ, sin 2θ, width) weighs the same.

    Parameters
    ----------
    pred, target : torch.Tensor
        ``(B, 4, S, S)``.

    Returns
    -------
    torch.Tensor
        Scalar.
    """
    if pred.shape != target.shape or pred.ndim != 4 or pred.shape[1] != 4:
        raise ValueError(
            f"pred and target must both be (B, 4, S, S); got {tuple(pred.shape)} and {tuple(target.shape)}"
        )
    per_map = F.smooth_l1_loss(pred, target, reduction="none", beta=1.0).mean(dim=(0, 2, 3))
    return per_map.sum()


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

    def ground_truth(self, index: int) -> np.ndarray: ...


def _model_device(model: nn.Module) -> torch.device:
    try:
        return next(model.parameters()).device
    except StopIteration:
        return torch.device("cpu")


def _make_optimizer(
    model: nn.Module, optimizer: str, lr: float, momentum: float, weight_decay: float
) -> torch.optim.Optimizer:
    if optimizer == "adam":
        if momentum != 0.0:
            log(logging.WARNING, f"momentum={momentum} is ignored by Adam (it uses its own betas)")
        return torch.optim.Adam(model.parameters(), lr=lr, weight_decay=weight_decay)
    if optimizer == "sgd":
        return torch.optim.SGD(model.parameters(), lr=lr, momentum=momentum, weight_decay=weight_decay)
    raise ValueError(f"unknown optimizer {optimizer!r}; choose one of {', '.join(OPTIMIZERS)}")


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
) -> TrainStats:
    """Train ``model`` in place for ``epochs`` epochs over ``dataset`` with a fresh optimiser.

    Parameters
    ----------
    model : nn.Module
        Trained in place on the device its parameters live on.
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

    Returns
    -------
    TrainStats
    """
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
    num_examples = len(dataset)
    if num_examples == 0:
        raise ValueError("train_local got an empty dataset")
    opt = _make_optimizer(model, optimizer, lr, momentum, weight_decay)

    start = time.perf_counter()
    if epochs == 0:
        return TrainStats(0, num_examples, float("nan"), time.perf_counter() - start)

    device = _model_device(model)
    generator = torch.Generator().manual_seed(int(seed))
    loader = DataLoader(
        dataset, batch_size=batch_size, shuffle=True, generator=generator, num_workers=0, drop_last=False
    )
    was_training = model.training
    model.train()
    num_steps = 0
    loss_sum = 0.0
    seen = 0
    try:
        for _ in range(epochs):
            for x, y in loader:
                x = x.to(device, non_blocking=True)
                y = y.to(device, non_blocking=True)
                opt.zero_grad(set_to_none=True)
                loss = grasp_loss(model(x), y)
                loss.backward()
                opt.step()
                num_steps += 1
                loss_sum += float(loss.detach()) * len(x)
                seen += len(x)
    finally:
        model.train(was_training)
    mean_loss = loss_sum / seen
    if not math.isfinite(mean_loss):
        log(logging.WARNING, f"local training loss is {mean_loss} after {num_steps} steps (lr={lr})")
    return TrainStats(num_steps, num_examples, mean_loss, time.perf_counter() - start)


@torch.no_grad()
def evaluate(model: nn.Module, dataset: GroundTruthDataset, batch_size: int = 32) -> EvalStats:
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
    device = _model_device(model)
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=0)
    was_training = model.training
    model.eval()
    loss_sum = 0.0
    successes = 0
    non_finite = 0
    index = 0
    try:
        for x, y in loader:
            pred = model(x.to(device))
            loss_sum += float(grasp_loss(pred, y.to(device))) * len(x)
            for maps in pred.float().cpu().numpy():
                if not np.isfinite(maps).all():
                    # a diverged model: score the image as a failure instead of aborting the run
                    non_finite += 1
                else:
                    grasps = decode_grasps(maps, max_grasps=1)
                    if grasps and is_grasp_success(grasps[0], dataset.ground_truth(index)):
                        successes += 1
                index += 1
    finally:
        model.train(was_training)
    if non_finite:
        log(logging.WARNING, f"{non_finite} of {num_examples} predictions contain NaN/inf, scored as failures")
    return EvalStats(successes / num_examples, loss_sum / num_examples, num_examples)


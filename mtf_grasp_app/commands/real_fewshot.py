"""The ``real-fewshot`` grid of ``mtf-grasp experiments``: the fleet on a few real images, cross-validated.

A small real set (such as the 49 real Cornell images of 13 objects) is cut into K folds (run-config ``folds``,
by object for ``split = "object-wise"``, :func:`mtf_grasp_app.data.loading.held_out_indices`); in every cell
fold ``fold`` is the test set and the 7 robots share the other folds' images. The cells are

    method x partitioning x start x fold x seed

* methods: ``alone`` (every robot trains on its own share only), ``fedavg``, ``mtf-avg``, ``mtf-nova``
  (Flower simulations, the runner's usual cells), and ``central`` (one model on every training image);
* partitionings: quantity skew beta = 0.5 and class non-IID alpha = 0.5 (the paper's splits of 7 robots);
  ``central`` does not depend on how the images would be shared, so it has one cell per start, fold and seed;
* starts: ``scratch`` (fresh weights) and, when an initial model is given, ``pretrained`` (run-config
  ``initial-model``).

Schedules, for a run config of R rounds, e_t top-level and e_r low-level epochs and FedAvg's ``local-epochs``
e (the paper's R = 10, e_t = 5, e_r = e = 15):

* ``fedavg``, ``mtf-avg``, ``mtf-nova``: the federation itself, R rounds (every robot e or e_r epochs over its
  share per round; the MTF top-level robots e_t more over theirs). ``mtf-nova`` refuses Adam (FedNova's
  normaliser is exact for SGD only), so its cells train with :data:`NOVA_OPTIMIZER`, the project's SGD settings
  (``conf/laptop.toml``), whatever the profile's optimiser: under an Adam profile its row differs from the
  others in the optimiser too, and the report's table says which each row used;
* ``alone``: each robot R x e epochs over its own share (150 at the paper's schedule): the local epochs it
  spends in the federation, without ever exchanging a model;
* ``central``: R x (e_r + e_t / 2) epochs over all training images (175, train-central's
  :data:`~mtf_grasp_app.commands.train_central.PAPER_SCHEDULE_EPOCHS` rule): the image passes of the MTF
  federation where the top-level robots hold half the images (beta = 0.5), so the upper bound gets at least
  the compute it bounds.

``alone`` and ``central`` run in this process without Flower (:func:`mtf_grasp_app.commands.train_central.
train_central`, train-central's cosine learning-rate schedule, Adam restarting each epoch) and write a
``results.json`` the report reads as it reads a Flower run's: ``status``, ``method``, ``config`` (the run
config, with the partitioning ``alone`` used), ``final.accuracy`` and ``final.test-images``. For ``alone``
the final accuracy is the mean over the robots (every robot scored on the same test fold) and
``final.per-robot-accuracy`` holds each robot's; ``final.successes`` and ``final.trials`` count every
robot's test images, so the pooled share is over robots x images.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from flwr.common import log

from mtf_grasp_app.commands.train_central import CentralSchedule, train_central
from mtf_grasp_app.data.loading import load_data
from mtf_grasp_app.data.partitioning import shares
from mtf_grasp_app.grasp.threads import configure_threads
from mtf_grasp_app.settings import RunSettings, load_settings

__all__ = ["REAL_FEWSHOT_METHODS", "FLOWER_METHODS", "IN_PROCESS_METHODS", "REAL_FEWSHOT_SETTINGS", "STARTS",
           "NOVA_OPTIMIZER",
           "central_epochs", "alone_epochs", "run_in_process"]

#: Methods run as Flower simulations (their run-config ``strategy``).
FLOWER_METHODS = ("fedavg", "mtf-avg", "mtf-nova")
#: Methods trained in this process, without Flower.
IN_PROCESS_METHODS = ("alone", "central")
#: Every method of the grid, in the report's order.
REAL_FEWSHOT_METHODS = ("alone", "fedavg", "mtf-avg", "mtf-nova", "central")
#: (partitioning, beta or alpha) of the grid: the paper's quantity skew beta = 0.5 and class non-IID alpha = 0.5.
REAL_FEWSHOT_SETTINGS = (("quantity", 0.5), ("class", 0.5))
#: Where a run's weights start: fresh, or the run config's ``initial-model``.
STARTS = ("scratch", "pretrained")

#: Run-config keys of every ``mtf-nova`` cell: SGD with momentum 0.9, lr 0.3 and standardised inputs, the
#: optimiser every algorithm of ``conf/laptop.toml`` trains with (docs/experiments.md, "Why vanilla FedNova
#: collapsed" and "SGD's plateau: the inputs' scale").
NOVA_OPTIMIZER: dict[str, object] = {"optimizer": "sgd", "momentum": 0.9, "lr": 0.3, "standardise-input": True}

#: The status an in-process cell reports to the runner when its results.json is written.
COMPLETED = "in-process:completed"


def central_epochs(settings: RunSettings) -> int:
    """``R x (e_r + e_t / 2)``: the MTF federation's image passes at beta = 0.5, in epochs of all training images."""
    return round(settings.num_server_rounds * (settings.low_epochs + 0.5 * settings.top_epochs))


def alone_epochs(settings: RunSettings) -> int:
    """``R x e``: the epochs a robot spends on its own share in the federation."""
    return settings.num_server_rounds * settings.local_epochs


def run_in_process(method: str, run_config: Mapping[str, object], folder: Path, num_robots: int = 7) -> str:
    """Train ``method`` (``alone`` or ``central``) on the fold of ``run_config`` and write ``folder/results.json``.

    Parameters
    ----------
    method : {"alone", "central"}
        See the module's docstring.
    run_config : mapping
        The cell's run config (its ``folds`` and ``fold`` pick the test set).
    folder : Path
        The cell's folder; ``central`` also writes its ``model.pt`` and ``history.json`` there.
    num_robots : int
        Robots the training images are shared over (``alone``).

    Returns
    -------
    str
        :data:`COMPLETED`.
    """
    if method not in IN_PROCESS_METHODS:
        raise ValueError(f"unknown in-process method {method!r}; expected one of {', '.join(IN_PROCESS_METHODS)}")
    settings = load_settings(run_config)
    configure_threads()  # MTF_GRASP_THREADS, else every core (as train-central)
    started = time.monotonic()
    if method == "central":
        final, extra = _central(settings, folder)
    else:
        final, extra = _alone(settings, num_robots)
    record = {"status": "completed", "method": method, "config": settings.to_run_config(), "final": final,
              "seconds": round(time.monotonic() - started, 1), **extra}
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "results.json").write_text(json.dumps(record, indent=2) + "\n")
    return COMPLETED


def _central(settings: RunSettings, folder: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """One model on all of the fold's training images."""
    schedule = CentralSchedule(epochs=central_epochs(settings))
    result = train_central(settings, schedule, out=folder)
    successes = round(result.final_accuracy * result.num_test)
    final = {"accuracy": result.final_accuracy, "loss": result.epochs[-1]["test_loss"] if result.epochs else None,
             "test-images": result.num_test, "successes": successes, "trials": result.num_test}
    return final, {"central": {"epochs": schedule.epochs, "train-images": result.num_train,
                               "baselines": result.baselines}}


def _alone(settings: RunSettings, num_robots: int) -> tuple[dict[str, Any], dict[str, Any]]:
    """Every robot on its own share of the fold's training images, each scored on the same test fold."""
    schedule = CentralSchedule(epochs=alone_epochs(settings))
    data = load_data(settings.data)
    per_robot: dict[str, float | None] = {}
    robots: list[dict[str, Any]] = []
    successes = trials = 0
    for robot, share in enumerate(shares(data, settings.partition, num_robots)):
        if not share.rows:  # a robot the partitioning gave nothing has no model of its own
            per_robot[str(robot)] = None
            robots.append({"partition-id": robot, "train-images": 0})
            continue
        own = data.train.subset(list(share.rows))
        robot_data = dataclasses.replace(data, train=own, train_categories=list(own.categories or []))
        log(logging.INFO, "robot %d alone: %d own images, %d epochs", robot, len(own), schedule.epochs)
        # the same seed for every robot: each starts from the weights the federation's global model starts from
        result = train_central(settings, schedule, out=None, data=robot_data)
        correct = round(result.final_accuracy * result.num_test)
        successes, trials = successes + correct, trials + result.num_test
        per_robot[str(robot)] = result.final_accuracy
        robots.append({"partition-id": robot, "train-images": len(own), "successes": correct,
                       "accuracy": result.final_accuracy})
    if not trials:
        raise ValueError("no robot holds a training image")
    final = {"accuracy": successes / trials, "test-images": len(data.test), "successes": successes, "trials": trials,
             "per-robot-accuracy": per_robot}
    return final, {"alone": {"epochs": schedule.epochs, "robots": robots}}

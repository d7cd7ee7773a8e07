"""A robot's side of the federation: its data, its model, its local training and evaluation.

Used by the ClientApp (one call per message) and by benchmarks that train robots without Flower.
A robot finds its data from its node config:

* ``partition-id`` and ``num-partitions`` (simulation, or deployment over a shared copy of a
  dataset): the training part of the run's dataset is partitioned (run config ``partitioning``,
  ``beta``, ``alpha``, ``num-top``, ``seed``) and the robot takes its share; the test set is the
  dataset's held-out part.
* ``data-dir`` (deployment, each robot's own disk, e.g. a folder written by
  ``mtf-grasp partition --out``): the robot trains on that folder's training split and evaluates
  on its held-out split. ``dataset`` and ``categories`` may be set per node too.
"""

from __future__ import annotations

import logging
import zlib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from flwr.app import ArrayRecord
from flwr.common import log

from mtf_grasp_app.settings import RunSettings
from mtf_grasp_app.data.dataset import GraspDataset
from mtf_grasp_app.data.loading import DataSplits, load_grasp_data
from mtf_grasp_app.grasp.models import build_model
from mtf_grasp_app.data.partitioning import class_counts, partition
from mtf_grasp_app.grasp.training import EvalStats, TrainStats, evaluate, train_local
from strategies.aggregation import fednova_normaliser
from strategies.ranking import data_distribution_score

__all__ = ["RobotData", "load_robot_data", "derive_seed", "new_model", "model_from_arrays",
           "train_robot", "evaluate_arrays"]

_PHASES = {"top": 1, "local": 2, "init": 3}


def derive_seed(seed: int, server_round: int, robot: int, phase: str) -> int:
    """A training seed that depends only on the run seed, the round, the robot and the phase.

    Plain training and a top-level robot's continued training share the phase ``local``, so the
    same robot in the same round draws the same batches and augmentations either way.
    """
    state = np.random.SeedSequence([int(seed), int(server_round), int(robot), _PHASES[phase]])
    return int(state.generate_state(1, dtype=np.uint32)[0])


@dataclass(frozen=True)
class RobotData:
    """One robot's training samples, class histogram and test set."""

    partition_id: int  # -1 for a robot with its own data folder
    data: DataSplits
    train_rows: tuple[int, ...]  # rows of data.train this robot holds
    class_counts: tuple[int, ...]
    test: GraspDataset
    seed_id: int  # what its training seeds derive from (see load_robot_data)

    @property
    def num_examples(self) -> int:
        """``|D^r|``."""
        return len(self.train_rows)

    @property
    def dds(self) -> float:
        """The robot's data distribution score (the only thing it tells about its classes)."""
        return data_distribution_score(self.class_counts)

    def train_set(self, settings: RunSettings, seed: int) -> GraspDataset:
        """The robot's training samples with augmentation seeded by ``seed``."""
        return GraspDataset(self.data.train, list(self.train_rows), augment=settings.augment, seed=seed)


_CACHE: dict[tuple[object, ...], RobotData] = {}


def _data_args(settings: RunSettings, node_config: Mapping[str, object]) -> dict[str, object]:
    data_dir = node_config.get("data-dir", settings.data_dir) or None
    categories = node_config.get("categories", settings.categories) or None
    return {
        "dataset": str(node_config.get("dataset", settings.dataset)),
        "data_dir": data_dir,
        "categories": categories,
        "image_size": settings.image_size,
        "crop_size": settings.crop_size,
        "split": settings.split,
        "test_fraction": settings.test_fraction,
        "seed": settings.seed,
    }


def load_robot_data(settings: RunSettings, node_config: Mapping[str, object]) -> RobotData:
    """The robot's data as its node config describes it (memoised per process)."""
    own_folder = "data-dir" in node_config
    if own_folder:
        robot, num_robots = int(node_config.get("partition-id", -1)), 1
    else:
        if "partition-id" not in node_config or "num-partitions" not in node_config:
            raise ValueError(
                "node config needs either 'data-dir' or 'partition-id' and 'num-partitions', "
                f"got {dict(node_config)}"
            )
        robot, num_robots = int(node_config["partition-id"]), int(node_config["num-partitions"])
        if not 0 <= robot < num_robots:
            raise ValueError(f"node config 'partition-id' {robot} is outside 0..{num_robots - 1}")
    args = _data_args(settings, node_config)
    key = (tuple(sorted(args.items(), key=lambda kv: kv[0])), own_folder, robot, num_robots,
           settings.partitioning, settings.beta, settings.alpha, settings.num_top)
    if key in _CACHE:
        return _CACHE[key]
    data = load_grasp_data(**args)  # type: ignore[arg-type]
    labels = data.train_categories
    if own_folder:
        rows = list(range(len(data.train)))
    else:
        parts = partition(labels, num_robots, settings.partitioning, beta=settings.beta,
                          alpha=settings.alpha, num_top=settings.num_top, classes=data.classes,
                          seed=settings.seed)
        rows = parts[robot]
    counts = class_counts(labels, rows, data.classes)
    # Robots with their own folder and no partition id must still draw different batches: their
    # seeds derive from the folder's path instead (stable across runs, unlike a node id).
    seed_id = robot if robot >= 0 else zlib.crc32(str(Path(str(args["data_dir"])).resolve()).encode()) % 2**31
    robot_data = RobotData(robot, data, tuple(rows), tuple(counts), GraspDataset(data.test, None, augment=False),
                           seed_id=seed_id)
    if sum(1 for c in counts if c) == 1:
        log(logging.WARNING, "Robot %d holds a single class (DDS 1.0)", robot)
    log(logging.INFO, "Robot %d: %d training samples, class counts %s", robot, len(rows), counts)
    _CACHE[key] = robot_data
    return robot_data


def new_model(settings: RunSettings, seed: int | None = None) -> torch.nn.Module:
    """A freshly initialised model of the configured kind (seeded)."""
    torch.manual_seed(settings.seed if seed is None else seed)
    return build_model(settings.model)


def model_from_arrays(settings: RunSettings, arrays: ArrayRecord) -> torch.nn.Module:
    """Build the configured model and load ``arrays`` into it (strictly)."""
    model = build_model(settings.model)
    model.load_state_dict(arrays.to_torch_state_dict(), strict=True)
    return model


def train_robot(settings: RunSettings, robot: RobotData, arrays: ArrayRecord, epochs: int,
                server_round: int, phase: str) -> tuple[ArrayRecord, TrainStats, float]:
    """Train ``epochs`` epochs from ``arrays`` on the robot's data.

    Returns the new model, the training statistics and FedNova's normaliser ``||a||_1``.
    """
    model = model_from_arrays(settings, arrays)
    seed = derive_seed(settings.seed, server_round, robot.seed_id, phase)
    # Anything drawing from torch's global generator (e.g. dropout) draws from this robot's seed,
    # not from whatever robots the same process served before (simulated robots share actors).
    torch.manual_seed(seed)
    stats = train_local(model, robot.train_set(settings, seed), epochs=epochs,
                        batch_size=settings.batch_size, lr=settings.lr, seed=seed,
                        optimizer=settings.optimizer, momentum=settings.momentum)
    momentum = settings.momentum if settings.optimizer == "sgd" else 0.0
    normaliser = fednova_normaliser(stats.num_steps, momentum=momentum)
    return ArrayRecord(model.state_dict()), stats, normaliser


def evaluate_arrays(settings: RunSettings, arrays: ArrayRecord, dataset: GraspDataset) -> EvalStats:
    """Grasp accuracy (rectangle metric) and loss of ``arrays`` on ``dataset``."""
    return evaluate(model_from_arrays(settings, arrays), dataset, batch_size=32)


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

A robot trains on the device its node config's ``device`` names, else the run config's
(:func:`select_device`; ``auto`` = CUDA when this robot has it).

Torch, and the modules built on it, load in the functions that build or run a model, not when this
module loads: a process that only reads a robot's data and scores (a ``query`` message) never
imports it.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import logging
import zlib
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from flwr.app import ArrayRecord
from flwr.common import log

from mtf_grasp_app.data.loading import DataSpec, DataSplits, load_data
from mtf_grasp_app.data.partitioning import PartitionSpec, RobotShare, class_counts, shares
from mtf_grasp_app.federation.arrays import torch_state_dict
from mtf_grasp_app.grasp.devices import AUTO, check_device_name, resolve_device
from mtf_grasp_app.grasp.models import build_model
from mtf_grasp_app.settings import ConfigError, RunSettings
from strategies.aggregation import fednova_normaliser
from strategies.ranking import data_distribution_score

if TYPE_CHECKING:
    import torch

    from mtf_grasp_app.data.dataset import GraspDataset
    from mtf_grasp_app.grasp.training import EvalStats, TrainStats

__all__ = ["Phase", "RobotData", "load_robot_data", "derive_seed", "new_model", "model_from_arrays",
           "train_robot", "RobotUpdate", "evaluate_arrays", "check_device", "select_device"]

class Phase(enum.StrEnum):
    """What a training seed is for: a top-level robot's e_t epochs, any robot's own epochs, init."""

    TOP = "top"
    LOCAL = "local"
    INIT = "init"


_PHASE_IDS = {Phase.TOP: 1, Phase.LOCAL: 2, Phase.INIT: 3}  # part of the seed: never renumber


def derive_seed(seed: int, server_round: int, robot: int, phase: Phase) -> int:
    """A training seed that depends only on the run seed, the round, the robot and the phase.

    Plain training and a top-level robot's continued training share the phase ``local``, so the
    same robot in the same round draws the same batches and augmentations either way.
    """
    state = np.random.SeedSequence([int(seed), int(server_round), int(robot), _PHASE_IDS[Phase(phase)]])
    return int(state.generate_state(1, dtype=np.uint32)[0])


@dataclass(frozen=True)
class RobotData:
    """One robot's training samples, class histogram and test set."""

    partition_id: int  # -1 for a robot with its own data folder
    data: DataSplits
    train_rows: tuple[int, ...]  # rows of data.train this robot holds
    class_counts: tuple[int, ...]
    seed_id: int  # what its training seeds derive from (see load_robot_data)

    @property
    def num_examples(self) -> int:
        """``|D^r|``."""
        return len(self.train_rows)

    @property
    def dds(self) -> float:
        """The robot's data distribution score (the only thing it tells about its classes)."""
        return data_distribution_score(self.class_counts)

    @functools.cached_property
    def test(self) -> GraspDataset:
        """The robot's test set (built on first use: a robot that only answers ``query`` needs no torch)."""
        from mtf_grasp_app.data.dataset import GraspDataset

        return GraspDataset(self.data.test, None, augment=False)

    def train_set(self, settings: RunSettings, seed: int) -> GraspDataset:
        """The robot's training samples with augmentation seeded by ``seed``."""
        from mtf_grasp_app.data.dataset import GraspDataset

        return GraspDataset(self.data.train, list(self.train_rows), augment=settings.augment, seed=seed,
                            mirror=settings.augment_mirror)


def load_robot_data(settings: RunSettings, node_config: Mapping[str, object]) -> RobotData:
    """The robot's data as its node config describes it (memoised per process).

    Raises
    ------
    ValueError
        The node config names neither a data folder nor a valid partition.
    """
    spec = settings.data
    if "data-dir" in node_config:
        # its own folder: the node may name its dataset and categories too
        spec = dataclasses.replace(
            spec,
            dataset=str(node_config.get("dataset", spec.dataset)),
            data_dir=str(node_config["data-dir"]),
            categories=str(node_config.get("categories", spec.categories)),
        )
        return _robot_data(spec.resolved(), None, int(node_config.get("partition-id", -1)), 1)
    if "partition-id" not in node_config or "num-partitions" not in node_config:
        raise ValueError(
            "node config needs either 'data-dir' or 'partition-id' and 'num-partitions', "
            f"got the keys {', '.join(sorted(node_config)) or 'none'}"  # keys only: the reply reaches the server
        )
    partition_id, num_robots = int(node_config["partition-id"]), int(node_config["num-partitions"])
    if not 0 <= partition_id < num_robots:
        raise ValueError(f"node config 'partition-id' {partition_id} is outside 0..{num_robots - 1}")
    return _robot_data(spec.resolved(), settings.partition, partition_id, num_robots)


@functools.cache
def _robot_data(spec: DataSpec, partition_spec: PartitionSpec | None, partition_id: int,
                num_robots: int) -> RobotData:
    """A robot's share: all of ``spec``'s training set (own folder, ``partition_spec`` None) or its part."""
    data = load_data(spec)
    if partition_spec is None:
        rows = tuple(range(len(data.train)))
        counts = tuple(class_counts(data.train_categories, rows, data.classes))
        # Robots with their own folder and no partition id must still draw different batches: their
        # seeds derive from the folder's path instead (stable across runs, unlike a node id).
        seed_id = partition_id if partition_id >= 0 else zlib.crc32(spec.data_dir.encode()) % 2**31
    else:
        share = _fleet_shares(spec, partition_spec, num_robots, data)[partition_id]
        rows, counts, seed_id = share.rows, share.class_counts, partition_id
    robot_data = RobotData(partition_id, data, rows, counts, seed_id=seed_id)
    if sum(1 for c in counts if c) == 1:
        log(logging.WARNING, "Robot %d holds a single class (DDS 1.0)", partition_id)
    log(logging.INFO, "Robot %d: %d training samples, class counts %s", partition_id, len(rows), list(counts))
    return robot_data


def select_device(settings: RunSettings, node_config: Mapping[str, object] | None = None) -> torch.device:
    """The device models run on in this process: node config ``device``, else the run config's.

    A robot passes its node config; the server, which has none, the run config alone.

    Raises
    ------
    ConfigError
        The run config's ``device`` does not exist on this robot (e.g. ``cuda`` without a GPU).
    ValueError
        The node config's ``device`` is misspelt or does not exist here; the message names it.
    """
    if node_config and "device" in node_config:
        try:
            return resolve_device(str(node_config["device"]))
        except ValueError as err:
            raise ValueError(f"node config 'device': {err}") from None
    try:
        return resolve_device(settings.device)
    except ValueError as err:
        raise ConfigError("device", str(err)) from None


def check_device(settings: RunSettings, node_config: Mapping[str, object] | None = None) -> None:
    """Raise what :func:`select_device` raises, loading torch only for a named CUDA device.

    ``auto`` and ``cpu`` exist on every machine, so a robot checking its device before any training
    (``query``) needs torch only to look for a GPU it was told to use.

    Raises
    ------
    ConfigError, ValueError
        As :func:`select_device`.
    """
    name = str(node_config["device"]) if node_config and "device" in node_config else settings.device
    try:
        if check_device_name(name) in (AUTO, "cpu"):
            return
    except ValueError:
        pass  # misspelt: select_device says so, naming where it came from
    select_device(settings, node_config)


# (spec, partition, n) -> (the data they were computed on, every robot's share)
_SHARES: dict[tuple[DataSpec, PartitionSpec, int], tuple[DataSplits, tuple[RobotShare, ...]]] = {}


def _fleet_shares(spec: DataSpec, partition_spec: PartitionSpec, num_robots: int,
                  data: DataSplits) -> tuple[RobotShare, ...]:
    """Every robot's share of ``data``, computed once per process.

    The simulated robots of one actor process each need their own share; partitioning the whole
    training set again for each of a thousand robots would cost the partition's time a thousand
    times over. The shares are recomputed when ``load_data`` returns other data for the spec (its
    memo was cleared).
    """
    key = (spec, partition_spec, num_robots)
    cached = _SHARES.get(key)
    if cached is None or cached[0] is not data:
        cached = (data, tuple(shares(data, partition_spec, num_robots)))
        _SHARES[key] = cached
    return cached[1]


def new_model(settings: RunSettings, seed: int | None = None) -> torch.nn.Module:
    """A freshly initialised model of the configured kind (seeded)."""
    import torch

    torch.manual_seed(settings.seed if seed is None else seed)
    return build_model(settings.model, standardise_input=settings.standardise_input)


def model_from_arrays(settings: RunSettings, arrays: ArrayRecord,
                      device: torch.device | None = None) -> torch.nn.Module:
    """Build the configured model, load ``arrays`` into it (strictly), move it to ``device``."""
    model = build_model(settings.model, standardise_input=settings.standardise_input)
    model.load_state_dict(torch_state_dict(arrays), strict=True)
    return model if device is None else model.to(device)


@dataclass(frozen=True)
class RobotUpdate:
    """What one robot's local training produced."""

    arrays: ArrayRecord  # the trained model
    stats: TrainStats
    normaliser: float  # FedNova's ||a||_1 for these steps


def train_robot(settings: RunSettings, robot: RobotData, arrays: ArrayRecord, epochs: int,
                server_round: int, phase: Phase, device: torch.device | None = None) -> RobotUpdate:
    """Train ``epochs`` epochs from ``arrays`` on the robot's data, on ``device`` (None: the CPU)."""
    import torch

    from mtf_grasp_app.grasp.training import train_local

    model = model_from_arrays(settings, arrays, device)
    seed = derive_seed(settings.seed, server_round, robot.seed_id, phase)
    # Anything drawing from torch's global generator (e.g. dropout) draws from this robot's seed,
    # not from whatever robots the same process served before (simulated robots share actors).
    torch.manual_seed(seed)
    stats = train_local(model, robot.train_set(settings, seed), epochs=epochs,
                        batch_size=settings.batch_size, lr=settings.lr, seed=seed,
                        optimizer=settings.optimizer, momentum=settings.momentum, device=device)
    momentum = settings.momentum if settings.optimizer == "sgd" else 0.0
    normaliser = fednova_normaliser(stats.num_steps, momentum=momentum)
    return RobotUpdate(ArrayRecord(model.state_dict()), stats, normaliser)


def evaluate_arrays(settings: RunSettings, arrays: ArrayRecord, dataset: GraspDataset,
                    device: torch.device | None = None) -> EvalStats:
    """Grasp accuracy (rectangle metric) and loss of ``arrays`` on ``dataset``, on ``device``."""
    from mtf_grasp_app.grasp.training import evaluate

    return evaluate(model_from_arrays(settings, arrays, device), dataset, batch_size=32)


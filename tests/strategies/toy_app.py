"""A numpy-only ClientApp for strategy tests: training moves the model by a known amount.

Robot ``p`` "trains" ``e`` epochs from ``w`` to ``w + e * steps_per_epoch[p] * 0.01 * (p + 1)``
(each step adds ``0.01 * (p + 1)``), so every aggregate can be computed by hand. Its evaluation
scores accuracy ``p / 10``. Node config ``timing`` adds the timeline's job timings to its training
replies (:mod:`strategies.timeline`): ``"honest"`` (the job's own clock, worker = node config ``worker``),
or one lie: ``"reversed"`` (ends before it starts), ``"future"`` (a day after the reply), ``"nan"``,
``"partial"`` (a start only), ``"bad-worker"`` (worker -1).
"""

from __future__ import annotations

import time

import numpy as np
from flwr.app import Array, ArrayRecord, Context, Message, MetricRecord, RecordDict
from flwr.clientapp import ClientApp

from strategies.protocol import EPOCHS, JOB_ENDED, JOB_STARTED, NORMALISER, NUM_EXAMPLES, NUM_STEPS, WORKER
from strategies.relay import aggregate_group

# per partition id: (class counts, optimiser steps per epoch)
ROBOTS = {
    0: ((30, 30, 30), 3),
    1: ((52, 76, 88), 4),
    2: ((3, 100, 2), 2),
    3: ((10, 0, 0), 1),
    4: ((5, 5, 0), 1),
    5: ((1, 2, 3), 1),
    6: ((8, 8, 8), 2),
}
STEP = 0.01

# Node ids of the toy federation: partition p runs on node FIRST_NODE_ID + NODE_ID_STEP * p. Far from
# the partition ids and spaced by a prime, so a strategy that confused a node id with a robot key,
# or ordered robots by node id, would give other numbers than the hand computations expect.
FIRST_NODE_ID = 5000
NODE_ID_STEP = 37


def node_id(partition_id: int) -> int:
    """The node id the toy federation gives partition ``partition_id``."""
    return FIRST_NODE_ID + NODE_ID_STEP * partition_id


def node_configs(n: int = len(ROBOTS), extra: dict[int, dict] | None = None) -> dict[int, dict[str, object]]:
    """Node id -> node config of ``n`` toy robots; ``extra[p]`` adds keys to partition ``p``'s config
    (``fail-on="always"``, ``poison=True``)."""
    return {node_id(p): {"partition-id": p, "num-partitions": n, **(extra or {}).get(p, {})} for p in range(n)}


def initial_arrays() -> ArrayRecord:
    return ArrayRecord({"w": Array(np.zeros(3, dtype=np.float32)), "b": Array(np.ones((2, 2), dtype=np.float32))})


def robot(context: Context) -> tuple[int, tuple[int, ...], int]:
    pid = int(context.node_config["partition-id"])
    counts, steps = ROBOTS[pid]
    return pid, counts, steps


def _trained(value: np.ndarray, num_steps: int, pid: int) -> np.ndarray:
    """A weight moves by ``num_steps * STEP * (pid + 1)``; an integer array counts the steps (as BatchNorm's
    ``num_batches_tracked`` does) and keeps its dtype."""
    if np.issubdtype(value.dtype, np.integer):
        return np.asarray(value + num_steps, dtype=value.dtype)  # a 0-d array stays an array
    return np.asarray(value + np.float32(num_steps * STEP * (pid + 1)))


def local_train(arrays: ArrayRecord, context: Context, epochs: int) -> tuple[ArrayRecord, MetricRecord]:
    pid, counts, steps = robot(context)
    fail_on = context.node_config.get("fail-on")
    if fail_on is not None and str(fail_on) == "always":
        raise RuntimeError(f"robot {pid} is configured to fail")
    num_steps = epochs * steps
    out = ArrayRecord({k: Array(_trained(v.numpy(), num_steps, pid)) for k, v in arrays.items()})
    if context.node_config.get("poison"):
        out = ArrayRecord({k: Array(np.full_like(v.numpy(), np.nan)) for k, v in arrays.items()})
    metrics = MetricRecord({NUM_EXAMPLES: sum(counts), NUM_STEPS: num_steps, NORMALISER: float(num_steps)})
    timing = context.node_config.get("timing")
    if timing is not None:
        metrics.update(job_timing(str(timing), int(context.node_config.get("worker", pid)), time.time()))
    return out, metrics


def job_timing(kind: str, worker: int, now: float) -> dict[str, float | int]:
    """The timeline metrics a robot adds to a training reply: honest, or one lie (see the module docstring)."""
    honest = {JOB_STARTED: now, JOB_ENDED: now, WORKER: worker}
    lies = {
        "honest": honest,
        "reversed": {**honest, JOB_STARTED: now + 1.0},
        "future": {**honest, JOB_STARTED: now + 86400.0, JOB_ENDED: now + 86401.0},
        "nan": {**honest, JOB_STARTED: float("nan")},
        "partial": {JOB_STARTED: now},
        "bad-worker": {**honest, WORKER: -1},
    }
    return lies[kind]


def make_app(relay: bool) -> ClientApp:
    app = ClientApp()

    @app.query()
    def query(msg: Message, context: Context) -> Message:
        pid, counts, _ = robot(context)
        dds = sum(counts) / max(counts) if max(counts) else 0.0
        return Message(RecordDict({"metrics": MetricRecord(
            {NUM_EXAMPLES: sum(counts), "dds": dds, "partition-id": pid})}), reply_to=msg)

    @app.evaluate()
    def evaluate(msg: Message, context: Context) -> Message:
        # a score that names the robot, so weighted means can be checked by hand
        pid, counts, _ = robot(context)
        return Message(RecordDict({"metrics": MetricRecord(
            {"accuracy": pid / 10, "loss": float(pid), NUM_EXAMPLES: sum(counts)})}), reply_to=msg)

    @app.train()
    def train(msg: Message, context: Context) -> Message:
        arrays, metrics = local_train(msg.content["arrays"], context, int(msg.content["config"][EPOCHS]))
        return Message(RecordDict({"arrays": arrays, "metrics": metrics}), reply_to=msg)

    if relay:
        @app.train("top")
        def train_top(msg: Message, context: Context) -> Message:
            arrays, metrics = local_train(msg.content["arrays"], context, int(msg.content["config"][EPOCHS]))
            context.state["seed"] = arrays
            context.state["seed-metrics"] = metrics
            return Message(RecordDict({"arrays": arrays, "metrics": metrics}), reply_to=msg)

        @app.train("group")
        def train_group(msg: Message, context: Context) -> Message:
            arrays, metrics = local_train(context.state["seed"], context, int(msg.content["config"][EPOCHS]))
            context.state["own"] = arrays
            context.state["own-metrics"] = metrics
            return Message(RecordDict({"metrics": metrics}), reply_to=msg)

        @app.train("aggregate")
        def train_aggregate(msg: Message, context: Context) -> Message:
            own_metrics = context.state["own-metrics"]
            seed_norm = float(context.state["seed-metrics"][NORMALISER])
            group, metrics = aggregate_group(
                msg.content, context.state["seed"], context.state["own"],
                int(own_metrics[NUM_EXAMPLES]), float(own_metrics[NORMALISER]), seed_norm,
                str(msg.content["config"]["aggregation"]))
            context.state["seed"] = group  # a next inner round continues from the group model
            context.state["seed-metrics"] = MetricRecord({NORMALISER: float(metrics[NORMALISER])})
            return Message(RecordDict({"arrays": group, "metrics": metrics}), reply_to=msg)

    return app

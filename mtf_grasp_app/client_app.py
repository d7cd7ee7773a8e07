"""The robots' ClientApp: one app for every strategy, in simulation and in deployment.

Handlers (message types of :mod:`strategies.protocol`):

* ``query``           DDS and sample count (plus partition id and node attributes);
* ``train``           plain local training (vanilla FL, and MTF-Grasp's low-level robots);
* ``train.top``       a top-level robot's ``e_t`` epochs on the global model, kept as seed;
* ``train.group``     its ``e_r`` epochs continuing from the kept seed (no model download);
* ``train.aggregate`` its group aggregation (FedAvg or FedNova) as the group's sub-server;
* ``evaluate``        accuracy of the sent model, or of the robot's last local model;
* ``evaluate.final``  the final global model, saved on the robot for ``mtf-grasp predict``
                      (:mod:`mtf_grasp_app.federation.delivery`).

Per-node state lives in ``context.state`` (simulated robots share processes).

Torch loads on the first message that builds a model (training or evaluation), once per process:
``query`` and ``train.aggregate`` never need it, and a deployed robot starts a process per message.
"""

from __future__ import annotations

import logging
import os
import time

import numpy as np
from flwr.app import Array, ArrayRecord, ConfigRecord, Context, Message, MetricRecord, RecordDict
from flwr.clientapp import ClientApp
from flwr.common import log

from mtf_grasp_app.federation.delivery import FINAL_MODEL, receive_final_model
from mtf_grasp_app.federation.faults import fault_for
from mtf_grasp_app.federation.logs import use_flower_console
from mtf_grasp_app.federation.robot import (
    Phase,
    RobotData,
    RobotUpdate,
    check_device,
    evaluate_arrays,
    load_robot_data,
    select_device,
    train_robot,
)
from mtf_grasp_app.federation.roots import DATA_ROOT_KEY, check_robot_paths
from mtf_grasp_app.settings import RunSettings, load_settings
from strategies.protocol import (
    AGGREGATION,
    ARRAYS_KEY,
    CONFIG_KEY,
    DDS,
    EPOCHS,
    JOB_ENDED,
    JOB_STARTED,
    METRICS_KEY,
    NORMALISER,
    NUM_EXAMPLES,
    NUM_STEPS,
    ROUND_OFFSET,
    SERVER_ROUND,
    WORKER,
)
from strategies.relay import aggregate_group

use_flower_console()
app = ClientApp()

# context.state keys
SEED = "relay-seed"  # the seed this robot produced as a top-level robot (ArrayRecord)
SEED_NORMALISER = "relay-seed-normaliser"
OWN = "relay-own"  # its continued model of train.group
OWN_METRICS = "relay-own-metrics"
LOCAL = "local-model"  # its last locally trained model (per-robot evaluation)


def _prepare_torch() -> None:
    """Load torch (the first time in this process) and set its threads, for a message that runs a model."""
    # With torch._dynamo, which the first optimiser a process creates would import (seconds on a busy
    # machine): loaded here, before a handler's clock starts, it stays out of the training it times.
    import torch._dynamo  # noqa: F401

    from mtf_grasp_app.grasp.threads import configure_threads

    # Under Ray each ClientApp actor gets OMP_NUM_THREADS = its CPUs; elsewhere use the machine.
    omp = os.environ.get("OMP_NUM_THREADS", "")
    configure_threads(int(omp) if omp.isdigit() and int(omp) > 0 else None)


def _robot(context: Context) -> tuple[RunSettings, RobotData]:
    settings = load_settings(context.run_config, check_paths=False)
    # the run config's data paths resolve under this robot's roots before anything opens them
    check_robot_paths(settings, context.node_config, keys=("data-dir", "categories"))
    return settings, load_robot_data(settings, context.node_config)


def _config(message: Message) -> ConfigRecord:
    return message.content.config_records.get(CONFIG_KEY, ConfigRecord())


def _round(message: Message) -> int:
    config = _config(message)
    return int(config.get(SERVER_ROUND, 0)) + int(config.get(ROUND_OFFSET, 0))


def _inject(settings: RunSettings, robot: RobotData, message: Message, action: str) -> bool:
    """Act out an injected fault; return True when the reply must carry NaN weights."""
    if not settings.inject_fault:
        return False
    fault = fault_for(settings.inject_fault, robot.partition_id, _round(message), action)
    if fault is None:
        return False
    fault.before_reply()
    return fault.kind == "nan"


def _poisoned(arrays: ArrayRecord) -> ArrayRecord:
    """Every float array NaN; integer arrays (BatchNorm's counters), which cannot hold NaN, kept."""
    values = {k: v.numpy() for k, v in arrays.items()}
    return ArrayRecord({k: Array(np.full_like(v, np.nan) if np.issubdtype(v.dtype, np.floating) else v)
                        for k, v in values.items()})


def _train_metrics(robot: RobotData, update: RobotUpdate, started: float, ended: float) -> MetricRecord:
    return MetricRecord({
        NUM_EXAMPLES: robot.num_examples,
        NUM_STEPS: update.stats.num_steps,
        NORMALISER: update.normaliser,
        "train-loss": update.stats.loss,
        "train-seconds": update.stats.seconds,
        # the round's timeline (strategies.timeline): when, and in which process (a Ray actor in simulation)
        JOB_STARTED: started,
        JOB_ENDED: ended,
        WORKER: os.getpid(),
    })


def _train(message: Message, context: Context, action: str, start: ArrayRecord,
           phase: Phase) -> tuple[ArrayRecord, MetricRecord]:
    """The one training recipe of every handler: the message's epochs from ``start`` on this robot's data.

    Returns the model to reply with (NaN under an injected ``nan`` fault) and its metrics; the honest
    model is kept as the robot's last local model when the run evaluates those (``evaluate-robots``):
    a thousand simulated robots' models would otherwise sit in their node states for nothing.
    """
    _prepare_torch()
    started = time.time()
    settings, robot = _robot(context)
    nan = _inject(settings, robot, message, action)
    epochs = int(_config(message)[EPOCHS])
    update = train_robot(settings, robot, start, epochs, _round(message), phase,
                         select_device(settings, context.node_config))
    ended = time.time()
    if settings.evaluate_robots:
        context.state[LOCAL] = update.arrays
    log(logging.INFO, "Robot %d %s round %d: %d epochs, %d steps, loss %.4f, %.1fs", robot.partition_id, action,
        _round(message), epochs, update.stats.num_steps, update.stats.loss, update.stats.seconds)
    return (_poisoned(update.arrays) if nan else update.arrays), _train_metrics(robot, update, started, ended)


@app.query()
def query(message: Message, context: Context) -> Message:
    """Report DDS and |D^r| (never the class histogram), and the robot's stable key."""
    settings, robot = _robot(context)
    _inject(settings, robot, message, "query")
    check_device(settings, context.node_config)  # a device this robot lacks fails the ranking, before training
    metrics = MetricRecord({NUM_EXAMPLES: robot.num_examples, DDS: robot.dds})
    if robot.partition_id >= 0:
        metrics["partition-id"] = robot.partition_id
    attributes = ConfigRecord({k: v for k, v in context.node_config.items()
                               if isinstance(v, str) and k not in ("data-dir", "categories", "dataset", DATA_ROOT_KEY)})
    return Message(RecordDict({METRICS_KEY: metrics, "attributes": attributes}), reply_to=message)


@app.train()
def train(message: Message, context: Context) -> Message:
    """Plain local training from the sent model."""
    arrays, metrics = _train(message, context, "train", message.content[ARRAYS_KEY], Phase.LOCAL)
    return Message(RecordDict({ARRAYS_KEY: arrays, METRICS_KEY: metrics}), reply_to=message)


@app.train("top")
def train_top(message: Message, context: Context) -> Message:
    """Top-level robot: e_t epochs on the global model; the result is kept as the group's seed."""
    arrays, metrics = _train(message, context, "train.top", message.content[ARRAYS_KEY], Phase.TOP)
    context.state[SEED] = arrays
    context.state[SEED_NORMALISER] = MetricRecord({NORMALISER: float(metrics[NORMALISER])})
    return Message(RecordDict({ARRAYS_KEY: arrays, METRICS_KEY: metrics}), reply_to=message)


@app.train("group")
def train_group(message: Message, context: Context) -> Message:
    """Top-level robot: e_r epochs continuing from its own seed; only metrics travel."""
    if SEED not in context.state:
        raise RuntimeError("train.group before train.top: this robot holds no seed")
    arrays, metrics = _train(message, context, "train.group", context.state[SEED], Phase.LOCAL)
    context.state[OWN] = arrays
    context.state[OWN_METRICS] = metrics
    return Message(RecordDict({METRICS_KEY: metrics}), reply_to=message)


@app.train("aggregate")
def train_aggregate(message: Message, context: Context) -> Message:
    """Top-level robot as sub-server: aggregate its own model with its members' models."""
    for key in (SEED, OWN, OWN_METRICS):
        if key not in context.state:
            raise RuntimeError(f"train.aggregate without {key!r} in this robot's state")
    settings, robot = _robot(context)
    _inject(settings, robot, message, "train.aggregate")
    started = time.perf_counter()
    own_metrics = context.state[OWN_METRICS]
    group, metrics = aggregate_group(
        message.content,
        seed=context.state[SEED],
        own=context.state[OWN],
        own_num_examples=int(own_metrics[NUM_EXAMPLES]),
        own_normaliser=float(own_metrics[NORMALISER]),
        seed_normaliser=float(context.state[SEED_NORMALISER][NORMALISER]),
        aggregation=str(_config(message).get(AGGREGATION, "fedavg")),
    )
    # A further inner round continues from the group model.
    context.state[SEED] = group
    context.state[SEED_NORMALISER] = MetricRecord({NORMALISER: float(metrics[NORMALISER])})
    log(logging.INFO, "Robot %d aggregated its group of %d in %.2fs", robot.partition_id,
        int(metrics["num-members"]) + 1, time.perf_counter() - started)
    return Message(RecordDict({ARRAYS_KEY: group, METRICS_KEY: metrics}), reply_to=message)


@app.evaluate()
def evaluate(message: Message, context: Context) -> Message:
    """Rectangle-metric accuracy on the robot's test set.

    Of the sent model, or (config ``model = "local"``) of this robot's last local model.
    """
    _prepare_torch()
    settings, robot = _robot(context)
    _inject(settings, robot, message, "evaluate")
    if str(_config(message).get("model", "")) == "local":
        if LOCAL not in context.state:
            raise RuntimeError("no local model to evaluate: this robot has not trained yet, or the run "
                               "config has evaluate-robots = false (then no robot keeps its local model)")
        arrays = context.state[LOCAL]
    else:
        arrays = message.content[ARRAYS_KEY]
    stats = evaluate_arrays(settings, arrays, robot.test, select_device(settings, context.node_config))
    metrics = MetricRecord({"accuracy": stats.accuracy, "loss": stats.loss, NUM_EXAMPLES: stats.num_examples})
    return Message(RecordDict({METRICS_KEY: metrics}), reply_to=message)


@app.evaluate("final")
def final_model(message: Message, context: Context) -> Message:
    """Save the final global model on this robot and answer where, with the digest of the saved file."""
    settings = load_settings(context.run_config, check_paths=False)
    partition_id = context.node_config.get("partition-id")
    if settings.inject_fault and isinstance(partition_id, int):  # no data load: delivery needs none
        fault = fault_for(settings.inject_fault, partition_id, _round(message), FINAL_MODEL)
        if fault is not None:
            fault.before_reply()
    check_robot_paths(settings, context.node_config, keys=("output-dir",))  # where it writes, without model-dir
    receipt = receive_final_model(message, settings, context.node_config, context.node_id)
    return Message(receipt, reply_to=message)

"""The message protocol between the strategies of this package and a ClientApp.

A ClientApp that only implements plain ``train`` and ``query`` works with every strategy here (the
MTF-Grasp strategy then aggregates groups on the server, ``relay="server"``). The relay actions let
a top-level robot act as its group's sub-server (``relay="client"``).

========================  =====================================================================
message type              ClientApp's job
========================  =====================================================================
``query``                 reply a MetricRecord with ``num-examples`` and ``dds`` (optionally
                          ``partition-id``); nothing else leaves the robot
``train``                 train ``config["local-epochs"]`` epochs from ``arrays``, reply the
                          model and ``num-examples``, ``num-steps`` (and ``normaliser`` when it
                          is not the step count); optionally ``job-started``, ``job-ended``
                          (epoch seconds) and ``worker`` (its process id) for the timeline
``train.top``             as ``train``, and also keep the result as the group's seed
``train.group``           continue ``config["local-epochs"]`` epochs from the kept seed (no
                          model is sent), keep the result, reply metrics only
``train.aggregate``       aggregate the kept own model with the members' models carried in the
                          message (``member-<k>`` ArrayRecords, ``member-<k>`` MetricRecords) by
                          ``config["aggregation"]`` ("fedavg" or "fednova") and, when present,
                          the robust rule ``config["robust"]`` (with ``clip-norm``,
                          ``trim-fraction``) and FedNova's bound ``config["max-extrapolation"]``,
                          reply the group model
``evaluate``              evaluate ``arrays`` (or the robot's last local model when
                          ``config["model"] == "local"``), reply ``accuracy``, ``loss``,
                          ``num-examples``
========================  =====================================================================
"""

from __future__ import annotations

__all__ = [
    "ARRAYS_KEY",
    "CONFIG_KEY",
    "METRICS_KEY",
    "NUM_EXAMPLES",
    "NUM_STEPS",
    "NORMALISER",
    "DDS",
    "EPOCHS",
    "SERVER_ROUND",
    "ROUND_OFFSET",
    "JOB_STARTED",
    "JOB_ENDED",
    "WORKER",
    "AGGREGATION",
    "ROBUST",
    "CLIP_NORM",
    "TRIM_FRACTION",
    "MAX_EXTRAPOLATION",
    "QUERY",
    "TRAIN",
    "TRAIN_TOP",
    "TRAIN_GROUP",
    "TRAIN_AGGREGATE",
    "EVALUATE",
    "REPLIES",
    "handler_decorator",
    "member_key",
]

# Record keys
ARRAYS_KEY = "arrays"
CONFIG_KEY = "config"
METRICS_KEY = "metrics"

# Metric and config keys
NUM_EXAMPLES = "num-examples"
NUM_STEPS = "num-steps"
NORMALISER = "normaliser"
DDS = "dds"
EPOCHS = "local-epochs"
SERVER_ROUND = "server-round"
ROUND_OFFSET = "round-offset"  # added to server-round by robots when a resumed run restarts counting
# Optional in a training reply, for the round's timeline (strategies.timeline): when the job started
# and ended on the robot (wall clock, seconds since the epoch) and which worker process ran it (its pid)
JOB_STARTED = "job-started"
JOB_ENDED = "job-ended"
WORKER = "worker"
AGGREGATION = "aggregation"
# train.aggregate only, and only with a robust rule: the relay combines its group by it too
ROBUST = "robust"
CLIP_NORM = "clip-norm"
TRIM_FRACTION = "trim-fraction"
# train.aggregate only, and only when the strategy bounds FedNova's step: the relay bounds it too
MAX_EXTRAPOLATION = "max-extrapolation"

# Message types
QUERY = "query"
TRAIN = "train"
TRAIN_TOP = "train.top"
TRAIN_GROUP = "train.group"
TRAIN_AGGREGATE = "train.aggregate"
EVALUATE = "evaluate"


def member_key(index: int) -> str:
    """Record key of the ``index``-th member update inside a ``train.aggregate`` message."""
    return f"member-{index}"


# What a ClientApp's handler must reply, per message type (the table above, for error messages).
REPLIES = {
    QUERY: "a MetricRecord with 'num-examples' (its training samples) and 'dds' "
           "(strategies.ranking.data_distribution_score of its label counts), optionally 'partition-id'",
    TRAIN: "the model trained config['local-epochs'] epochs from 'arrays', and a MetricRecord with "
           "'num-examples' (and 'num-steps' or 'normaliser' for FedNova)",
    TRAIN_TOP: "as 'train', keeping the trained model in context.state as its group's seed",
    TRAIN_GROUP: "a MetricRecord with 'num-examples' after config['local-epochs'] more epochs from the kept "
                 "seed, keeping that model in context.state",
    TRAIN_AGGREGATE: "the group model from strategies.relay.aggregate_group and its MetricRecord",
    EVALUATE: "a MetricRecord with 'num-examples' and the evaluation metrics of 'arrays'",
}


def handler_decorator(message_type: str) -> str:
    """The ClientApp decorator that registers a handler: ``"train.top"`` -> ``@app.train("top")``."""
    category, _, action = message_type.partition(".")
    return f'@app.{category}("{action}")' if action else f"@app.{category}()"

"""A ClientApp's side of the strategies here: epochs from the message, and the relay's state.

Every training message of this package carries its epoch count in its ConfigRecord
(:func:`local_epochs`); a ClientApp that reads ``context.run_config`` instead silently ignores
``top_epochs``/``low_epochs``.

With ``relay="client"`` a top-level robot acts as its group's sub-server. Its ClientApp keeps the
seed it trains in ``train.top`` (:func:`keep_seed`), continues from it in ``train.group``
(:func:`kept_seed`, then :func:`keep_own`), and answers ``train.aggregate`` with
:func:`aggregate_reply`, which aggregates the kept model with the members' models by
:func:`aggregate_group`. ``context.state`` persists per node across the messages of a run, so that
is where the models wait.
"""

from __future__ import annotations

import math

from flwr.app import ArrayRecord, Context, Message, MetricRecord, RecordDict

from .aggregation import DEFAULT_TRIM_FRACTION, ROBUST_RULES, aggregate_updates, check_max_extrapolation, check_update
from .claims import reported_count, reported_real
from .protocol import (
    AGGREGATION,
    ARRAYS_KEY,
    CLIP_NORM,
    CONFIG_KEY,
    EPOCHS,
    MAX_EXTRAPOLATION,
    METRICS_KEY,
    NORMALISER,
    NUM_EXAMPLES,
    NUM_STEPS,
    ROBUST,
    TRIM_FRACTION,
    member_key,
)

__all__ = ["aggregate_group", "aggregate_reply", "keep_own", "keep_seed", "kept_seed", "local_epochs",
           "max_extrapolation_of", "read_member_updates", "robust_rule"]

# context.state keys of the relay: the seed (train.top) and the robot's own continued model (train.group)
SEED, OWN = "mtf-seed", "mtf-own"


def local_epochs(message: Message) -> int:
    """The epochs a training message asks for (``config["local-epochs"]``).

    Raises
    ------
    ValueError
        When the message carries no such value (it did not come from a strategy of this package,
        or a FedAvg without a ``train_config`` naming it).
    """
    config = message.content.config_records.get(CONFIG_KEY)
    if config is None or EPOCHS not in config:
        raise ValueError(f"message {message.metadata.message_type!r} has no {EPOCHS!r} in its {CONFIG_KEY!r} "
                         "ConfigRecord")
    return int(config[EPOCHS])


def _normaliser(metrics: MetricRecord) -> float:
    """A training reply's FedNova normaliser, with the fallbacks the server uses (num-steps, then 1)."""
    return float(metrics.get(NORMALISER, metrics.get(NUM_STEPS, 1)))


def _keep(context: Context, name: str, arrays: ArrayRecord, metrics: MetricRecord) -> None:
    context.state[name] = arrays
    context.state[name + "-metrics"] = metrics


def _kept(context: Context, name: str, handler: str) -> tuple[ArrayRecord, MetricRecord]:
    if name not in context.state:
        raise RuntimeError(f"nothing kept for {handler}: the relay handlers must run in order "
                           "(train.top keep_seed, train.group keep_own, train.aggregate)")
    arrays, metrics = context.state[name], context.state[name + "-metrics"]
    assert isinstance(arrays, ArrayRecord) and isinstance(metrics, MetricRecord)
    return arrays, metrics


def keep_seed(context: Context, arrays: ArrayRecord, metrics: MetricRecord) -> None:
    """In ``train.top``: keep the model just trained (and its reply metrics) as the group's seed."""
    _keep(context, SEED, arrays, metrics)


def kept_seed(context: Context) -> ArrayRecord:
    """In ``train.group``: the seed to continue from (``train.group`` carries no model)."""
    return _kept(context, SEED, "train.group")[0]


def keep_own(context: Context, arrays: ArrayRecord, metrics: MetricRecord) -> None:
    """In ``train.group``: keep the robot's own continued model until ``train.aggregate``."""
    _keep(context, OWN, arrays, metrics)


def aggregate_reply(message: Message, context: Context) -> Message:
    """In ``train.aggregate``: the reply with the group model of the kept models and the members'.

    The group model also becomes the seed of a next inner round, if the strategy runs one.
    """
    seed, seed_metrics = _kept(context, SEED, "train.aggregate")
    own, own_metrics = _kept(context, OWN, "train.aggregate")
    group, metrics = aggregate_group(message.content, seed, own, int(own_metrics[NUM_EXAMPLES]),
                                     _normaliser(own_metrics), _normaliser(seed_metrics),
                                     str(message.content[CONFIG_KEY][AGGREGATION]))
    keep_seed(context, group, MetricRecord({NORMALISER: float(metrics[NORMALISER])}))
    return Message(RecordDict({ARRAYS_KEY: group, METRICS_KEY: metrics}), reply_to=message)


def read_member_updates(content: RecordDict) -> list[tuple[ArrayRecord, int, float]]:
    """The members' ``(model, num-examples, normaliser)`` carried by a ``train.aggregate`` message."""
    members = []
    index = 0
    while member_key(index) in content:
        arrays = content[member_key(index)]
        metrics = content[member_key(index) + "-metrics"]
        if not isinstance(arrays, ArrayRecord) or not isinstance(metrics, MetricRecord):
            raise ValueError(f"malformed member record {member_key(index)!r}")
        # the server checked these numbers; checking again costs nothing and keeps a NaN or an
        # infinite weight out of this robot's arithmetic whoever sent the message
        members.append((arrays, reported_count(NUM_EXAMPLES, metrics.get(NUM_EXAMPLES), math.inf),
                        reported_real(NORMALISER, metrics.get(NORMALISER), 0.0, math.inf)))
        index += 1
    return members


def robust_rule(content: RecordDict) -> tuple[str | None, float | None, float]:
    """The robust rule a ``train.aggregate`` message asks for: ``(robust, clip_norm, trim_fraction)``.

    ``(None, None, 0.2)`` when its config names none (the plain rule). An unknown rule is a
    ValueError: aggregating a group by another rule than the strategy's would go unnoticed.
    """
    config = content.config_records.get(CONFIG_KEY)
    if config is None or ROBUST not in config:
        return None, None, DEFAULT_TRIM_FRACTION
    robust = config[ROBUST]
    if robust not in ROBUST_RULES:
        raise ValueError(f"config {ROBUST!r} must be one of {ROBUST_RULES}, got {robust!r}")
    clip_norm = config.get(CLIP_NORM)
    trim_fraction = config.get(TRIM_FRACTION, DEFAULT_TRIM_FRACTION)
    return (str(robust), None if clip_norm is None else reported_real(CLIP_NORM, clip_norm, 0.0, math.inf),
            reported_real(TRIM_FRACTION, trim_fraction, 0.0, 0.5))


def max_extrapolation_of(content: RecordDict) -> float | None:
    """FedNova's bound a ``train.aggregate`` message asks for (``max-extrapolation``), or None.

    A value that is not a finite number ``>= 1`` is a ValueError naming the key.
    """
    config = content.config_records.get(CONFIG_KEY)
    if config is None or MAX_EXTRAPOLATION not in config:
        return None
    try:
        return check_max_extrapolation(config[MAX_EXTRAPOLATION])
    except ValueError as error:
        raise ValueError(f"config {MAX_EXTRAPOLATION!r}: {error}") from None


def aggregate_group(
    content: RecordDict,
    seed: ArrayRecord,
    own: ArrayRecord,
    own_num_examples: int,
    own_normaliser: float,
    seed_normaliser: float,
    aggregation: str,
) -> tuple[ArrayRecord, MetricRecord]:
    """Aggregate the relay's own model with its members' models, all trained from ``seed``.

    Returns the group model and the reply metrics: the group's ``num-examples`` and its
    ``normaliser`` ``seed_normaliser + tau_eff`` (the relayed model's effective steps from the
    global model; see :mod:`strategies.mtf_grasp`). The message's config says whether a robust
    rule replaces the weighted sum (:func:`robust_rule`), as the strategy's ``robust`` does on the
    server, and whether FedNova's step is bounded (:func:`max_extrapolation_of`).
    """
    robust, clip_norm, trim_fraction = robust_rule(content)
    max_extrapolation = max_extrapolation_of(content)
    members = read_member_updates(content)
    for arrays, _, _ in members:
        if (problem := check_update(seed, arrays)) is not None:
            raise ValueError(f"member update unusable: {problem}")
    records = [own] + [m[0] for m in members]
    weights = [own_num_examples] + [m[1] for m in members]
    normalisers = [own_normaliser] + [m[2] for m in members]
    group_model, tau_eff = aggregate_updates(seed, records, weights, normalisers, aggregation, robust, clip_norm,
                                             trim_fraction, max_extrapolation)
    metrics = MetricRecord(
        {
            NUM_EXAMPLES: int(sum(weights)),
            NORMALISER: float(seed_normaliser + tau_eff),
            "num-members": len(members),
        }
    )
    return group_model, metrics

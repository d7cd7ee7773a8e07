"""Screening of training replies before aggregation: failed, malformed and poisoned updates."""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from logging import WARNING

from flwr.app import ArrayRecord, Message, MetricRecord
from flwr.common import log

from .aggregation import check_update
from .claims import ReplyLimits, TrainClaim, check_train_metrics

__all__ = ["Update", "Rejection", "error_reason", "metrics_from_reply", "missing_handler", "screen_train_replies",
           "update_from_reply"]

# Flower's SuperNode and simulation engine report a ClientApp's exception as
# "<class 'TYPE'>:<'TEXT'>"; under Ray, TEXT is a traceback ending in "Message: <the exception's text>".
_FLOWER_REASON = re.compile(r"<class '([^']*)'>:<'(.*)'>", re.DOTALL)
_RAY_MESSAGE = "Message: "
# What flwr.clientapp.ClientApp raises for a message type it has no handler for (flwr 1.42).
_NO_HANDLER = re.compile(r"No (train|evaluate|query) function registered with name '(\w+)'")
_DEFAULT_ACTION = "default"


@dataclass(frozen=True)
class Update:
    """A usable training reply: the model and the numbers aggregation needs."""

    node_id: int
    arrays: ArrayRecord
    num_examples: int
    normaliser: float
    metrics: MetricRecord


@dataclass(frozen=True)
class Rejection:
    """A reply that is not aggregated, and why."""

    node_id: int
    reason: str


def _single(records: dict, what: str) -> object:
    if len(records) != 1:
        raise ValueError(f"expected exactly one {what}, got {len(records)}")
    return next(iter(records.values()))


def error_reason(reply: Message) -> str:
    """The reason of an error reply, on one line, for logs and results files.

    ``"<class 'RuntimeError'>:<'disk full'>"`` becomes ``"RuntimeError: disk full"``; a Ray
    traceback is reduced to the ClientApp's own message; any other reason is kept as it is.
    """
    reason = reply.error.reason
    match = _FLOWER_REASON.fullmatch(reason.strip())
    if match is None:
        return reason
    kind, text = match.groups()
    if _RAY_MESSAGE in text:
        return text.rsplit(_RAY_MESSAGE, 1)[1].strip()
    return f"{kind.rsplit('.', 1)[-1]}: {text.strip()}"


def missing_handler(reason: str) -> str | None:
    """The message type a ClientApp has no handler for, when an error reason says so.

    ``"No train function registered with name 'top'"`` (under any of Flower's wrappings) gives
    ``"train.top"``; a reason that is about anything else gives None.
    """
    match = _NO_HANDLER.search(reason)
    if match is None:
        return None
    category, action = match.groups()
    return category if action == _DEFAULT_ACTION else f"{category}.{action}"


def update_from_reply(reply: Message, reference: ArrayRecord | None, limits: ReplyLimits | None = None,
                      claim: TrainClaim | None = None) -> Update:
    """Read one training reply; raise ValueError saying what is wrong with it.

    Its scalars pass :func:`strategies.claims.check_train_metrics` (``limits``, default
    :class:`~strategies.claims.ReplyLimits`; ``claim``, what the server expects of this reply);
    ``normaliser`` falls back to ``num-steps`` (plain SGD) and then to 1. Its model must match
    ``reference`` (keys, stype, shapes, dtypes, checked before decoding; finite values within
    ``limits.max_abs_weight``); None skips that check.
    """
    if reply.has_error():
        raise ValueError(f"error reply: {error_reason(reply)}")
    limits = limits or ReplyLimits()
    content = reply.content
    arrays = _single(content.array_records, "ArrayRecord")
    metrics = _single(content.metric_records, "MetricRecord")
    assert isinstance(arrays, ArrayRecord) and isinstance(metrics, MetricRecord)
    num_examples, normaliser = check_train_metrics(metrics, limits, claim)
    if reference is not None and (problem := check_update(reference, arrays, limits.max_abs_weight)) is not None:
        raise ValueError(problem)
    return Update(reply.metadata.src_node_id, arrays, num_examples, normaliser, metrics)


def metrics_from_reply(reply: Message, limits: ReplyLimits | None = None,
                       claim: TrainClaim | None = None) -> tuple[int, float]:
    """A metrics-only training reply's checked ``(num-examples, normaliser)`` (``train.group``).

    Raises ValueError as :func:`update_from_reply` does.
    """
    if reply.has_error():
        raise ValueError(f"error reply: {error_reason(reply)}")
    metrics = _single(reply.content.metric_records, "MetricRecord")
    assert isinstance(metrics, MetricRecord)
    return check_train_metrics(metrics, limits or ReplyLimits(), claim)


def screen_train_replies(
    replies: Iterable[Message], reference: ArrayRecord | None, limits: ReplyLimits | None = None,
    claims: Mapping[int, TrainClaim] | None = None,
) -> tuple[list[Update], list[Rejection]]:
    """Split replies into usable updates and rejections (each rejection is logged).

    Parameters
    ----------
    replies : iterable of Message
        Training replies, error replies included.
    reference : ArrayRecord or None
        The model the clients started from: updates must match its keys, shapes and dtypes and
        be finite. None skips that check.
    limits : ReplyLimits, optional
        The bounds of :mod:`strategies.claims` (default: its defaults).
    claims : mapping of int to TrainClaim, optional
        Node id -> what the server expects of that node's reply (e.g. its ranking report).
    """
    updates: list[Update] = []
    rejections: list[Rejection] = []
    for reply in replies:
        try:
            claim = (claims or {}).get(reply.metadata.src_node_id)
            updates.append(update_from_reply(reply, reference, limits, claim))
        except ValueError as err:
            rejection = Rejection(reply.metadata.src_node_id, str(err))
            log(WARNING, "Update of node %d rejected: %s", rejection.node_id, rejection.reason)
            rejections.append(rejection)
    return updates, rejections

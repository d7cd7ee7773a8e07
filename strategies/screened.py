"""Vanilla strategies made robust for robots that fail: every wait bounded, replies screened.

Flower's node sampling waits without bound for ``min_train_nodes`` and draws nodes with the
unseeded ``random`` module; its FedAvg aggregates whatever arrives, NaN included, in arrival order.
:class:`ScreenedRounds` sends each round to the known robots still connected, screens every reply
(:func:`strategies.replies.update_from_reply`: errors, wrong keys/shapes/dtypes, NaN/Inf,
implausible numbers), keeps the global model's dtypes (Flower's FedAvg turns an integer array, such
as BatchNorm's ``num_batches_tracked``, into float64), refuses a new model that is not finite (the
previous one stays), keeps the round's failures and timeline (:mod:`strategies.timeline`) for
results files, aggregates in robot-key order (reproducible sums) and stops with
:class:`~strategies.errors.NotEnoughUpdates` below ``min_updates`` (Flower's loop cannot retry a round).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Mapping
from logging import WARNING
from typing import Any

from flwr.app import ArrayRecord, ConfigRecord, Message, MessageType, MetricRecord, RecordDict
from flwr.common import log
from flwr.serverapp import Grid
from flwr.serverapp.strategy import FedAvg, Result

from .aggregation import cast_like, model_problem
from .claims import ReplyLimits, TrainClaim
from .errors import NotEnoughUpdates
from .fednova import FedNova
from .protocol import EPOCHS, SERVER_ROUND
from .ranking import natural_key
from .replies import update_from_reply
from .timeline import Job, job_or_none

__all__ = ["ScreenedRounds", "ScreenedFedAvg", "ScreenedFedNova"]


class ScreenedRounds:
    """A mixin for FedAvg-style strategies: bounded, screened, reproducible rounds.

    Parameters
    ----------
    robot_keys : mapping of int to str
        The robots of the run: node id -> robot key (e.g. the partition id). Each round goes to
        those still connected; nobody else is asked.
    min_updates : int (default: 1)
        Fewest usable updates for a round to count; fewer raises :class:`NotEnoughUpdates`.
    round_offset : int (default: 0)
        Added to Flower's round number in logs and errors (a resumed run restarts Flower's count).
    reported : mapping of int to int, optional
        Node id -> the sample count the robot reported before training (its ranking query): its
        training replies must carry the same ``num-examples``.
    limits : ReplyLimits, optional
        The bounds of :mod:`strategies.claims` replies are held to (default ``ReplyLimits()``).
    **kwargs
        The parameters of the strategy this mixin is combined with (FedAvg's).
    """

    def __init__(self, *, robot_keys: Mapping[int, str], min_updates: int = 1, round_offset: int = 0,
                 reported: Mapping[int, int] | None = None, limits: ReplyLimits | None = None,
                 **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.limits = limits or ReplyLimits()
        self.reported = dict(reported or {})
        self.epochs: int | None = None  # the epochs of this round's train messages (config local-epochs)
        self.last_model_refused: str | None = None
        self.robot_keys = dict(sorted(robot_keys.items(), key=lambda kv: natural_key(kv[1])))
        self.min_updates, self.round_offset = min_updates, round_offset
        self.timeout = 3600.0  # the reply timeout of start(), named in "no reply" failures
        self.sent: list[int] = []
        self.disconnected: list[int] = []
        self.last_failures: dict[str, str] = {}
        self.last_updates = 0
        self.sent_at = 0.0  # wall clock when this round's messages left
        self.last_timeline: list[Job] = []  # the round's training jobs, as their robots timed them

    def start(self, grid: Grid, initial_arrays: ArrayRecord, num_rounds: int = 3, timeout: float = 3600,
              train_config: ConfigRecord | None = None, evaluate_config: ConfigRecord | None = None,
              evaluate_fn: Callable[[int, ArrayRecord], MetricRecord | None] | None = None) -> Result:
        """Flower's loop (:meth:`flwr.serverapp.strategy.Strategy.start`), remembering ``timeout``.

        Flower's ``Result`` holds no model when no round produced one; here it then holds the
        initial model (every round's new model was refused, so that is the one that stands).
        """
        self.timeout = timeout
        result = super().start(grid, initial_arrays, num_rounds, timeout, train_config,  # type: ignore[misc]
                               evaluate_config, evaluate_fn)
        if not result.arrays:
            result.arrays = initial_arrays
        return result

    def configure_train(self, server_round: int, arrays: ArrayRecord, config: ConfigRecord,
                        grid: Grid) -> Iterable[Message]:
        """The global model to every known robot that is still connected (no waiting)."""
        connected = set(grid.get_node_ids())
        self.sent = [n for n in self.robot_keys if n in connected]
        self.disconnected = [n for n in self.robot_keys if n not in connected]
        # The reference replies are screened against; FedNova's aggregate_train reads it too.
        self._current_arrays = arrays
        config = ConfigRecord({**config, SERVER_ROUND: server_round})  # a copy per round
        epochs = config.get(EPOCHS)
        self.epochs = epochs if isinstance(epochs, int) and not isinstance(epochs, bool) else None
        record = RecordDict({self.arrayrecord_key: arrays, self.configrecord_key: config})  # type: ignore[attr-defined]
        self.sent_at = time.time()  # Flower's loop sends them as soon as this returns
        return [Message(record, dst_node_id=n, message_type=MessageType.TRAIN) for n in self.sent]

    def aggregate_train(self, server_round: int,
                        replies: Iterable[Message]) -> tuple[ArrayRecord | None, MetricRecord | None]:
        """Screen the replies, record failures, aggregate the usable ones in key order, in the global model's dtypes."""
        replies = list(replies)
        failures: dict[str, str] = {}
        usable = []
        received_at = time.time()
        self.last_timeline = []
        for reply in replies:
            key = self.robot_keys.get(reply.metadata.src_node_id, str(reply.metadata.src_node_id))
            if not reply.has_error() and (metrics := next(iter(reply.content.metric_records.values()), None)):
                job = job_or_none(metrics, key, "local", self.sent_at, received_at)
                if job is not None:
                    self.last_timeline.append(job)
            claim = TrainClaim(epochs=self.epochs, num_examples=self.reported.get(reply.metadata.src_node_id))
            try:
                update_from_reply(reply, self._current_arrays, self.limits, claim)
                usable.append(reply)
            except ValueError as err:
                failures[key] = str(err)
        answered = {r.metadata.src_node_id for r in replies}
        for node_id in self.sent:
            if node_id not in answered:
                failures[self.robot_keys[node_id]] = f"no reply within {self.timeout:.0f}s"
        for node_id in self.disconnected:
            failures[self.robot_keys[node_id]] = "not connected"
        for key, reason in failures.items():
            log(WARNING, "Round %d: robot %s failed: %s", server_round + self.round_offset, key, reason)
        self.last_failures = dict(sorted(failures.items(), key=lambda kv: natural_key(kv[0])))
        self.last_timeline.sort(key=lambda job: (job.start, natural_key(job.robot)))
        self.last_updates = len(usable)
        if len(usable) < self.min_updates:
            raise NotEnoughUpdates(
                f"round {server_round + self.round_offset}: {len(usable)} usable updates, fewer than "
                f"min-updates={self.min_updates}; failures: {self.last_failures}"
            )
        usable.sort(key=lambda r: natural_key(self.robot_keys[r.metadata.src_node_id]))
        self.last_model_refused = None  # FedNova's aggregate_train sets it when it refuses its model
        arrays, metrics = super().aggregate_train(server_round, usable)  # type: ignore[misc]
        if arrays is not None:
            arrays = cast_like(arrays, self._current_arrays)  # Flower's FedAvg returns integer arrays as float64
            self.last_model_refused = model_problem(arrays, self.limits.max_abs_weight)
        if arrays is not None and self.last_model_refused is not None:
            # Flower's loop keeps the previous global model when aggregate_train returns none
            log(WARNING, "Round %d: the new global model is refused (%s); the previous one is kept",
                server_round + self.round_offset, self.last_model_refused)
            return None, metrics
        return arrays, metrics


class ScreenedFedAvg(ScreenedRounds, FedAvg):
    """Flower's own FedAvg with :class:`ScreenedRounds`."""


class ScreenedFedNova(ScreenedRounds, FedNova):
    """FedNova of :mod:`strategies.fednova` with :class:`ScreenedRounds`."""

"""The round engine of :class:`strategies.mtf_grasp.MTFGrasp`: one global round, pipelined per group.

No global barrier between the tiers: a group's second wave leaves as soon as its top-level robot's
seed arrives, whatever the other groups are doing. :class:`RoundRun` pushes messages, pulls
replies, and moves each group through its states (see :class:`GroupState`) one reply at a time.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from enum import StrEnum
from logging import WARNING
from typing import Protocol

from flwr.app import ArrayRecord, ConfigRecord, Message, MetricRecord, RecordDict
from flwr.common import log
from flwr.serverapp import Grid

from .aggregation import aggregate_updates, effective_steps
from .claims import ReplyLimits, TrainClaim
from .errors import ProtocolError
from .metering import array_bytes
from .outcomes import AggregatedBy, GroupOutcome, RoundOutcome
from .protocol import (
    AGGREGATION,
    ARRAYS_KEY,
    CLIP_NORM,
    CONFIG_KEY,
    EPOCHS,
    MAX_EXTRAPOLATION,
    NORMALISER,
    NUM_EXAMPLES,
    REPLIES,
    ROBUST,
    SERVER_ROUND,
    TRAIN,
    TRAIN_AGGREGATE,
    TRAIN_GROUP,
    TRAIN_TOP,
    TRIM_FRACTION,
    handler_decorator,
    member_key,
)
from .ranking import Ranking, natural_key
from .replies import Update, error_reason, metrics_from_reply, missing_handler, update_from_reply
from .timeline import job_or_none


class RoundHost(Protocol):
    """What the engine reads of its strategy (``MTFGrasp`` is one): settings and the first wave.

    A protocol rather than an import of :mod:`strategies.mtf_grasp`, which imports this module.
    """

    ranking: Ranking | None
    relay: str
    aggregation: str
    robust: str | None
    trim_fraction: float
    clip_norm: float | None
    max_extrapolation: float | None
    limits: ReplyLimits
    top_epochs: int
    low_epochs: int
    num_inner_rounds: int
    poll_interval: float

    def configure_train(self, server_round: int, arrays: ArrayRecord, config: ConfigRecord,
                        grid: Grid) -> Iterable[Message]:
        """The first wave of a round: the global model to every top-level robot."""
        ...

__all__ = ["GroupState", "ReplyKind", "RoundHost", "RoundRun", "Sent", "train_message"]


class ReplyKind(StrEnum):
    """What a pending message asked for, and so how its reply is handled."""

    TOP = "top"  # the top-level robot's e_t epochs from the global model: the group's seed
    MEMBER = "member"  # a low-level robot's e_r epochs from the seed
    OWN = "own"  # the top-level robot's e_r epochs from its seed (train.group; train with relay="server")
    AGGREGATE = "aggregate"  # the relay's group model (train.aggregate)


def train_message(node_id: int, arrays: ArrayRecord | None, config: ConfigRecord, server_round: int,
                  epochs: int, message_type: str, aggregation: str) -> Message:
    """A training instruction: ``config`` plus round, epochs and rule; ``arrays`` unless None."""
    cfg = ConfigRecord(dict(config))
    cfg[SERVER_ROUND] = server_round
    cfg[EPOCHS] = epochs
    cfg[AGGREGATION] = aggregation
    content = RecordDict({CONFIG_KEY: cfg})
    if arrays is not None:
        content[ARRAYS_KEY] = arrays
    return Message(content, dst_node_id=node_id, message_type=message_type, group_id=str(server_round))


@dataclass
class GroupState:
    """Mutable state of one group during a round.

    A group passes through four states, and only these fields say which:

    * seeding: the top-level robot's ``TOP`` message is pending (``seed`` is None);
    * wave: ``member_pending`` holds the members still to answer and ``own_done`` is False while
      the top-level robot's ``OWN`` message is pending;
    * aggregating: ``awaiting_aggregate`` (relay="client" only) while ``train.aggregate`` is out;
    * done: ``done`` (with ``result`` None when the group is skipped).

    Invariants, which :class:`RoundRun` keeps: ``member_pending``, ``member_updates``,
    ``own_done``, ``own_update`` and ``own_claim`` are reset only when a wave starts
    (:meth:`RoundRun.start_group_wave`), and within a wave ``member_pending`` only shrinks and
    ``own_done`` only turns True; ``relay_alive`` only turns False; the group leaves the wave in
    :meth:`RoundRun.finish_group_if_ready` alone, once nothing of the wave is pending; ``done``
    is final, so a group is aggregated once per inner round and never after.
    """

    top: int
    members: list[int]  # node ids in key order
    outcome: GroupOutcome
    seed: ArrayRecord | None = None
    seed_normaliser: float = 0.0  # a_top (plus tau_eff of finished inner rounds)
    relay_alive: bool = True  # the top-level robot still serves as sub-server
    own_update: Update | None = None  # relay="server": the top-level robot's e_r update
    own_claim: tuple[int, float] | None = None  # relay="client": its train.group (num-examples, normaliser)
    own_done: bool = False
    member_updates: dict[int, Update] = field(default_factory=dict)
    member_pending: set[int] = field(default_factory=set)
    inner_round: int = 1
    awaiting_aggregate: bool = False
    result: Update | None = None
    done: bool = False

    def member_updates_in_order(self) -> list[Update]:
        """The members' updates in the group's (key) order, not arrival order.

        The floating-point sums of an aggregate then never depend on which robot answered first
        (reproducible runs).
        """
        return [self.member_updates[m] for m in self.members if m in self.member_updates]


@dataclass(frozen=True)
class Sent:
    """A pushed message whose reply (or deadline) is awaited."""

    kind: ReplyKind
    node_id: int
    group: int  # node id of the group's top-level robot
    deadline: float
    logical: bool  # whether the reply travels over one of the paper's tier links
    sent_at: float  # wall clock when it left: the earliest its job can have started (the timeline)


class RoundRun:
    """One round's message flow: push a wave as soon as what it needs has arrived.

    Every sent message has a deadline; a reply past it counts as a failure and is ignored.
    """

    def __init__(self, strategy: RoundHost, grid: Grid, server_round: int, arrays: ArrayRecord,
                 config: ConfigRecord, phase_timeout: float) -> None:
        assert strategy.ranking is not None
        self.strategy, self.grid, self.server_round = strategy, grid, server_round
        self.global_arrays, self.config, self.phase_timeout = arrays, config, phase_timeout
        self.key = {r.node_id: r.key for r in strategy.ranking.robots}
        # what each robot told the ranking: its training replies must carry the same sample count
        self.reported = {r.node_id: r.num_examples for r in strategy.ranking.robots}
        self.outcome = RoundOutcome(server_round)
        self.started = time.monotonic()
        self.begun = False
        self.pending: dict[str, Sent] = {}
        self.by_server = strategy.relay == "server"
        self._handlers: dict[ReplyKind, Callable[[GroupState, Sent, Update | None, str | None], None]] = {
            ReplyKind.TOP: self._on_top,
            ReplyKind.MEMBER: self._on_member,
            ReplyKind.OWN: self._on_own,
            ReplyKind.AGGREGATE: self._on_aggregate,
        }
        # Members in key order (not the order robots answered the query): aggregates then sum in
        # the same order in every run, resumed runs included.
        members = {t.node_id: sorted(strategy.ranking.members(t.node_id), key=lambda r: natural_key(r.key))
                   for t in strategy.ranking.top_level}
        self.groups = {
            t.node_id: GroupState(
                top=t.node_id,
                members=[m.node_id for m in members[t.node_id]],
                outcome=GroupOutcome(
                    top=t.key,
                    members=[m.key for m in members[t.node_id]],
                    aggregated_by=AggregatedBy.SERVER if self.by_server else AggregatedBy.TOP_LEVEL_ROBOT,
                ),
            )
            for t in strategy.ranking.top_level
        }

    # ------------------------------------------------------------------ the loop
    def begin(self) -> None:
        """Send the round's first wave (the global model to the top-level robots), once.

        :meth:`run` calls it when nobody did: a strategy may call it earlier, to have the robots
        train while it still evaluates the previous round's model.
        """
        if self.begun:
            return
        self.begun = True
        for message in self.strategy.configure_train(self.server_round, self.global_arrays, self.config,
                                                     self.grid):
            self.push([(message, ReplyKind.TOP)], message.metadata.dst_node_id, logical=True)

    def run(self) -> list[Update]:
        """Drive the round to its end (sending its first wave unless :meth:`begin` did); return the group models."""
        self.begin()
        while self.pending:
            replies = list(self.grid.pull_messages(list(self.pending)))
            by_id = {r.metadata.reply_to_message_id: r for r in replies}
            now = time.monotonic()
            expired = [i for i, s in self.pending.items() if i not in by_id and s.deadline <= now]
            for msg_id in expired:
                self.handle(self.pending.pop(msg_id), None, f"no reply within {self.phase_timeout:.0f}s")
            for msg_id, reply in by_id.items():
                sent = self.pending.pop(msg_id, None)
                if sent is None:
                    continue
                size = array_bytes(reply.content) if reply.has_content() else 0
                self.outcome.traffic.physical += size
                if sent.logical:
                    self.outcome.traffic.logical += size
                self.handle(sent, reply, None)
            if self.pending and not replies:
                time.sleep(self.strategy.poll_interval)
        for g in self.groups.values():
            g.outcome.updates = sorted(set(g.outcome.updates), key=natural_key)
        self.outcome.timeline.sort(key=lambda job: (job.start, natural_key(job.robot)))
        self.outcome.groups = [g.outcome for g in self.groups.values()]
        return [g.result for g in self.groups.values() if g.result is not None]

    def push(self, items: list[tuple[Message, ReplyKind]], group: int, logical: bool) -> None:
        """Send messages of one kind; count their bytes; remember what each reply will answer."""
        if not items:
            return
        for message, _ in items:
            size = array_bytes(message.content)
            self.outcome.traffic.physical += size
            if logical:
                self.outcome.traffic.logical += size
        sent_at = time.time()
        ids = list(self.grid.push_messages([m for m, _ in items]))
        deadline = time.monotonic() + self.phase_timeout
        last_inner = self.groups[group].inner_round >= self.strategy.num_inner_rounds
        for msg_id, (message, kind) in zip(ids, items, strict=True):
            # Replies on the paper's tier links: member -> top, and group model -> server once per
            # round. With relay="server" the top-level robot's own update stands for that upload.
            reply_logical = kind == ReplyKind.MEMBER or (last_inner and (
                kind == ReplyKind.AGGREGATE or (kind == ReplyKind.OWN and self.by_server)))
            self.pending[msg_id] = Sent(kind, message.metadata.dst_node_id, group, deadline, reply_logical, sent_at)

    # ------------------------------------------------------------------ messages of a group
    def group_wave(self, group: GroupState) -> list[tuple[Message, ReplyKind]]:
        """The second wave for one group: the seed to its members, ``continue`` to its top robot."""
        assert group.seed is not None
        strategy = self.strategy
        messages = [
            (train_message(m, group.seed, self.config, self.server_round, strategy.low_epochs, TRAIN,
                           strategy.aggregation), ReplyKind.MEMBER)
            for m in group.members
        ]
        if group.relay_alive:
            # relay="client": the top-level robot continues from the seed it kept (no download)
            arrays, message_type = (group.seed, TRAIN) if self.by_server else (None, TRAIN_GROUP)
            own = train_message(group.top, arrays, self.config, self.server_round, strategy.low_epochs,
                                message_type, strategy.aggregation)
            messages.append((own, ReplyKind.OWN))
        return messages

    def aggregate_message(self, group: GroupState) -> Message:
        """The relay's last wave: the members' updates to the top-level robot."""
        cfg = ConfigRecord(dict(self.config))
        cfg[SERVER_ROUND] = self.server_round
        cfg[AGGREGATION] = self.strategy.aggregation
        if self.strategy.robust is not None:  # the relay must combine its group by the same rule
            cfg[ROBUST] = self.strategy.robust
            cfg[TRIM_FRACTION] = self.strategy.trim_fraction
            if self.strategy.clip_norm is not None:
                cfg[CLIP_NORM] = self.strategy.clip_norm
        if self.strategy.max_extrapolation is not None and self.strategy.aggregation == "fednova":
            cfg[MAX_EXTRAPOLATION] = self.strategy.max_extrapolation
        content = RecordDict({CONFIG_KEY: cfg})
        for index, update in enumerate(group.member_updates_in_order()):
            content[member_key(index)] = update.arrays
            metrics = MetricRecord({NUM_EXAMPLES: update.num_examples, NORMALISER: update.normaliser})
            content[member_key(index) + "-metrics"] = metrics
        return Message(content, dst_node_id=group.top, message_type=TRAIN_AGGREGATE,
                       group_id=str(self.server_round))

    def aggregate_on_server(self, group: GroupState) -> Update | None:
        """Aggregate a group on the server (relay="server", or when its top-level robot failed)."""
        assert group.seed is not None
        updates = group.member_updates_in_order()
        if group.own_update is not None:
            updates.insert(0, group.own_update)
        if not updates or sum(u.num_examples for u in updates) == 0:
            return None
        arrays, tau_eff = aggregate_updates(
            group.seed,
            [u.arrays for u in updates],
            [u.num_examples for u in updates],
            [u.normaliser for u in updates],
            self.strategy.aggregation,
            self.strategy.robust,
            self.strategy.clip_norm,
            self.strategy.trim_fraction,
            self.strategy.max_extrapolation,
        )
        return Update(group.top, arrays, sum(u.num_examples for u in updates),
                      group.seed_normaliser + tau_eff, MetricRecord())

    # ------------------------------------------------------------------ state changes
    def fail(self, group: GroupState, node_id: int, reason: str) -> None:
        """Record and log a robot's failure in this round."""
        group.outcome.failures[self.key[node_id]] = reason
        log(WARNING, "Round %d: robot %s failed: %s", self.server_round, self.key[node_id], reason)

    def start_group_wave(self, group: GroupState) -> None:
        """Send the seed to the group's members and ``continue`` to its top-level robot."""
        items = self.group_wave(group)
        group.member_pending = set(group.members)
        group.member_updates = {}
        group.own_done = not group.relay_alive
        group.own_update = None
        group.own_claim = None
        self.push([i for i in items if i[1] == ReplyKind.MEMBER], group.top, logical=True)
        self.push([i for i in items if i[1] == ReplyKind.OWN], group.top, logical=False)
        self.finish_group_if_ready(group)  # nothing sent: a group of one robot that failed

    def finish_group_if_ready(self, group: GroupState) -> None:
        """Once every member and the top-level robot answered, aggregate the group."""
        if group.done or group.awaiting_aggregate or group.member_pending or not group.own_done:
            return
        if not self.by_server and group.relay_alive:
            self.push([(self.aggregate_message(group), ReplyKind.AGGREGATE)], group.top, logical=False)
            group.awaiting_aggregate = True
            return
        group.outcome.aggregated_by = AggregatedBy.SERVER
        self.complete_inner_round(group, self.aggregate_on_server(group))

    def complete_inner_round(self, group: GroupState, result: Update | None) -> None:
        """Start the next inner round from the group model, or keep it as the group's result."""
        group.awaiting_aggregate = False
        if result is None:
            group.done = group.outcome.skipped = True
            log(WARNING, "Round %d: group of %s had no usable update and is skipped",
                self.server_round, group.outcome.top)
            return
        if group.inner_round < self.strategy.num_inner_rounds:
            group.inner_round += 1
            group.seed, group.seed_normaliser = result.arrays, result.normaliser
            self.start_group_wave(group)
            return
        group.result, group.done = result, True
        group.outcome.num_examples = result.num_examples
        group.outcome.normaliser = result.normaliser

    # ------------------------------------------------------------------ replies
    def handle(self, sent: Sent, reply: Message | None, timeout_reason: str | None) -> None:
        """Read one reply (or time-out), then react as the message it answers requires."""
        group = self.groups[sent.group]
        update, reason = None, timeout_reason
        if reply is not None and reply.has_error():
            self.stop_if_handler_missing(sent, error_reason(reply))
        elif reply is not None and sent.kind != ReplyKind.AGGREGATE:
            self.record_job(sent, reply)
        if reply is not None:
            limits, claim = self.strategy.limits, self.claim(group, sent)
            try:
                if sent.kind == ReplyKind.OWN and not self.by_server:
                    # train.group replies metrics only: the model stays on the robot until aggregation
                    group.own_claim = metrics_from_reply(reply, limits, claim)
                else:
                    reference = self.global_arrays if sent.kind in (ReplyKind.TOP, ReplyKind.AGGREGATE) else group.seed
                    update = update_from_reply(reply, reference, limits, claim)
            except ValueError as err:
                reason = str(err)
        self._handlers[sent.kind](group, sent, update, reason)

    def record_job(self, sent: Sent, reply: Message) -> None:
        """Add a training reply's job to the round's timeline, when the robot timed it plausibly."""
        metrics = next(iter(reply.content.metric_records.values()), None)
        if metrics is None:
            return
        job = job_or_none(metrics, self.key[sent.node_id], sent.kind.value, sent.sent_at, time.time())
        if job is not None:
            self.outcome.timeline.append(job)

    def claim(self, group: GroupState, sent: Sent) -> TrainClaim:
        """What the reply to ``sent`` must carry (:mod:`strategies.claims`).

        A robot's own training: the epochs it was asked for and the sample count it reported for
        the ranking. A relay's group model: the sample count and normaliser of exactly the updates
        the server forwarded to it (``seed_normaliser + tau_eff``), recomputed here.
        """
        if sent.kind != ReplyKind.AGGREGATE:
            epochs = self.strategy.top_epochs if sent.kind == ReplyKind.TOP else self.strategy.low_epochs
            return TrainClaim(epochs=epochs, num_examples=self.reported[sent.node_id])
        if group.own_claim is None:  # cannot happen: train.aggregate leaves after a usable train.group
            return TrainClaim()
        members = group.member_updates_in_order()
        weights = [group.own_claim[0]] + [u.num_examples for u in members]
        normalisers = [group.own_claim[1]] + [u.normaliser for u in members]
        if sum(weights) == 0:
            return TrainClaim(num_examples=0, source="the sum of the updates it aggregates")
        bound = self.strategy.max_extrapolation if self.strategy.aggregation == "fednova" else None
        return TrainClaim(num_examples=sum(weights), source="the sum of the updates it aggregates",
                          normaliser=group.seed_normaliser + effective_steps(weights, normalisers, bound))

    def stop_if_handler_missing(self, sent: Sent, reason: str) -> None:
        """A ClientApp without the handler a message needs fails the same way every round: stop now."""
        message_type = missing_handler(reason)
        if message_type is None:
            return
        problem = (f"round {self.server_round}: the ClientApp of robot {self.key[sent.node_id]} (node "
                   f"{sent.node_id}) has no {handler_decorator(message_type)} handler")
        if message_type in (TRAIN_TOP, TRAIN_GROUP, TRAIN_AGGREGATE):
            raise ProtocolError(message_type, [sent.node_id], (
                f"{problem}, which relay='client' needs: it must reply {REPLIES[message_type]} (see "
                "strategies.relay). A ClientApp with only plain train and query works with relay='server', "
                "where the server aggregates each group (see docs/strategies.md)"))
        raise ProtocolError(message_type, [sent.node_id], (
            f"{problem}: it must reply {REPLIES.get(message_type, 'as strategies.protocol says')} "
            "(see docs/strategies.md)"))

    def _on_top(self, group: GroupState, sent: Sent, update: Update | None, reason: str | None) -> None:
        """The seed arrived (the group's wave starts from it), or the group trains from the global model."""
        if reason is None:
            assert update is not None
            group.seed, group.seed_normaliser = update.arrays, update.normaliser
        else:
            self.fail(group, sent.node_id, reason)
            group.seed, group.seed_normaliser, group.relay_alive = self.global_arrays, 0.0, False
            group.outcome.aggregated_by = AggregatedBy.SERVER
            log(WARNING, "Round %d: group of %s trains from the global model", self.server_round,
                self.key[sent.node_id])
        self.start_group_wave(group)

    def _on_member(self, group: GroupState, sent: Sent, update: Update | None, reason: str | None) -> None:
        """A low-level robot's update joins the group, or the robot is left out of it."""
        group.member_pending.discard(sent.node_id)
        if reason is None:
            assert update is not None
            group.member_updates[sent.node_id] = update
            group.outcome.updates.append(self.key[sent.node_id])
        else:
            self.fail(group, sent.node_id, reason)
        self.finish_group_if_ready(group)

    def _on_own(self, group: GroupState, sent: Sent, update: Update | None, reason: str | None) -> None:
        """The top-level robot's own e_r epochs are done, or it stops serving as relay."""
        group.own_done = True
        if reason is None:
            group.outcome.updates.append(self.key[sent.node_id])
            group.own_update = update  # None with relay="client": the model stays on the robot
        else:
            self.fail(group, sent.node_id, reason)
            group.relay_alive = False
        self.finish_group_if_ready(group)

    def _on_aggregate(self, group: GroupState, sent: Sent, update: Update | None, reason: str | None) -> None:
        """The relay's group model arrived, or the server aggregates the members without it."""
        if reason is None:
            self.complete_inner_round(group, update)
            return
        self.fail(group, sent.node_id, reason)
        group.relay_alive = False
        robot = self.key[sent.node_id]
        group.outcome.updates = [k for k in group.outcome.updates if k != robot]
        group.outcome.aggregated_by = AggregatedBy.SERVER
        self.complete_inner_round(group, self.aggregate_on_server(group))

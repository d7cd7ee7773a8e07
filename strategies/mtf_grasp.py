"""MTF-Grasp: the multi-tier federated strategy (Zaland, Elmroth, Bhuyan).

Before the first round every robot reports its DDS and sample count (``query``); the strategy
ranks the robots (:mod:`strategies.ranking`), takes the ``j`` most important as top-level robots
and gives every other robot to one of them. Each round then runs, per group and without a global
barrier between the tiers:

1. the top-level robot trains the global model for ``e_t`` epochs (``train.top``) and its result
   becomes the seed of its group;
2. as soon as that reply arrives, the group's low-level robots train ``e_r`` epochs from the seed
   (``train``) while the top-level robot continues ``e_r`` epochs from its own seed without
   downloading it again (``train.group``);
3. the top-level robot aggregates its group, FedAvg or FedNova (``train.aggregate``);
4. the server aggregates the group models weighted by group sample count, FedAvg or FedNova.

Flower has no node-to-node channel, so every relay passes through the SuperLink, routed here. With
``relay="server"`` the strategy aggregates each group itself and needs from a ClientApp only plain
``train`` and ``query`` (see :mod:`strategies.protocol`), so other Flower projects can use it with
their own ClientApps.

FedNova normaliser of a relayed model: a group model is the seed (``a_top`` steps of the top-level
robot from the global model) followed by the group's aggregated update (``tau_eff`` effective steps
from the seed), so its normaliser at the server is ``a_top + tau_eff``: the number of effective
local steps that separate it from the global model.

Faults: a low-level robot that errs, times out or sends an unusable update is left out of its
group's aggregate (weights renormalised over the rest). A top-level robot that fails in step 1 lets
its group train from the global model, aggregated on the server; one that fails in steps 2-3 has
its group aggregated on the server from the members' updates. Rankings are kept for later rounds.
A round with fewer than ``min_updates`` usable updates is retried ``max_round_retries`` times and
then stops the run with :class:`NotEnoughUpdates`. Every wait is bounded.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from logging import INFO, WARNING

from flwr.app import ArrayRecord, ConfigRecord, Message, MetricRecord, RecordDict
from flwr.common import log
from flwr.serverapp import Grid
from flwr.serverapp.strategy import Result, Strategy

from .aggregation import AGGREGATIONS, aggregate_updates
from .metering import array_bytes
from .protocol import (
    AGGREGATION,
    ARRAYS_KEY,
    CONFIG_KEY,
    EPOCHS,
    EVALUATE,
    NORMALISER,
    NUM_EXAMPLES,
    SERVER_ROUND,
    TRAIN,
    TRAIN_AGGREGATE,
    TRAIN_GROUP,
    TRAIN_TOP,
    member_key,
)
from .ranking import GROUPINGS, Ranking, RobotReport, natural_key, rank_robots
from .replies import Update, error_reason, update_from_reply
from .nodes import evaluate_robots, query_robots, send_and_receive, wait_for_nodes

__all__ = ["MTFGrasp", "NotEnoughUpdates", "GroupOutcome", "RoundOutcome", "wait_for_nodes"]

RELAYS = ("client", "server")


class NotEnoughUpdates(RuntimeError):
    """Raised when a round keeps ending with fewer usable updates than required."""


@dataclass
class GroupOutcome:
    """What happened to one group in one round."""

    top: str
    members: list[str]
    aggregated_by: str = "top-level robot"
    updates: list[str] = field(default_factory=list)
    failures: dict[str, str] = field(default_factory=dict)
    num_examples: int = 0
    normaliser: float = 0.0
    skipped: bool = False

    def to_dict(self) -> dict[str, object]:
        """Plain dict for results files."""
        return {
            "top": self.top,
            "members": self.members,
            "aggregated-by": self.aggregated_by,
            "updates": self.updates,
            "failures": self.failures,
            "num-examples": self.num_examples,
            "normaliser": self.normaliser,
            "skipped": self.skipped,
        }


@dataclass
class RoundOutcome:
    """Per-round bookkeeping: groups, failures and bytes."""

    server_round: int
    groups: list[GroupOutcome] = field(default_factory=list)
    logical_bytes: int = 0
    physical_bytes: int = 0
    seconds: float = 0.0
    train_metrics: MetricRecord | None = None
    attempts: int = 1
    failed_attempts: list[dict[str, object]] = field(default_factory=list)  # earlier tries of this round

    @property
    def num_updates(self) -> int:
        """Usable robot updates over all groups."""
        return sum(len(g.updates) for g in self.groups)

    def to_dict(self) -> dict[str, object]:
        """Plain dict for results files."""
        return {
            "round": self.server_round,
            "seconds": self.seconds,
            "attempts": self.attempts,
            "failed-attempts": self.failed_attempts,
            "bytes": {"logical": self.logical_bytes, "physical": self.physical_bytes},
            "groups": [g.to_dict() for g in self.groups],
            "failures": {k: v for g in self.groups for k, v in g.failures.items()},
        }


@dataclass
class _Group:
    """Mutable state of one group during a round."""

    top: int
    members: list[int]
    outcome: GroupOutcome
    seed: ArrayRecord | None = None
    seed_normaliser: float = 0.0  # a_top (plus tau_eff of finished inner rounds)
    relay_alive: bool = True  # the top-level robot still serves as sub-server
    own_update: Update | None = None  # relay="server": the top-level robot's e_r update
    own_done: bool = False
    member_updates: dict[int, Update] = field(default_factory=dict)
    member_pending: set[int] = field(default_factory=set)
    inner_round: int = 1
    awaiting_aggregate: bool = False
    result: Update | None = None
    done: bool = False


@dataclass(frozen=True)
class _Sent:
    kind: str  # "top", "member", "own", "aggregate"
    node_id: int
    group: int
    deadline: float
    logical: bool  # whether the reply travels over one of the paper's tier links


class MTFGrasp(Strategy):
    """Multi-tier federated learning with importance-ranked top-level robots.

    Parameters
    ----------
    num_top : int (default: 2)
        ``j``, the number of top-level robots.
    lambda_dds, lambda_dqs : float (default: 0.5, 0.5)
        Weights of DDS and DQS in the importance score.
    top_epochs : int (default: 5)
        ``e_t``, epochs of a top-level robot on the global model.
    low_epochs : int (default: 15)
        ``e_r``, epochs of every group robot from the seed.
    aggregation : {"fedavg", "fednova"} (default: "fedavg")
        Rule of both tiers: MTF-Grasp-Avg or MTF-Grasp-Nova.
    relay : {"client", "server"} (default: "client")
        Where groups are aggregated: on the top-level robot (its ClientApp implements the relay
        actions) or on the server (any ClientApp with plain ``train`` and ``query``).
    grouping : {"balanced", "attribute"} (default: "balanced")
        How low-level robots are assigned (see :func:`strategies.ranking.assign_groups`).
    group_attribute : str, optional
        Node attribute for ``grouping="attribute"``, reported by robots in a ConfigRecord
        ``attributes`` of their ``query`` reply.
    num_inner_rounds : int (default: 1)
        Inner rounds per global round: the group model seeds the group again.
    min_nodes : int (default: 2)
        Robots that must be connected before ranking (bounded by ``timeout``).
    min_updates : int (default: 1)
        Fewest usable robot updates for a round to count.
    max_round_retries : int (default: 1)
        Retries of a round that fell short of ``min_updates`` before :class:`NotEnoughUpdates`.
    phase_timeout : float, optional
        Seconds each robot has to answer one message; defaults to ``timeout`` of :meth:`start`.
    poll_interval : float (default: 0.2)
        Seconds between pulls of replies.
    key_attribute : str (default: "partition-id")
        Reported value that names a robot stably across runs (ties, logs, results, resume).
    fraction_evaluate : float (default: 0.0)
        Share of robots asked to evaluate the global model after each round (0 = only the
        ``evaluate_fn`` given to :meth:`start`).
    ranking : Ranking, optional
        A ranking from an earlier run (resume); node ids are re-mapped by key.
    """

    def __init__(
        self,
        num_top: int = 2,
        lambda_dds: float = 0.5,
        lambda_dqs: float = 0.5,
        top_epochs: int = 5,
        low_epochs: int = 15,
        aggregation: str = "fedavg",
        relay: str = "client",
        grouping: str = "balanced",
        group_attribute: str | None = None,
        num_inner_rounds: int = 1,
        min_nodes: int = 2,
        min_updates: int = 1,
        max_round_retries: int = 1,
        phase_timeout: float | None = None,
        poll_interval: float = 0.2,
        key_attribute: str = "partition-id",
        fraction_evaluate: float = 0.0,
        ranking: Ranking | None = None,
    ) -> None:
        if aggregation not in AGGREGATIONS:
            raise ValueError(f"aggregation must be one of {AGGREGATIONS}, got {aggregation!r}")
        if relay not in RELAYS:
            raise ValueError(f"relay must be one of {RELAYS}, got {relay!r}")
        if grouping not in GROUPINGS:
            raise ValueError(f"grouping must be one of {GROUPINGS}, got {grouping!r}")
        if top_epochs < 0 or low_epochs < 0:
            raise ValueError("top_epochs and low_epochs must be >= 0")
        if num_inner_rounds < 1:
            raise ValueError(f"num_inner_rounds must be >= 1, got {num_inner_rounds}")
        if not 0.0 <= fraction_evaluate <= 1.0:
            raise ValueError(f"fraction_evaluate must be in [0, 1], got {fraction_evaluate}")
        self.num_top = num_top
        self.lambda_dds = lambda_dds
        self.lambda_dqs = lambda_dqs
        self.top_epochs = top_epochs
        self.low_epochs = low_epochs
        self.aggregation = aggregation
        self.relay = relay
        self.grouping = grouping
        self.group_attribute = group_attribute
        self.num_inner_rounds = num_inner_rounds
        self.min_nodes = min_nodes
        self.min_updates = min_updates
        self.max_round_retries = max_round_retries
        self.phase_timeout = phase_timeout
        self.poll_interval = poll_interval
        self.key_attribute = key_attribute
        self.fraction_evaluate = fraction_evaluate
        self.ranking = ranking
        self.history: list[RoundOutcome] = []
        self._current_arrays: ArrayRecord | None = None
        self._ranked = False  # whether this run's robots were ranked (or a restored ranking re-mapped)

    # ------------------------------------------------------------------ summary
    def summary(self) -> None:
        """Log summary configuration of the strategy."""
        log(INFO, "\t├──> Tiers: %d top-level robots, e_t=%d, e_r=%d, %d inner round(s)",
            self.num_top, self.top_epochs, self.low_epochs, self.num_inner_rounds)
        log(INFO, "\t├──> Importance: %.2f·DDS + %.2f·DQS, grouping '%s'",
            self.lambda_dds, self.lambda_dqs, self.grouping)
        log(INFO, "\t└──> Aggregation: %s at both tiers, groups aggregated on the %s",
            self.aggregation, "top-level robot" if self.relay == "client" else "server")

    # ------------------------------------------------------------------ ranking
    def rank(self, grid: Grid, timeout: float, config: ConfigRecord | None = None) -> Ranking:
        """Ask every connected robot for its scores, then :meth:`rank_reports`.

        Robots that do not answer within ``timeout`` are left out.
        """
        node_ids = wait_for_nodes(grid, self.min_nodes, timeout)
        return self.rank_reports(query_robots(grid, node_ids, timeout, config, self.key_attribute,
                                              self.poll_interval))

    def rank_reports(self, reports: Sequence[RobotReport]) -> Ranking:
        """Rank robots from their reports (or re-map a restored ranking onto today's node ids).

        Fewer than ``min_nodes`` or ``num_top`` reports is an error.
        """
        if len(reports) < max(self.min_nodes, self.num_top):
            raise NotEnoughUpdates(
                f"only {len(reports)} robots answered the ranking query; need at least "
                f"{max(self.min_nodes, self.num_top)} (min-nodes, num-top={self.num_top})"
            )
        if self.ranking is not None:
            self.ranking = _remap_ranking(self.ranking, reports)
        else:
            self.ranking = rank_robots(reports, self.num_top, self.lambda_dds, self.lambda_dqs,
                                       self.grouping, self.group_attribute)
        self._ranked = True
        self.log_ranking(self.ranking)
        return self.ranking

    def log_ranking(self, ranking: Ranking) -> None:
        """Log the ranking table."""
        log(INFO, "%-8s %8s %7s %7s %7s %5s %-8s", "robot", "samples", "DDS", "DQS", "IS", "tier", "group")
        key_of = {r.node_id: r.key for r in ranking.robots}
        for row in ranking.to_rows():
            log(INFO, "%-8s %8d %7.3f %7.3f %7.3f %5s %-8s", row["key"], row["num-examples"], row["dds"],
                row["dqs"], row["importance"], row["tier"], key_of[int(row["group"])])

    # ------------------------------------------------------------------ training
    def _train_message(self, node_id: int, arrays: ArrayRecord | None, config: ConfigRecord,
                       server_round: int, epochs: int, message_type: str) -> Message:
        cfg = ConfigRecord(dict(config))
        cfg[SERVER_ROUND] = server_round
        cfg[EPOCHS] = epochs
        cfg[AGGREGATION] = self.aggregation
        content = RecordDict({CONFIG_KEY: cfg})
        if arrays is not None:
            content[ARRAYS_KEY] = arrays
        return Message(content, dst_node_id=node_id, message_type=message_type,
                       group_id=str(server_round))

    def configure_train(
        self, server_round: int, arrays: ArrayRecord, config: ConfigRecord, grid: Grid
    ) -> Iterable[Message]:
        """The first wave of a round: the global model to every top-level robot."""
        if self.ranking is None:
            raise RuntimeError("configure_train needs a ranking: call rank() first")
        self._current_arrays = arrays
        message_type = TRAIN_TOP if self.relay == "client" else TRAIN
        return [
            self._train_message(r.node_id, arrays, config, server_round, self.top_epochs, message_type)
            for r in self.ranking.top_level
        ]

    def configure_group(
        self, server_round: int, group: _Group, config: ConfigRecord
    ) -> list[tuple[Message, str]]:
        """The second wave for one group: the seed to its members, ``continue`` to its top robot."""
        assert group.seed is not None
        messages = [
            (self._train_message(m, group.seed, config, server_round, self.low_epochs, TRAIN), "member")
            for m in group.members
        ]
        if group.relay_alive:
            if self.relay == "client":
                own = self._train_message(group.top, None, config, server_round, self.low_epochs, TRAIN_GROUP)
            else:
                own = self._train_message(group.top, group.seed, config, server_round, self.low_epochs, TRAIN)
            messages.append((own, "own"))
        return messages

    def configure_aggregate(self, server_round: int, group: _Group, config: ConfigRecord) -> Message:
        """The relay's last wave: the members' updates to the top-level robot."""
        cfg = ConfigRecord(dict(config))
        cfg[SERVER_ROUND] = server_round
        cfg[AGGREGATION] = self.aggregation
        content = RecordDict({CONFIG_KEY: cfg})
        for index, update in enumerate(_member_updates(group)):
            content[member_key(index)] = update.arrays
            metrics = MetricRecord({NUM_EXAMPLES: update.num_examples, NORMALISER: update.normaliser})
            content[member_key(index) + "-metrics"] = metrics
        return Message(content, dst_node_id=group.top, message_type=TRAIN_AGGREGATE,
                       group_id=str(server_round))

    def aggregate_group(self, group: _Group) -> Update | None:
        """Aggregate a group on the server (relay="server", or when its top-level robot failed)."""
        assert group.seed is not None
        updates = _member_updates(group)
        if group.own_update is not None:
            updates.insert(0, group.own_update)
        if not updates or sum(u.num_examples for u in updates) == 0:
            return None
        arrays, tau_eff = aggregate_updates(
            group.seed,
            [u.arrays for u in updates],
            [u.num_examples for u in updates],
            [u.normaliser for u in updates],
            self.aggregation,
        )
        return Update(group.top, arrays, sum(u.num_examples for u in updates),
                      group.seed_normaliser + tau_eff, MetricRecord())

    def aggregate_groups(
        self, server_round: int, results: Sequence[Update]
    ) -> tuple[ArrayRecord | None, MetricRecord | None]:
        """The outer tier: group models weighted by group sample count (FedAvg or FedNova)."""
        assert self._current_arrays is not None
        results = [r for r in results if r.num_examples > 0]
        if not results:
            return None, None
        arrays, tau_eff = aggregate_updates(
            self._current_arrays,
            [r.arrays for r in results],
            [r.num_examples for r in results],
            [r.normaliser for r in results],
            self.aggregation,
        )
        metrics = MetricRecord({"num-groups": len(results), "tau-eff": tau_eff,
                                NUM_EXAMPLES: sum(r.num_examples for r in results)})
        return arrays, metrics

    def aggregate_train(
        self, server_round: int, replies: Iterable[Message]
    ) -> tuple[ArrayRecord | None, MetricRecord | None]:
        """Aggregate ``train.aggregate`` replies (group models) into the new global model."""
        results = []
        for reply in replies:
            try:
                results.append(update_from_reply(reply, self._current_arrays))
            except ValueError as err:
                log(WARNING, "Group model of node %d rejected: %s", reply.metadata.src_node_id, err)
        return self.aggregate_groups(server_round, results)

    def run_round(
        self, grid: Grid, server_round: int, arrays: ArrayRecord, config: ConfigRecord, timeout: float
    ) -> tuple[ArrayRecord | None, RoundOutcome]:
        """Run one global round of both tiers, pipelined per group; return the new global model."""
        run = _RoundRun(self, grid, server_round, arrays, config, self.phase_timeout or timeout)
        results = run.run()
        new_arrays, run.outcome.train_metrics = self.aggregate_groups(server_round, results)
        run.outcome.seconds = time.monotonic() - run.started
        return new_arrays, run.outcome

    def _key(self, node_id: int) -> str:
        assert self.ranking is not None
        return self.ranking.robot(node_id).key

    # ------------------------------------------------------------------ evaluation
    def configure_evaluate(
        self, server_round: int, arrays: ArrayRecord, config: ConfigRecord, grid: Grid
    ) -> Iterable[Message]:
        """Ask a ``fraction_evaluate`` share of the ranked robots to evaluate ``arrays``."""
        if self.fraction_evaluate == 0.0 or self.ranking is None:
            return []
        robots = sorted(self.ranking.robots, key=lambda r: r.rank)
        count = max(1, int(round(len(robots) * self.fraction_evaluate)))
        cfg = ConfigRecord(dict(config))
        cfg[SERVER_ROUND] = server_round
        return [
            Message(RecordDict({ARRAYS_KEY: arrays, CONFIG_KEY: cfg}), dst_node_id=r.node_id,
                    message_type=EVALUATE, group_id=str(server_round))
            for r in robots[:count]
        ]

    def aggregate_evaluate(self, server_round: int, replies: Iterable[Message]) -> MetricRecord | None:
        """Weighted mean (by ``num-examples``) of the robots' evaluation metrics."""
        records = []
        for reply in replies:
            if reply.has_error():
                log(WARNING, "Evaluation failed on node %d: %s", reply.metadata.src_node_id, error_reason(reply))
                continue
            metrics = next(iter(reply.content.metric_records.values()), None)
            if metrics is not None and NUM_EXAMPLES in metrics:
                records.append(metrics)
        total = sum(float(m[NUM_EXAMPLES]) for m in records)
        if not records or total == 0:
            return None
        out = MetricRecord()
        for k in records[0]:
            if k != NUM_EXAMPLES and all(isinstance(m.get(k), int | float) for m in records):
                out[k] = sum(float(m[k]) * float(m[NUM_EXAMPLES]) for m in records) / total
        out[NUM_EXAMPLES] = int(total)
        return out

    def evaluate_robots(
        self, grid: Grid, timeout: float, config: ConfigRecord | None = None,
        arrays: ArrayRecord | None = None,
    ) -> dict[str, MetricRecord | str]:
        """Ask every ranked robot to evaluate ``arrays`` (or its own last local model)."""
        assert self.ranking is not None
        return evaluate_robots(grid, {r.node_id: r.key for r in self.ranking.robots}, timeout,
                               config, arrays, self.poll_interval)

    # ------------------------------------------------------------------ the run
    def start(
        self,
        grid: Grid,
        initial_arrays: ArrayRecord,
        num_rounds: int = 3,
        timeout: float = 3600,
        train_config: ConfigRecord | None = None,
        evaluate_config: ConfigRecord | None = None,
        evaluate_fn: Callable[[int, ArrayRecord], MetricRecord | None] | None = None,
        *,
        first_round: int = 1,
        on_round_end: Callable[[int, ArrayRecord, RoundOutcome, MetricRecord | None], None] | None = None,
    ) -> Result:
        """Rank the robots (unless :meth:`rank` already ran), then run rounds ``first_round ..
        num_rounds`` of both tiers.

        Parameters are those of :meth:`flwr.serverapp.strategy.Strategy.start`, plus
        ``first_round`` (resume) and ``on_round_end(round, arrays, outcome, evaluation)``, called
        after every round so the caller can save results and checkpoints as they happen.
        """
        log(INFO, "Starting %s strategy:", self.__class__.__name__)
        self.summary()
        train_config = ConfigRecord() if train_config is None else train_config
        evaluate_config = ConfigRecord() if evaluate_config is None else evaluate_config
        result = Result(arrays=initial_arrays)
        if not self._ranked:
            self.rank(grid, timeout)
        if evaluate_fn and first_round == 1:
            res = evaluate_fn(0, initial_arrays)
            log(INFO, "Initial global evaluation results: %s", res)
            if res is not None:
                result.evaluate_metrics_serverapp[0] = res
        arrays = initial_arrays
        for server_round in range(first_round, num_rounds + 1):
            log(INFO, "")
            log(INFO, "[ROUND %s/%s]", server_round, num_rounds)
            failed_attempts: list[dict[str, object]] = []
            for attempt in range(1, self.max_round_retries + 2):
                new_arrays, outcome = self.run_round(grid, server_round, arrays, train_config, timeout)
                outcome.attempts, outcome.failed_attempts = attempt, failed_attempts
                if new_arrays is not None and outcome.num_updates >= self.min_updates:
                    break
                log(WARNING, "Round %d attempt %d: %d usable updates (minimum %d)", server_round,
                    attempt, outcome.num_updates, self.min_updates)
                failed_attempts = [*failed_attempts, {"updates": outcome.num_updates,
                                                      "failures": outcome.to_dict()["failures"]}]
            else:
                raise NotEnoughUpdates(
                    f"round {server_round}: fewer than min-updates={self.min_updates} usable updates "
                    f"after {self.max_round_retries + 1} attempts; failures: {outcome.to_dict()['failures']}"
                )
            assert new_arrays is not None
            arrays = result.arrays = new_arrays
            if outcome.train_metrics is not None:
                result.train_metrics_clientapp[server_round] = outcome.train_metrics
            self.history.append(outcome)
            evaluate_replies = send_and_receive(
                grid, list(self.configure_evaluate(server_round, arrays, evaluate_config, grid)),
                timeout, self.poll_interval)
            federated = self.aggregate_evaluate(server_round, evaluate_replies)
            if federated is not None:
                result.evaluate_metrics_clientapp[server_round] = federated
            central = None
            if evaluate_fn:
                central = evaluate_fn(server_round, arrays)
                if central is not None:
                    result.evaluate_metrics_serverapp[server_round] = central
            log(INFO, "Round %d: %d updates, %.1fs, logical %.2f MB, physical %.2f MB", server_round,
                outcome.num_updates, outcome.seconds, outcome.logical_bytes / 2**20,
                outcome.physical_bytes / 2**20)
            if on_round_end is not None:
                on_round_end(server_round, arrays, outcome, central or federated)
        return result


class _RoundRun:
    """One round's message flow: push a wave as soon as what it needs has arrived.

    Every sent message has a deadline; a reply past it counts as a failure and is ignored.
    """

    def __init__(self, strategy: MTFGrasp, grid: Grid, server_round: int, arrays: ArrayRecord,
                 config: ConfigRecord, phase_timeout: float) -> None:
        assert strategy.ranking is not None
        self.strategy, self.grid, self.server_round = strategy, grid, server_round
        self.global_arrays, self.config, self.phase_timeout = arrays, config, phase_timeout
        self.key = {r.node_id: r.key for r in strategy.ranking.robots}
        self.outcome = RoundOutcome(server_round)
        self.started = time.monotonic()
        self.pending: dict[str, _Sent] = {}
        by_server = strategy.relay == "server"
        # Members in key order (not the order robots answered the query): aggregates then sum in
        # the same order in every run, resumed runs included.
        members = {t.node_id: sorted(strategy.ranking.members(t.node_id), key=lambda r: natural_key(r.key))
                   for t in strategy.ranking.top_level}
        self.groups = {
            t.node_id: _Group(
                top=t.node_id,
                members=[m.node_id for m in members[t.node_id]],
                outcome=GroupOutcome(
                    top=t.key,
                    members=[m.key for m in members[t.node_id]],
                    aggregated_by="server" if by_server else "top-level robot",
                ),
            )
            for t in strategy.ranking.top_level
        }

    def run(self) -> list[Update]:
        """Drive the round to its end; return the group models."""
        strategy = self.strategy
        for message in strategy.configure_train(self.server_round, self.global_arrays, self.config, self.grid):
            self.push([(message, "top")], message.metadata.dst_node_id, logical=True)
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
                self.outcome.physical_bytes += size
                if sent.logical:
                    self.outcome.logical_bytes += size
                self.handle(sent, reply, None)
            if self.pending and not replies:
                time.sleep(strategy.poll_interval)
        for g in self.groups.values():
            g.outcome.updates = sorted(set(g.outcome.updates), key=natural_key)
        self.outcome.groups = [g.outcome for g in self.groups.values()]
        return [g.result for g in self.groups.values() if g.result is not None]

    def push(self, items: list[tuple[Message, str]], group: int, logical: bool) -> None:
        """Send messages of one kind; count their bytes; remember what each reply will answer."""
        if not items:
            return
        for message, _ in items:
            size = array_bytes(message.content)
            self.outcome.physical_bytes += size
            if logical:
                self.outcome.logical_bytes += size
        ids = list(self.grid.push_messages([m for m, _ in items]))
        deadline = time.monotonic() + self.phase_timeout
        last_inner = self.groups[group].inner_round >= self.strategy.num_inner_rounds
        for msg_id, (message, kind) in zip(ids, items, strict=True):
            # Replies on the paper's tier links: member -> top, and group model -> server once per
            # round. With relay="server" the top-level robot's own update stands for that upload.
            reply_logical = kind == "member" or (last_inner and (
                kind == "aggregate" or (kind == "own" and self.strategy.relay == "server")))
            self.pending[msg_id] = _Sent(kind, message.metadata.dst_node_id, group, deadline, reply_logical)

    def fail(self, group: _Group, node_id: int, reason: str) -> None:
        """Record and log a robot's failure in this round."""
        group.outcome.failures[self.key[node_id]] = reason
        log(WARNING, "Round %d: robot %s failed: %s", self.server_round, self.key[node_id], reason)

    def start_group_wave(self, group: _Group) -> None:
        """Send the seed to the group's members and ``continue`` to its top-level robot."""
        items = self.strategy.configure_group(self.server_round, group, self.config)
        group.member_pending = set(group.members)
        group.member_updates = {}
        group.own_done = not group.relay_alive
        group.own_update = None
        self.push([i for i in items if i[1] == "member"], group.top, logical=True)
        self.push([i for i in items if i[1] == "own"], group.top, logical=False)
        self.finish_group_if_ready(group)  # nothing sent: a group of one robot that failed

    def finish_group_if_ready(self, group: _Group) -> None:
        """Once every member and the top-level robot answered, aggregate the group."""
        if group.done or group.awaiting_aggregate or group.member_pending or not group.own_done:
            return
        if self.strategy.relay == "client" and group.relay_alive:
            message = self.strategy.configure_aggregate(self.server_round, group, self.config)
            self.push([(message, "aggregate")], group.top, logical=False)
            group.awaiting_aggregate = True
            return
        group.outcome.aggregated_by = "server"
        self.complete_inner_round(group, self.strategy.aggregate_group(group))

    def complete_inner_round(self, group: _Group, result: Update | None) -> None:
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

    def handle(self, sent: _Sent, reply: Message | None, timeout_reason: str | None) -> None:
        """React to one reply (or time-out) according to the message it answers."""
        group = self.groups[sent.group]
        reference = self.global_arrays if sent.kind in ("top", "aggregate") else group.seed
        update, reason = None, timeout_reason
        if reply is not None:
            if sent.kind == "own" and self.strategy.relay == "client":
                reason = f"error reply: {error_reason(reply)}" if reply.has_error() else None
            else:
                try:
                    update = update_from_reply(reply, reference)
                except ValueError as err:
                    reason = str(err)
        robot = self.key[sent.node_id]
        if sent.kind == "top":
            if reason is None:
                assert update is not None
                group.seed, group.seed_normaliser = update.arrays, update.normaliser
            else:
                self.fail(group, sent.node_id, reason)
                group.seed, group.seed_normaliser, group.relay_alive = self.global_arrays, 0.0, False
                group.outcome.aggregated_by = "server"
                log(WARNING, "Round %d: group of %s trains from the global model", self.server_round, robot)
            self.start_group_wave(group)
        elif sent.kind == "member":
            group.member_pending.discard(sent.node_id)
            if reason is None:
                assert update is not None
                group.member_updates[sent.node_id] = update
                group.outcome.updates.append(robot)
            else:
                self.fail(group, sent.node_id, reason)
            self.finish_group_if_ready(group)
        elif sent.kind == "own":
            group.own_done = True
            if reason is None:
                group.outcome.updates.append(robot)
                group.own_update = update  # None with relay="client": the model stays on the robot
            else:
                self.fail(group, sent.node_id, reason)
                group.relay_alive = False
            self.finish_group_if_ready(group)
        elif sent.kind == "aggregate":
            if reason is None:
                self.complete_inner_round(group, update)
            else:
                self.fail(group, sent.node_id, reason)
                group.relay_alive = False
                group.outcome.updates = [k for k in group.outcome.updates if k != robot]
                group.outcome.aggregated_by = "server"
                self.complete_inner_round(group, self.strategy.aggregate_group(group))


def _member_updates(group: _Group) -> list[Update]:
    """The members' updates in the group's (key) order, not arrival order: the floating-point sums
    of an aggregate then never depend on which robot answered first (reproducible runs)."""
    return [group.member_updates[m] for m in group.members if m in group.member_updates]



def _remap_ranking(ranking: Ranking, reports: Sequence[RobotReport]) -> Ranking:
    """Give a restored ranking the node ids that the same robots (by key) have now."""
    node_of = {r.key: r.node_id for r in reports}
    missing = [r.key for r in ranking.robots if r.key not in node_of]
    if missing:
        raise NotEnoughUpdates(f"robots {missing} of the restored ranking did not answer")
    old_key = {r.node_id: r.key for r in ranking.robots}
    rows = []
    for row in ranking.to_rows():
        row = dict(row)
        row["node-id"] = node_of[str(row["key"])]
        row["group"] = node_of[old_key[int(row["group"])]]
        rows.append(row)
    return Ranking.from_rows(rows)

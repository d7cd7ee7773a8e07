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
A round with fewer than ``min_updates`` usable updates, or one in which every top-level (or every
low-level) robot failed, is retried ``max_round_retries`` times and then stops the run with
:class:`~strategies.errors.NotEnoughUpdates`. Every wait is bounded, and what cannot succeed stops
at once: a ClientApp without a handler the run needs (``query``; ``train.top``, ``train.group``
and ``train.aggregate`` with ``relay="client"``) raises :class:`~strategies.errors.ProtocolError`
saying what the handler must reply.

Hostile robots: every number a robot reports is checked before it is trusted (``limits``, see
:mod:`strategies.claims`): a robot whose ranking report is implausible is left out of the ranking
(:attr:`MTFGrasp.excluded`), one whose training reply is (a sample count other than its ranking
report, steps or a normaliser its epochs cannot give, a model whose declared size is not the
global model's, NaN or huge weights) is that round's failure like any other. A new global model
that is not finite (or beyond ``limits.max_abs_weight``) is refused: the round is retried, and
then the previous global model is kept and the round records why (``model-refused``). With
``robust`` a poisoned model that passes every check is bounded too, at both tiers.

This module holds the strategy; the round engine that drives the messages of one round is in
:mod:`strategies._rounds` and the per-round records are in :mod:`strategies.outcomes`.
"""

from __future__ import annotations

import io
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import replace
from enum import StrEnum
from logging import INFO, WARNING

from flwr.app import ArrayRecord, ConfigRecord, Message, MetricRecord, RecordDict
from flwr.common import log
from flwr.serverapp import Grid
from flwr.serverapp.strategy import Result, Strategy
from flwr.serverapp.strategy.strategy_utils import aggregate_metricrecords, log_strategy_start_info

from ._checks import check_choice, check_integer, check_real
from ._rounds import RoundRun, train_message
from .aggregation import (
    AGGREGATIONS,
    DEFAULT_TRIM_FRACTION,
    ROBUST_RULES,
    aggregate_updates,
    check_max_extrapolation,
    model_problem,
)
from .claims import ReplyLimits, check_evaluation_metrics
from .errors import NotEnoughUpdates, ProtocolError
from .nodes import evaluate_robots, query_robots, screen_reports, send_and_receive, wait_for_nodes
from .outcomes import RoundOutcome
from .protocol import (
    ARRAYS_KEY,
    CONFIG_KEY,
    EVALUATE,
    NUM_EXAMPLES,
    REPLIES,
    SERVER_ROUND,
    TRAIN,
    TRAIN_TOP,
    handler_decorator,
)
from .ranking import GROUPINGS, Grouping, Ranking, RobotReport, natural_key, rank_robots
from .replies import Update, error_reason, missing_handler, update_from_reply

__all__ = ["MTFGrasp", "Relay", "RELAYS"]


class Relay(StrEnum):
    """Where a group's models are aggregated."""

    CLIENT = "client"  # on the top-level robot (its ClientApp implements the relay actions)
    SERVER = "server"  # on the server (any ClientApp with plain train and query)


RELAYS = tuple(r.value for r in Relay)

EvaluateFn = Callable[[int, ArrayRecord], MetricRecord | None]
RoundEndFn = Callable[[int, ArrayRecord, RoundOutcome, MetricRecord | None], None]
MetricsAggregation = Callable[[list[RecordDict], str], MetricRecord]


class MTFGrasp(Strategy):
    """Multi-tier federated learning with importance-ranked top-level robots.

    Parameters
    ----------
    num_top : int (default: 2)
        ``j``, the number of top-level robots: ``1 <= num_top <= min_nodes``.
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
        Robots that must be connected before ranking, at least ``num_top``. The wait is bounded
        by ``timeout`` of :meth:`start` and by ``join_patience``; the robots connected when it ends
        are ranked, and robots that connect later take no part in the run.
    min_updates : int (default: 1)
        Fewest usable robot updates for a round to count.
    max_round_retries : int (default: 1)
        Retries of a round that fell short of ``min_updates`` before :class:`NotEnoughUpdates`.
    phase_timeout : float, optional
        Seconds each robot has to answer one message; defaults to ``timeout`` of :meth:`start`.
    join_patience : float or None (default: 30.0)
        The wait for ``min_nodes`` stops early once no new robot connected for this many seconds
        (a simulation has all its nodes from the start); None waits the whole ``timeout``.
    poll_interval : float (default: 0.2)
        Seconds between pulls of replies.
    key_attribute : str (default: "partition-id")
        Reported value that names a robot stably across runs (ties, logs, results, resume).
    fraction_evaluate : float (default: 0.0)
        Share of robots asked to evaluate the global model after each round (0 = only the
        ``evaluate_fn`` given to :meth:`start`).
    ranking : Ranking, optional
        A ranking from an earlier run (resume); node ids are re-mapped by key.
    evaluate_metrics_aggr_fn : callable, optional
        ``(list[RecordDict], weighting key) -> MetricRecord`` for the robots' evaluation replies,
        as in Flower's FedAvg; defaults to Flower's ``aggregate_metricrecords`` (the mean
        weighted by ``num-examples``).
    limits : ReplyLimits, optional
        The bounds every number a robot reports is held to (:class:`strategies.claims.ReplyLimits`:
        ``num_classes``, ``max_num_examples``, ``batch_size``, ``momentum``, ``max_abs_weight``);
        defaults to ``ReplyLimits()``. Give the number of classes, the batch size and the
        momentum where every robot shares them: the checks are then exact.
    robust : {None, "clip", "trimmed-mean", "median"} (default: None)
        Robust aggregation at both tiers (see :mod:`strategies.aggregation`): norm-bounded updates
        (Sun et al. 2019), coordinate-wise trimmed mean or median (Yin et al., ICML 2018). With
        ``relay="client"`` the top-level robots aggregate their groups by it too (the
        ``train.aggregate`` config says so). None is the paper's plain weighted rule.
    clip_norm : float, optional
        ``robust="clip"``'s L2 bound of an update; None takes the median of the update norms of
        each aggregation.
    trim_fraction : float (default: 0.2)
        ``robust="trimmed-mean"``'s share of values dropped at each end, in ``[0, 0.5)``.
    max_extrapolation : float, optional
        With ``aggregation="fednova"``, ``K >= 1`` bounds FedNova's step at both tiers: ``tau_eff``
        is lowered so that the weights of the updates sum to at most ``K``
        (:func:`strategies.aggregation.effective_steps`; the relays are told in the
        ``train.aggregate`` config). None (the default) is the FedNova paper's step. No effect
        with FedAvg, whose weights always sum to 1.
    """

    def __init__(
        self,
        *,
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
        join_patience: float | None = 30.0,
        poll_interval: float = 0.2,
        key_attribute: str = "partition-id",
        fraction_evaluate: float = 0.0,
        ranking: Ranking | None = None,
        evaluate_metrics_aggr_fn: MetricsAggregation | None = None,
        limits: ReplyLimits | None = None,
        robust: str | None = None,
        clip_norm: float | None = None,
        trim_fraction: float = DEFAULT_TRIM_FRACTION,
        max_extrapolation: float | None = None,
    ) -> None:
        owner = type(self).__name__
        self.num_top = check_integer(owner, "num_top", num_top, 1)
        self.min_nodes = check_integer(owner, "min_nodes", min_nodes, 1)
        if self.num_top > self.min_nodes:
            raise ValueError(
                f"{owner}: num_top ({num_top}) must be at most min_nodes ({min_nodes}): ranking starts once "
                f"min_nodes robots are connected and takes num_top of them as top-level robots, so two tiers "
                f"need num_top < min_nodes"
            )
        if self.num_top == self.min_nodes:
            log(WARNING, "%s: num_top == min_nodes (%d): with only that many robots every robot is its own "
                "group and there is no low tier", owner, min_nodes)
        self.lambda_dds = check_real(owner, "lambda_dds", lambda_dds, minimum=0.0)
        self.lambda_dqs = check_real(owner, "lambda_dqs", lambda_dqs, minimum=0.0)
        if self.lambda_dds + self.lambda_dqs == 0:
            raise ValueError(f"{owner}: lambda_dds and lambda_dqs must not both be 0")
        self.top_epochs = check_integer(owner, "top_epochs", top_epochs, 0)
        self.low_epochs = check_integer(owner, "low_epochs", low_epochs, 0)
        self.aggregation = check_choice(owner, "aggregation", aggregation, AGGREGATIONS)
        self.relay = Relay(check_choice(owner, "relay", relay, RELAYS))
        self.grouping = check_choice(owner, "grouping", grouping, GROUPINGS)
        if grouping == Grouping.ATTRIBUTE and not (isinstance(group_attribute, str) and group_attribute):
            raise ValueError(f"{owner}: grouping='attribute' needs group_attribute, the node attribute to "
                             f"group by (e.g. 'location'), got {group_attribute!r}")
        self.group_attribute = group_attribute
        self.num_inner_rounds = check_integer(owner, "num_inner_rounds", num_inner_rounds, 1)
        self.min_updates = check_integer(owner, "min_updates", min_updates, 1)
        self.max_round_retries = check_integer(owner, "max_round_retries", max_round_retries, 0)
        self.phase_timeout = (None if phase_timeout is None
                              else check_real(owner, "phase_timeout", phase_timeout, positive=True))
        self.join_patience = (None if join_patience is None
                              else check_real(owner, "join_patience", join_patience, positive=True))
        self.poll_interval = check_real(owner, "poll_interval", poll_interval, positive=True)
        if not isinstance(key_attribute, str) or not key_attribute:
            raise ValueError(f"{owner}: key_attribute must be a non-empty string, got {key_attribute!r}")
        self.key_attribute = key_attribute
        self.fraction_evaluate = check_real(owner, "fraction_evaluate", fraction_evaluate, 0.0, 1.0)
        if ranking is not None and not isinstance(ranking, Ranking):
            raise TypeError(f"{owner}: ranking must be a strategies.ranking.Ranking (e.g. Ranking.from_rows(rows)), "
                            f"got {type(ranking).__name__}")
        self.ranking = ranking
        if evaluate_metrics_aggr_fn is not None and not callable(evaluate_metrics_aggr_fn):
            raise TypeError(f"{owner}: evaluate_metrics_aggr_fn must be callable, got {evaluate_metrics_aggr_fn!r}")
        self.evaluate_metrics_aggr_fn = evaluate_metrics_aggr_fn or aggregate_metricrecords
        if limits is not None and not isinstance(limits, ReplyLimits):
            raise TypeError(f"{owner}: limits must be a strategies.claims.ReplyLimits, got {type(limits).__name__}")
        self.limits = limits or ReplyLimits()
        self.robust = None if robust is None else check_choice(owner, "robust", robust, ROBUST_RULES)
        self.clip_norm = None if clip_norm is None else check_real(owner, "clip_norm", clip_norm, positive=True)
        self.trim_fraction = check_real(owner, "trim_fraction", trim_fraction, 0.0)
        if not self.trim_fraction < 0.5:
            raise ValueError(f"{owner}: trim_fraction must be < 0.5, got {trim_fraction}")
        try:
            self.max_extrapolation = None if max_extrapolation is None else check_max_extrapolation(max_extrapolation)
        except ValueError as error:
            raise ValueError(f"{owner}: {error}") from None
        self.excluded: dict[str, str] = {}  # robot -> why it was left out of the ranking
        self.history: list[RoundOutcome] = []
        self._current_arrays: ArrayRecord | None = None
        self._begun: RoundRun | None = None  # a round whose first wave begin_round sent
        self._ranked = False  # whether this run's robots were ranked (or a restored ranking re-mapped)

    # ------------------------------------------------------------------ summary
    def summary(self) -> None:
        """Log summary configuration of the strategy."""
        log(INFO, "\t├──> Tiers: %d top-level robots, e_t=%d, e_r=%d, %d inner round(s)",
            self.num_top, self.top_epochs, self.low_epochs, self.num_inner_rounds)
        log(INFO, "\t├──> Importance: %.2f·DDS + %.2f·DQS, grouping '%s'",
            self.lambda_dds, self.lambda_dqs, self.grouping)
        log(INFO, "\t└──> Aggregation: %s%s%s at both tiers, groups aggregated on the %s", self.aggregation,
            "" if self.robust is None else f" ({self.robust})",
            "" if self.max_extrapolation is None or self.aggregation != "fednova"
            else f" (step bounded: updates weigh at most {self.max_extrapolation:g}x)",
            "top-level robot" if self.relay == Relay.CLIENT else "server")

    # ------------------------------------------------------------------ ranking
    def rank(self, grid: Grid, timeout: float, config: ConfigRecord | None = None) -> Ranking:
        """Ask every connected robot for its scores, then :meth:`rank_reports`.

        Robots that do not answer within ``timeout`` are left out; a ClientApp without a
        ``query`` handler (or whose reply lacks ``num-examples``/``dds``) stops the run at once
        with a :class:`~strategies.errors.ProtocolError`.
        """
        node_ids = wait_for_nodes(grid, self.min_nodes, timeout, patience=self.join_patience)
        failures: dict[int, str] = {}
        reports = query_robots(grid, node_ids, timeout, config, self.key_attribute, self.poll_interval,
                               failures, strict=True, limits=self.limits)
        if len(reports) < self.min_nodes:
            reasons = "; ".join(f"node {n}: {why}" for n, why in sorted(failures.items()))
            raise NotEnoughUpdates(f"only {len(reports)} of {len(node_ids)} robots answered the ranking query, "
                                   f"min_nodes={self.min_nodes}: {reasons}")
        return self.rank_reports(reports)

    def rank_reports(self, reports: Sequence[RobotReport]) -> Ranking:
        """Rank robots from their reports (or re-map a restored ranking onto today's node ids).

        Reports whose numbers break ``limits`` are left out and recorded in :attr:`excluded` (robot
        -> why), with those a :class:`~strategies.nodes.Reports` of :func:`query_robots` already
        left out. Fewer than ``min_nodes`` reports left is an error.
        """
        reports, refused = screen_reports(reports, self.limits)
        self.excluded = {**getattr(reports, "left_out", {}), **refused}
        if len(reports) < self.min_nodes:
            excluded = f" ({len(self.excluded)} left out: {self.excluded})" if self.excluded else ""
            raise NotEnoughUpdates(
                f"only {len(reports)} robots answered the ranking query{excluded}; need at least "
                f"min_nodes={self.min_nodes}"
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
    def configure_train(
        self, server_round: int, arrays: ArrayRecord, config: ConfigRecord, grid: Grid
    ) -> Iterable[Message]:
        """The first wave of a round: the global model to every top-level robot."""
        if self.ranking is None:
            raise RuntimeError("configure_train needs a ranking: call rank() first")
        self._current_arrays = arrays
        message_type = TRAIN_TOP if self.relay == Relay.CLIENT else TRAIN
        return [
            train_message(r.node_id, arrays, config, server_round, self.top_epochs, message_type,
                          self.aggregation)
            for r in self.ranking.top_level
        ]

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
            self.robust,
            self.clip_norm,
            self.trim_fraction,
            self.max_extrapolation,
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
                results.append(update_from_reply(reply, self._current_arrays, self.limits))
            except ValueError as err:
                log(WARNING, "Group model of node %d rejected: %s", reply.metadata.src_node_id, err)
        return self.aggregate_groups(server_round, results)

    def begin_round(self, grid: Grid, server_round: int, arrays: ArrayRecord, config: ConfigRecord,
                    timeout: float) -> None:
        """Send round ``server_round``'s first wave now; :meth:`run_round` continues it.

        :meth:`start` calls it as soon as a round's new global model is final, before it evaluates
        that model: the top-level robots then train the next round while the server evaluates, so
        no worker idles through the evaluation. The messages and the models are those of a round
        begun later; the round's ``seconds`` count from this first wave.
        """
        run = RoundRun(self, grid, server_round, arrays, config, self.phase_timeout or timeout)
        run.begin()
        self._begun = run

    def run_round(
        self, grid: Grid, server_round: int, arrays: ArrayRecord, config: ConfigRecord, timeout: float
    ) -> tuple[ArrayRecord | None, RoundOutcome]:
        """Run one global round of both tiers, pipelined per group; return the new global model.

        The round :meth:`begin_round` began for these arrays continues; otherwise (the first
        round, a retry) it starts here.
        """
        run, self._begun = self._begun, None
        if run is None or run.server_round != server_round or run.global_arrays is not arrays:
            run = RoundRun(self, grid, server_round, arrays, config, self.phase_timeout or timeout)
        results = run.run()
        new_arrays, run.outcome.train_metrics = self.aggregate_groups(server_round, results)
        run.outcome.seconds = time.monotonic() - run.started
        return new_arrays, run.outcome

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
        """The robots' evaluation metrics by ``evaluate_metrics_aggr_fn`` (weighted by ``num-examples``).

        Error replies, replies without a ``num-examples`` metric and replies whose metrics are not
        finite or whose count is implausible (:mod:`strategies.claims`) are logged and left out; a
        ClientApp without an ``evaluate`` handler stops the run (:class:`~strategies.errors.ProtocolError`).
        """
        usable = []
        for reply in replies:
            if reply.has_error():
                reason = error_reason(reply)
                if missing_handler(reason) == EVALUATE:
                    raise ProtocolError(EVALUATE, [reply.metadata.src_node_id], (
                        f"round {server_round}: the ClientApp of node {reply.metadata.src_node_id} has no "
                        f"{handler_decorator(EVALUATE)} handler, which fraction_evaluate={self.fraction_evaluate} "
                        f"needs: it must reply {REPLIES[EVALUATE]}. Without one, set fraction_evaluate=0 "
                        "and evaluate on the server with start(evaluate_fn=...)"))
                log(WARNING, "Evaluation failed on node %d: %s", reply.metadata.src_node_id, reason)
                continue
            metrics = next(iter(reply.content.metric_records.values()), None)
            if metrics is None or NUM_EXAMPLES not in metrics:
                log(WARNING, "Evaluation reply of node %d has no %r metric", reply.metadata.src_node_id,
                    NUM_EXAMPLES)
                continue
            try:
                check_evaluation_metrics(metrics, self.limits)
            except ValueError as err:
                log(WARNING, "Evaluation reply of node %d refused: %s", reply.metadata.src_node_id, err)
                continue
            usable.append((reply.metadata.src_node_id, reply.content))
        # in robot-key order, not arrival order: the weighted sums are then the same in every run
        key = {} if self.ranking is None else {r.node_id: r.key for r in self.ranking.robots}
        contents = [c for _, c in sorted(usable, key=lambda nc: natural_key(key.get(nc[0], str(nc[0]))))]
        if sum(float(next(iter(c.metric_records.values()))[NUM_EXAMPLES]) for c in contents) == 0:
            return None
        return self.evaluate_metrics_aggr_fn(contents, NUM_EXAMPLES)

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
        evaluate_fn: EvaluateFn | None = None,
        *,
        first_round: int = 1,
        on_round_end: RoundEndFn | None = None,
    ) -> Result:
        """Rank the robots (unless :meth:`rank` already ran), then run the rounds of both tiers.

        Rounds ``first_round .. num_rounds`` run, each followed by federated evaluation (a
        ``fraction_evaluate`` share of the robots) and ``evaluate_fn`` on the server; the next
        round's first wave leaves before them (:meth:`begin_round`).

        Parameters are those of :meth:`flwr.serverapp.strategy.Strategy.start`, plus
        ``first_round`` (resume) and ``on_round_end(round, arrays, outcome, evaluation)``, called
        after every round so the caller can save results and checkpoints as they happen.
        """
        log(INFO, "Starting %s strategy:", self.__class__.__name__)
        log_strategy_start_info(num_rounds, initial_arrays, train_config, evaluate_config)
        self.summary()
        log(INFO, "")
        train_config = ConfigRecord() if train_config is None else train_config
        evaluate_config = ConfigRecord() if evaluate_config is None else evaluate_config
        result = Result(arrays=initial_arrays)
        started = time.time()
        if not self._ranked:
            self.rank(grid, timeout)
        if evaluate_fn and first_round == 1:
            self._initial_evaluation(initial_arrays, evaluate_fn, result)
        arrays = initial_arrays
        for server_round in range(first_round, num_rounds + 1):
            log(INFO, "")
            log(INFO, "[ROUND %s/%s]", server_round, num_rounds)
            arrays, outcome = self._train_round(grid, server_round, arrays, train_config, timeout)
            result.arrays = arrays
            if server_round < num_rounds:  # the robots train on while the server evaluates
                self.begin_round(grid, server_round + 1, arrays, train_config, timeout)
            self._log_round(outcome)
            if outcome.train_metrics is not None:
                log(INFO, "\t└──> Aggregated MetricRecord: %s", outcome.train_metrics)
                result.train_metrics_clientapp[server_round] = outcome.train_metrics
            self.history.append(outcome)
            federated, central = self._evaluate_round(grid, server_round, arrays, evaluate_config, timeout,
                                                      evaluate_fn, result)
            if on_round_end is not None:
                on_round_end(server_round, arrays, outcome, central or federated)
        self._log_final(result, started)
        return result

    def _initial_evaluation(self, arrays: ArrayRecord, evaluate_fn: EvaluateFn, result: Result) -> None:
        """Evaluate the initial model on the server (round 0)."""
        metrics = evaluate_fn(0, arrays)
        log(INFO, "Initial global evaluation results: %s", metrics)
        if metrics is not None:
            result.evaluate_metrics_serverapp[0] = metrics

    def _train_round(self, grid: Grid, server_round: int, arrays: ArrayRecord, config: ConfigRecord,
                     timeout: float) -> tuple[ArrayRecord, RoundOutcome]:
        """Run a round, retrying it up to ``max_round_retries`` times while it falls short.

        A round falls short with fewer than ``min_updates`` usable updates, or when a whole tier's
        updates were lost (every top-level robot, or every low-level robot, failed): the global
        model would then silently be one tier's. A round whose new global model is refused
        (:func:`strategies.aggregation.model_problem`) is retried too; when each attempt's is, the
        previous global model is kept and ``outcome.model_refused`` says why.
        """
        failed_attempts: list[dict[str, object]] = []
        refused: str | None = None
        for attempt in range(1, self.max_round_retries + 2):
            new_arrays, outcome = self.run_round(grid, server_round, arrays, config, timeout)
            outcome.attempts, outcome.failed_attempts = attempt, failed_attempts
            lost = outcome.lost_tiers()
            refused = None if new_arrays is None else model_problem(new_arrays, self.limits.max_abs_weight)
            if new_arrays is not None and outcome.num_updates >= self.min_updates and not lost and refused is None:
                return new_arrays, outcome
            if lost:
                log(WARNING, "Round %d attempt %d: every %s-level robot's update was lost", server_round,
                    attempt, " and every ".join(lost))
            elif refused is not None:
                log(WARNING, "Round %d attempt %d: the new global model is refused: %s", server_round, attempt,
                    refused)
            else:
                log(WARNING, "Round %d attempt %d: %d usable updates (minimum %d)", server_round,
                    attempt, outcome.num_updates, self.min_updates)
            failed = {"updates": outcome.num_updates, "failures": outcome.failures}
            failed_attempts = [*failed_attempts, failed if refused is None else {**failed, "model-refused": refused}]
        attempts = self.max_round_retries + 1
        if new_arrays is not None and outcome.num_updates >= self.min_updates and not lost:
            # enough updates, but every attempt's aggregate was unusable: keep the model we have
            outcome.model_refused = refused
            log(WARNING, "Round %d: the new global model was refused in each of %d attempts (%s): the previous "
                "global model is kept", server_round, attempts, refused)
            return arrays, outcome
        if new_arrays is not None and outcome.num_updates >= self.min_updates:
            raise NotEnoughUpdates(
                f"round {server_round}: every {' and every '.join(lost)}-level robot's update was lost in "
                f"each of {attempts} attempts; failures: {outcome.failures}"
            )
        raise NotEnoughUpdates(
            f"round {server_round}: fewer than min-updates={self.min_updates} usable updates "
            f"after {attempts} attempts; failures: {outcome.failures}"
        )

    def _evaluate_round(self, grid: Grid, server_round: int, arrays: ArrayRecord, config: ConfigRecord,
                        timeout: float, evaluate_fn: EvaluateFn | None,
                        result: Result) -> tuple[MetricRecord | None, MetricRecord | None]:
        """Federated evaluation on the robots, then the server's ``evaluate_fn``; both kept in ``result``."""
        replies = send_and_receive(grid, list(self.configure_evaluate(server_round, arrays, config, grid)),
                                   timeout, self.poll_interval)
        federated = self.aggregate_evaluate(server_round, replies)
        if federated is not None:
            log(INFO, "\t└──> Aggregated MetricRecord: %s", federated)
            result.evaluate_metrics_clientapp[server_round] = federated
        central = None
        if evaluate_fn:
            log(INFO, "Global evaluation")
            central = evaluate_fn(server_round, arrays)
            log(INFO, "\t└──> MetricRecord: %s", central)
            if central is not None:
                result.evaluate_metrics_serverapp[server_round] = central
        return federated, central

    def _log_round(self, outcome: RoundOutcome) -> None:
        """One line per round: updates, time and model traffic."""
        log(INFO, "Round %d: %d updates, %.1fs, logical %.2f MB, physical %.2f MB", outcome.server_round,
            outcome.num_updates, outcome.seconds, outcome.logical_bytes / 2**20, outcome.physical_bytes / 2**20)

    @staticmethod
    def _log_final(result: Result, started: float) -> None:
        """The closing lines Flower's ``Strategy.start`` logs: run time and the whole Result."""
        log(INFO, "")
        log(INFO, "Strategy execution finished in %.2fs", time.time() - started)
        log(INFO, "")
        log(INFO, "Final results:")
        log(INFO, "")
        for line in io.StringIO(str(result)):
            log(INFO, "\t%s", line.strip("\n"))
        log(INFO, "")


def _remap_ranking(ranking: Ranking, reports: Sequence[RobotReport]) -> Ranking:
    """Give a restored ranking the node ids that the same robots (by key) have now."""
    node_of = {r.key: r.node_id for r in reports}
    missing = [r.key for r in ranking.robots if r.key not in node_of]
    if missing:
        raise NotEnoughUpdates(f"robots {missing} of the restored ranking did not answer")
    old_key = {r.node_id: r.key for r in ranking.robots}
    return Ranking(tuple(replace(r, node_id=node_of[r.key], group=node_of[old_key[r.group]])
                         for r in sorted(ranking.robots, key=lambda r: natural_key(r.key))))

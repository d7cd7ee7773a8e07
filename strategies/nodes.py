"""Talking to robots outside training: waiting for them, asking their scores, evaluating them.

Every wait here is bounded (Flower's own node sampling waits without bound), and a wait that
cannot succeed stops early: no node joining for ``patience`` seconds, or a ClientApp that has no
``query`` handler.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from logging import INFO, WARNING

from flwr.app import ArrayRecord, ConfigRecord, Message, MetricRecord, RecordDict
from flwr.common import log
from flwr.serverapp import Grid

from .claims import Implausible, ReplyLimits, check_evaluation_metrics, check_report
from .errors import ProtocolError
from .protocol import ARRAYS_KEY, CONFIG_KEY, DDS, EVALUATE, NUM_EXAMPLES, QUERY, REPLIES, handler_decorator
from .ranking import RobotReport
from .replies import error_reason, missing_handler

_KEY_CHARS = 64  # a robot key longer than this is cut in logs and exclusions

__all__ = ["RefusedReport", "Reports", "evaluate_robots", "parse_report", "query_robots", "screen_reports",
           "send_and_receive", "wait_for_nodes"]


class RefusedReport(Implausible):
    """A ranking report whose numbers are implausible; ``robot`` is the key it gave."""

    def __init__(self, robot: str, message: str) -> None:
        super().__init__(message)
        self.robot = robot


class Reports(list[RobotReport]):
    """The reports a query gathered, and the robots it left out.

    A plain list of :class:`~strategies.ranking.RobotReport` (any code that takes a list takes
    it), plus ``left_out``: robot -> why its report was refused (robot named by its key when its
    reply carried one, else ``"node <id>"``). Robots that erred or stayed silent are in the
    ``failures`` of :func:`query_robots`; ``left_out`` holds those whose numbers were implausible
    (:mod:`strategies.claims`), which a ranking records as excluded.
    """

    def __init__(self, reports: Sequence[RobotReport] = (), left_out: Mapping[str, str] | None = None) -> None:
        super().__init__(reports)
        self.left_out: dict[str, str] = dict(left_out or {})


def wait_for_nodes(grid: Grid, num_nodes: int, timeout: float, poll_interval: float = 1.0,
                   patience: float | None = None) -> list[int]:
    """Wait until ``num_nodes`` nodes are connected, at most ``timeout`` seconds.

    Parameters
    ----------
    grid : Grid
        The run's grid.
    num_nodes : int
        Nodes needed.
    timeout : float
        Longest wait, in seconds.
    poll_interval : float (default: 1.0)
        Seconds between looks at the connected nodes.
    patience : float, optional
        Stop early once no new node joined for this many seconds (a simulation has all its
        ``num-supernodes`` nodes from the start; a deployment's SuperNodes usually connect before
        the run). None waits the whole ``timeout``.

    Returns
    -------
    list of int
        The sorted node ids.

    Raises
    ------
    TimeoutError
        Saying how many nodes connected, and why the wait ended.
    """
    started = time.monotonic()
    deadline = started + timeout
    count, changed = -1, started
    while True:
        node_ids = sorted(grid.get_node_ids())
        if len(node_ids) >= num_nodes:
            return node_ids
        now = time.monotonic()
        if len(node_ids) != count:
            count, changed = len(node_ids), now
        if now >= deadline:
            raise TimeoutError(
                f"only {len(node_ids)} of the {num_nodes} required nodes connected within {timeout:.0f}s"
            )
        if patience is not None and now - changed >= patience:
            raise TimeoutError(
                f"only {len(node_ids)} of the {num_nodes} required nodes connected, and none joined in the "
                f"last {patience:.0f}s (waited {now - started:.0f}s of {timeout:.0f}s): lower min_nodes to "
                f"the robots that exist (a simulation's num-supernodes) or start the missing SuperNodes"
            )
        log(INFO, "Waiting for nodes: %d of %d connected", len(node_ids), num_nodes)
        time.sleep(poll_interval)


def send_and_receive(grid: Grid, messages: Sequence[Message], timeout: float,
                     poll_interval: float = 0.2) -> list[Message]:
    """Push ``messages``, pull replies until all arrived or ``timeout`` passed (late = missing).

    Unlike ``Grid.send_and_receive`` of the deployment grid (which sleeps 3 s between pulls),
    this polls every ``poll_interval`` seconds.
    """
    if not messages:
        return []
    pending = set(grid.push_messages(list(messages)))
    deadline = time.monotonic() + timeout
    replies: list[Message] = []
    while pending and time.monotonic() < deadline:
        got = list(grid.pull_messages(list(pending)))
        replies.extend(got)
        pending.difference_update(r.metadata.reply_to_message_id for r in got)
        if pending and not got:
            time.sleep(poll_interval)
    return replies


def parse_report(reply: Message, key_attribute: str = "partition-id",
                 limits: ReplyLimits | None = None) -> RobotReport:
    """Read a ``query`` reply; raise ValueError when it failed or lacks ``num-examples``/``dds``.

    The two numbers must pass :func:`strategies.claims.check_report` (``limits``, default
    :class:`~strategies.claims.ReplyLimits`); one that does not raises
    :class:`~strategies.claims.Implausible` naming the robot and the number. Extra numeric metrics
    and every ConfigRecord value become the robot's attributes; the robot's key is its
    ``key_attribute`` (else its node id).
    """
    node_id = reply.metadata.src_node_id
    if reply.has_error():
        raise ValueError(f"node {node_id} failed: {error_reason(reply)}")
    metrics = next(iter(reply.content.metric_records.values()), MetricRecord())
    missing = [k for k in (NUM_EXAMPLES, DDS) if k not in metrics]
    if missing:
        raise ValueError(f"query reply of node {node_id} lacks {missing}")
    attributes: dict[str, str | int | float | bool] = {}
    for record in reply.content.config_records.values():
        attributes.update({k: v for k, v in record.items() if isinstance(v, str | int | float | bool)})
    for k, v in metrics.items():
        if k not in (NUM_EXAMPLES, DDS) and isinstance(v, int | float):
            attributes.setdefault(k, v)
    key = str(attributes.get(key_attribute, node_id))[:_KEY_CHARS]
    try:
        num_examples, dds = check_report(metrics[NUM_EXAMPLES], metrics[DDS], limits or ReplyLimits())
    except Implausible as err:
        raise RefusedReport(key, f"robot {key} (node {node_id}) refused from the ranking: {err}") from None
    return RobotReport(node_id=node_id, key=key, num_examples=num_examples, dds=dds, attributes=attributes)


def screen_reports(reports: Sequence[RobotReport],
                   limits: ReplyLimits | None = None) -> tuple[Reports, dict[str, str]]:
    """Split reports into those that pass :func:`strategies.claims.check_report` and the refused.

    Returns the kept reports (a :class:`Reports` keeping ``reports``' own ``left_out``) and robot
    key -> why its report was refused. Reports that :func:`query_robots` built passed already;
    this is for reports built elsewhere, and for stricter ``limits``.
    """
    limits = limits or ReplyLimits()
    kept = Reports(left_out=getattr(reports, "left_out", None))
    refused: dict[str, str] = {}
    for report in reports:
        try:
            check_report(report.num_examples, report.dds, limits)
        except Implausible as err:
            refused[report.key] = f"robot {report.key} (node {report.node_id}) refused from the ranking: {err}"
            log(WARNING, "Robot left out: %s", refused[report.key])
            continue
        kept.append(report)
    return kept, refused


def query_robots(grid: Grid, node_ids: Sequence[int], timeout: float, config: ConfigRecord | None = None,
                 key_attribute: str = "partition-id", poll_interval: float = 0.2,
                 failures: dict[int, str] | None = None, strict: bool = False,
                 limits: ReplyLimits | None = None) -> Reports:
    """Ask robots for their DDS and sample count; robots that fail, stay silent or lie are left out.

    ``failures``, when given, receives node id -> why that robot was left out (its error reply,
    e.g. a dataset it cannot read, or its silence), so a caller can stop with the robots' reasons.
    With ``strict``, a ClientApp without a ``query`` handler, or one whose reply lacks
    ``num-examples`` or ``dds``, raises one :class:`~strategies.errors.ProtocolError` for all
    such nodes instead: no retry or longer wait could make that run succeed. A report whose
    numbers break ``limits`` (:mod:`strategies.claims`) is never a protocol error: that robot is
    left out, named in the result's ``left_out`` and in ``failures``, and the others are ranked.
    """
    failures = {} if failures is None else failures
    messages = [
        Message(RecordDict({CONFIG_KEY: ConfigRecord(dict(config or {}))}), dst_node_id=n, message_type=QUERY)
        for n in node_ids
    ]
    reports = Reports()
    no_handler: list[int] = []
    malformed: dict[int, str] = {}
    for reply in send_and_receive(grid, messages, timeout, poll_interval):
        node_id = reply.metadata.src_node_id
        try:
            reports.append(parse_report(reply, key_attribute, limits))
        except RefusedReport as err:
            failures[node_id] = reports.left_out[err.robot] = str(err)
            log(WARNING, "Robot left out: %s", err)
        except ValueError as err:
            failures[node_id] = error_reason(reply) if reply.has_error() else str(err)
            if reply.has_error() and missing_handler(failures[node_id]) == QUERY:
                no_handler.append(node_id)
            elif not reply.has_error():
                malformed[node_id] = str(err)
            log(WARNING, "Robot left out: %s", err)
    if strict and (no_handler or malformed):
        raise _query_protocol_error(sorted(no_handler), malformed)
    answered = {r.node_id for r in reports}
    for node_id in node_ids:
        if node_id not in answered and node_id not in failures:
            failures[node_id] = f"no reply to the query within {timeout:.0f}s"
            log(WARNING, "Node %d did not answer the query within %.0fs", node_id, timeout)
    if len({r.key for r in reports}) != len(reports):
        raise ValueError(f"robots report duplicate '{key_attribute}' values: {[r.key for r in reports]}")
    return reports


def _query_protocol_error(no_handler: list[int], malformed: dict[int, str]) -> ProtocolError:
    """One error for every node whose ClientApp cannot take part in the ranking."""
    if no_handler:
        nodes = ", ".join(map(str, no_handler))
        problem = f"the ClientApp of node(s) {nodes} has no {handler_decorator(QUERY)} handler"
    else:
        problem = "; ".join(malformed[n] for n in sorted(malformed))
    nodes = no_handler or sorted(malformed)
    return ProtocolError(QUERY, nodes, f"{problem}. The strategy ranks the robots before the first round: "
                                       f"every ClientApp must answer 'query' with {REPLIES[QUERY]} "
                                       "(see docs/strategies.md)")


def evaluate_robots(grid: Grid, keys: Mapping[int, str], timeout: float, config: ConfigRecord | None = None,
                    arrays: ArrayRecord | None = None, poll_interval: float = 0.2,
                    limits: ReplyLimits | None = None) -> dict[str, MetricRecord | str]:
    """Send ``evaluate`` to the robots in ``keys`` (node id -> key).

    Returns each robot's metrics, or the reason it has none: an error, silence, or a
    ``num-examples`` that fails :func:`strategies.claims.check_evaluation_metrics` (``limits``,
    default ``ReplyLimits()``). Other metrics come as the robot reported them (NaN included):
    check them with ``check_evaluation_metrics`` before averaging them.
    """
    messages = []
    for node_id in keys:
        content = RecordDict({CONFIG_KEY: ConfigRecord(dict(config or {}))})
        if arrays is not None:
            content[ARRAYS_KEY] = arrays
        messages.append(Message(content, dst_node_id=node_id, message_type=EVALUATE))
    results: dict[str, MetricRecord | str] = {key: f"no reply within {timeout:.0f}s" for key in keys.values()}
    for reply in send_and_receive(grid, messages, timeout, poll_interval):
        key = keys.get(reply.metadata.src_node_id)
        if key is None:  # a reply from a node that was not asked
            continue
        if reply.has_error():
            results[key] = error_reason(reply)
            continue
        metrics = next(iter(reply.content.metric_records.values()), MetricRecord())
        try:
            check_evaluation_metrics(metrics, limits or ReplyLimits(), finite=False)
        except ValueError as err:
            results[key] = f"evaluation refused: {err}"
            log(WARNING, "Evaluation of robot %s refused: %s", key, err)
            continue
        results[key] = metrics
    return results

"""What a ServerApp run needs beside Flower's loop: pre-flight checks, the runners, the recording.

:func:`preflight` stops a run before any training when the dataset, the fault drill or the robots
do not fit the settings; :func:`run_mtf` and :func:`run_vanilla` drive the chosen strategy and
record each round through a :class:`ServerRun`; :func:`final_evaluation` scores the final model.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

from flwr.app import ArrayRecord, ConfigRecord, MetricRecord, RecordDict
from flwr.common import log
from flwr.serverapp.strategy.strategy_utils import aggregate_metricrecords

from mtf_grasp_app.data.dataset import GraspDataset
from mtf_grasp_app.data.loading import load_data
from mtf_grasp_app.federation.faults import parse_faults
from mtf_grasp_app.federation.results import RunRecorder
from mtf_grasp_app.federation.robot import evaluate_arrays, select_device
from mtf_grasp_app.settings import ConfigError, RunSettings
from strategies.claims import ReplyLimits, check_evaluation_metrics
from strategies.errors import NotEnoughUpdates
from strategies.metering import MeteredGrid
from strategies.mtf_grasp import MTFGrasp
from strategies.nodes import evaluate_robots, query_robots, screen_reports, wait_for_nodes
from strategies.protocol import EPOCHS, NUM_EXAMPLES, ROUND_OFFSET
from strategies.ranking import Ranking, RobotReport, natural_key, rank_robots
from strategies.screened import ScreenedFedAvg, ScreenedFedNova
from strategies.timeline import Job

__all__ = ["ServerRun", "final_evaluation", "preflight", "reply_limits", "run_mtf", "run_vanilla"]


def reply_limits(settings: RunSettings, with_dataset: bool) -> ReplyLimits:
    """What a robot's reports are held to (:mod:`strategies.claims`): exact where the run config knows.

    Every robot trains with the run's ``batch-size`` and momentum (0 unless ``optimizer = "sgd"``,
    as :func:`~mtf_grasp_app.federation.robot.train_robot` computes its normaliser), so the step
    count and the FedNova normaliser of each reply are checked exactly. The number of classes is
    that of the dataset when the server holds it (``with_dataset``; the robots hold shares of it),
    else the strategies' default bound.
    """
    momentum = settings.momentum if settings.optimizer == "sgd" else 0.0
    num_classes = len(load_data(settings.data).classes) if with_dataset else None  # memoised: loaded already
    return ReplyLimits(num_classes=num_classes or None, max_num_examples=settings.max_num_examples,
                       batch_size=settings.batch_size, momentum=momentum)


def server_test_set(settings: RunSettings) -> GraspDataset | None:
    """The held-out test set for server-side evaluation, when the server has the dataset.

    A ``data-dir`` named by the run config must be usable: a folder without samples or a
    categories file that misses samples stops the run here, before any training, with a
    ConfigError naming the key and the loader's message (which names the file).
    """
    try:
        data = load_data(settings.data)
    except (OSError, ValueError) as err:
        if settings.data_dir:
            key = "categories" if _blames_categories(settings, str(err)) else "data-dir"
            raise ConfigError(key, str(err)) from err
        log(logging.WARNING, "No server-side test set (%s): the robots evaluate instead", err)
        return None
    return GraspDataset(data.test, None, augment=False)


def _blames_categories(settings: RunSettings, message: str) -> bool:
    """Whether a loader error is about the run config's ``categories`` file, not the dataset folder.

    It is when the message names that file (e.g. a malformed ``z.txt``) or speaks of categories.
    """
    if not settings.categories:
        return False
    path = Path(settings.categories).expanduser()
    return "categor" in message.lower() or str(path) in message or str(path.resolve()) in message


def preflight(settings: RunSettings, grid: MeteredGrid) -> tuple[GraspDataset | None, list[RobotReport]]:
    """Everything that can stop the run before training, in the order it is cheapest to find.

    The fault drill's syntax, the server's device (when it evaluates), the server's test set,
    enough robots connected, ``num-top`` against them, and their answers to the ranking query (DDS
    and sample counts; a robot whose ``device`` it lacks answers with that error).

    Returns
    -------
    test_set : GraspDataset or None
        The server's held-out set (None with ``evaluation = "robots"`` or without the dataset).
    reports : list of RobotReport
        What the robots answered.

    Raises
    ------
    ConfigError
        A setting does not fit the dataset or the robots.
    NotEnoughUpdates
        Fewer than ``min-robots`` robots answered the query.
    """
    settings.check_trainable()  # e.g. FedNova with Adam: ConfigError naming 'optimizer'
    if settings.inject_fault:
        parse_faults(settings.inject_fault)  # a malformed drill stops the run here, not in every robot
    if settings.evaluation == "server":
        select_device(settings)  # e.g. device = "cuda" on a server without one: ConfigError naming 'device'
    test_set = server_test_set(settings) if settings.evaluation == "server" else None
    node_ids = wait_for_nodes(grid, settings.min_robots, settings.node_timeout)
    settings.check_num_robots(len(node_ids))  # before the robots load their data
    failures: dict[int, str] = {}
    reports = query_robots(grid, node_ids, settings.node_timeout, failures=failures,
                           limits=reply_limits(settings, test_set is not None))
    if len(reports) < settings.min_robots:
        raise NotEnoughUpdates(_query_failure(len(reports), node_ids, failures, settings.min_robots))
    settings.check_num_robots(len(reports))
    return test_set, reports


def _query_failure(num_reports: int, node_ids: list[int], failures: dict[int, str], min_robots: int) -> str:
    """Why the run cannot start: too few robots answered, with each distinct reason once."""
    by_reason: dict[str, list[int]] = {}
    for node_id, reason in sorted(failures.items()):
        by_reason.setdefault(reason, []).append(node_id)
    # most common reason first, each with its count and first few nodes: a fleet's message stays short
    ordered = sorted(by_reason.items(), key=lambda item: -len(item[1]))
    reasons = "; ".join(f"{reason} ({_node_list(nodes)})" for reason, nodes in ordered[:5])
    if len(ordered) > 5:
        reasons += f"; and {len(ordered) - 5} other reasons ({sum(len(n) for _, n in ordered[5:])} nodes)"
    return (f"only {num_reports} of {len(node_ids)} robots answered the query, min-robots={min_robots}: "
            f"{reasons}")


def _node_list(node_ids: list[int], shown: int = 5) -> str:
    """``node 12``, ``nodes 12, 34`` or, for many, ``900 nodes: 12, 34, 56, 78, 90, …``."""
    if len(node_ids) == 1:
        return f"node {node_ids[0]}"
    if len(node_ids) <= shown:
        return f"nodes {', '.join(map(str, node_ids))}"
    return f"{len(node_ids)} nodes: {', '.join(map(str, node_ids[:shown]))}, …"


def _ranking_rows(ranking: Ranking, tiers: bool) -> list[dict[str, Any]]:
    """results.json's ``ranking``: one row per robot, keyed by partition id where it is one."""
    key = {r.node_id: r.key for r in ranking.robots}
    rows = []
    for row in ranking.to_rows():
        rows.append({
            "partition-id": _partition_id(str(row["key"])),
            "num-examples": row["num-examples"],
            "dds": row["dds"],
            "dqs": row["dqs"],
            "importance": row["importance"],
            "tier": row["tier"] if tiers else "flat",
            "group": key[int(row["group"])] if tiers else None,
        })
    return rows


def _partition_id(key: str) -> int | str:
    """A robot's key as results.json names it: its partition id where the key is one."""
    return int(key) if key.isdigit() else key


def timeline_rows(jobs: list[Job]) -> list[dict[str, Any]]:
    """results.json's per-round ``timeline``: one row per training job, in the order they started."""
    return [{"partition-id": _partition_id(job.robot), "phase": job.phase, "worker": job.worker,
             "start": round(job.start, 3), "end": round(job.end, 3), "seconds": round(job.seconds, 3)}
            for job in jobs]


class ServerRun:
    """State shared by the callbacks of one ServerApp run."""

    def __init__(self, settings: RunSettings, grid: MeteredGrid, recorder: RunRecorder,
                 test_set: GraspDataset | None) -> None:
        self.settings, self.grid, self.recorder, self.test_set = settings, grid, recorder, test_set
        self.device = select_device(settings) if test_set is not None else None
        self.round_started = time.monotonic()
        self.bytes_at_round_start = 0
        self.keys: dict[int, str] = {}

    def evaluate(self, server_round: int, arrays: ArrayRecord) -> MetricRecord | None:
        """Server-side evaluation of the global model on the held-out test set."""
        if self.test_set is None:
            return None
        stats = evaluate_arrays(self.settings, arrays, self.test_set, self.device)
        return MetricRecord({"accuracy": stats.accuracy, "loss": stats.loss})

    def federated_evaluate(self, arrays: ArrayRecord) -> MetricRecord | None:
        """Evaluation on the robots' own test sets, weighted by their sizes."""
        limits = reply_limits(self.settings, self.test_set is not None)
        results = evaluate_robots(self.grid, self.keys, self.settings.phase_timeout, arrays=arrays, limits=limits)
        usable = [RecordDict({"metrics": m}) for m in results.values()
                  if isinstance(m, MetricRecord) and _averageable(m, limits)]
        if not usable:
            return None
        return aggregate_metricrecords(usable, NUM_EXAMPLES)

    def record_round(self, server_round: int, arrays: ArrayRecord, evaluation: MetricRecord | None,
                     seconds: float, logical: int, physical: int, extra: dict[str, Any]) -> None:
        """Append the round to results.json, write a checkpoint, log one line."""
        if evaluation is None:
            evaluation = self.federated_evaluate(arrays)
        accuracy = float(evaluation["accuracy"]) if evaluation else float("nan")
        loss = float(evaluation["loss"]) if evaluation else float("nan")
        entry = {"round": server_round, "accuracy": accuracy, "loss": loss, "seconds": round(seconds, 3),
                 "bytes": {"logical": logical, "physical": physical}, **extra}
        self.recorder.add_round(entry)
        self.recorder.save_checkpoint(server_round, arrays)
        log(logging.INFO, "Round %d/%d: accuracy %.4f, loss %.4f, %.1fs, logical %.2f MB, physical %.2f MB",
            server_round, self.settings.num_server_rounds, accuracy, loss, seconds, logical / 2**20,
            physical / 2**20)


def _averageable(metrics: MetricRecord, limits: ReplyLimits) -> bool:
    """Whether a robot's evaluation may enter the federation's weighted mean.

    Some samples, every metric finite, and an accuracy that is a share: one robot's NaN or
    ``accuracy = 1e9`` would otherwise be the federation's figure.
    """
    try:
        count = check_evaluation_metrics(metrics, limits)
    except ValueError as err:
        log(logging.WARNING, "Evaluation left out of the federated mean: %s", err)
        return False
    return count > 0 and "accuracy" in metrics and 0.0 <= float(metrics["accuracy"]) <= 1.0


def run_mtf(run: ServerRun, arrays: ArrayRecord, reports: list[RobotReport], first_round: int,
            checkpoint: dict[str, Any] | None) -> ArrayRecord:
    """Rank the robots and run MTF-Grasp's rounds; return the final global model.

    A resumed run keeps the ranking stored in its checkpoint, so the tiers do not change.
    """
    settings, grid = run.settings, run.grid
    restored = None
    if checkpoint is not None and checkpoint["results"].get("strategy-ranking"):
        restored = Ranking.from_rows(checkpoint["results"]["strategy-ranking"])
    strategy = MTFGrasp(
        num_top=settings.num_top,
        lambda_dds=settings.lambda_dds,
        lambda_dqs=settings.lambda_dqs,
        top_epochs=settings.top_epochs,
        low_epochs=settings.low_epochs,
        aggregation=settings.aggregation,
        relay=settings.relay,
        grouping=settings.grouping,
        group_attribute=settings.group_attribute or None,
        num_inner_rounds=settings.num_inner_rounds,
        min_nodes=settings.min_robots,
        min_updates=settings.min_updates,
        phase_timeout=settings.phase_timeout,
        ranking=restored,
        limits=reply_limits(settings, run.test_set is not None),
        robust=settings.robust,
        clip_norm=settings.clip_norm or None,
        max_extrapolation=settings.max_extrapolation,
    )

    def on_round_end(server_round: int, new_arrays: ArrayRecord, outcome, evaluation) -> None:
        data = outcome.to_dict()
        refused = {"model-refused": data["model-refused"]} if "model-refused" in data else {}
        run.record_round(server_round, new_arrays, evaluation, outcome.seconds, outcome.logical_bytes,
                         outcome.physical_bytes, {"updates": outcome.num_updates, "failures": data["failures"],
                                                  "attempts": data["attempts"],
                                                  "failed-attempts": data["failed-attempts"],
                                                  "groups": data["groups"], **refused,
                                                  "timeline": timeline_rows(outcome.timeline)})

    strategy.rank_reports(reports)
    assert strategy.ranking is not None
    if strategy.excluded:  # robots whose reports were implausible (only then: honest results keep their keys)
        run.recorder.data["excluded-robots"] = strategy.excluded
    run.keys = {r.node_id: r.key for r in strategy.ranking.robots}
    run.recorder.data["strategy-ranking"] = strategy.ranking.to_rows()
    run.recorder.set_ranking(_ranking_rows(strategy.ranking, tiers=True))
    if first_round == 1:
        run.recorder.data["initial"] = initial_evaluation(run, arrays)
    result = strategy.start(grid, arrays, num_rounds=settings.num_server_rounds,
                            timeout=settings.phase_timeout, evaluate_fn=run.evaluate if run.test_set else None,
                            first_round=first_round, on_round_end=on_round_end)
    return result.arrays


def run_vanilla(run: ServerRun, arrays: ArrayRecord, reports: list[RobotReport], first_round: int) -> ArrayRecord:
    """Run vanilla FedAvg or FedNova over every robot; return the final global model.

    The robots are ranked too (one tier), only to record their scores beside MTF-Grasp's.
    """
    settings, grid = run.settings, run.grid
    limits = reply_limits(settings, run.test_set is not None)
    reports, refused = screen_reports(reports, limits)
    excluded = {**reports.left_out, **refused}
    if excluded:  # robots whose reports were implausible take no part
        run.recorder.data["excluded-robots"] = excluded
    ranking = rank_robots(reports, num_top=1, lambda_dds=settings.lambda_dds, lambda_dqs=settings.lambda_dqs)
    run.keys = {r.node_id: r.key for r in reports}
    run.recorder.set_ranking(_ranking_rows(ranking, tiers=False))
    if first_round == 1:
        run.recorder.data["initial"] = initial_evaluation(run, arrays)
    offset = first_round - 1  # Flower's strategies count rounds from 1
    common = {"robot_keys": run.keys, "min_updates": settings.min_updates, "round_offset": offset,
              "reported": {r.node_id: r.num_examples for r in reports}, "limits": limits, "fraction_evaluate": 0.0,
              "min_available_nodes": 1, "min_train_nodes": 1}
    strategy = (ScreenedFedNova(**common, max_extrapolation=settings.max_extrapolation)
                if settings.strategy == "fednova" else ScreenedFedAvg(**common))

    def evaluate_fn(server_round: int, new_arrays: ArrayRecord) -> MetricRecord | None:
        if server_round == 0:
            run.round_started, run.bytes_at_round_start = time.monotonic(), grid.total_bytes
            return None
        evaluation = run.evaluate(server_round, new_arrays)
        moved = grid.total_bytes - run.bytes_at_round_start
        run.record_round(server_round + offset, new_arrays, evaluation, time.monotonic() - run.round_started,
                         moved, moved, {"updates": strategy.last_updates, "failures": strategy.last_failures,
                                        "attempts": 1, **({"model-refused": strategy.last_model_refused}
                                                          if strategy.last_model_refused else {}),
                                        "timeline": timeline_rows(strategy.last_timeline)})
        run.round_started, run.bytes_at_round_start = time.monotonic(), grid.total_bytes
        return evaluation

    result = strategy.start(grid, arrays, num_rounds=settings.num_server_rounds - offset,
                            timeout=settings.phase_timeout,
                            train_config=ConfigRecord({EPOCHS: settings.local_epochs, ROUND_OFFSET: offset}),
                            evaluate_fn=evaluate_fn)
    return result.arrays


def initial_evaluation(run: ServerRun, arrays: ArrayRecord) -> dict[str, float] | None:
    """The initial model's accuracy and loss on the server's test set (None without one)."""
    evaluation = run.evaluate(0, arrays)
    if evaluation is None:
        return None
    return {"accuracy": float(evaluation["accuracy"]), "loss": float(evaluation["loss"])}


def final_evaluation(run: ServerRun, arrays: ArrayRecord) -> dict[str, Any]:
    """The final global model's accuracy and, per robot, its own last local model's accuracy."""
    settings, grid = run.settings, run.grid
    evaluation = run.evaluate(settings.num_server_rounds, arrays) or run.federated_evaluate(arrays)
    final: dict[str, Any] = {
        "accuracy": float(evaluation["accuracy"]) if evaluation else float("nan"),
        "loss": float(evaluation["loss"]) if evaluation else float("nan"),
    }
    if run.test_set is not None:  # how many images the accuracy rests on (the report's intervals need it)
        final["test-images"] = len(run.test_set)
    if settings.evaluate_robots:
        per_robot = evaluate_robots(grid, run.keys, settings.phase_timeout, ConfigRecord({"model": "local"}))
        final["per-robot-accuracy"] = {
            k: (float(v["accuracy"]) if isinstance(v, MetricRecord) else None) for k, v in sorted(
                per_robot.items(), key=lambda kv: natural_key(kv[0]))
        }
        failed = {k: v for k, v in per_robot.items() if not isinstance(v, MetricRecord)}
        if failed:
            final["per-robot-failures"] = failed
    return final

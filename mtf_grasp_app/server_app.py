"""The ServerApp: validates the run config, runs the chosen strategy, records everything.

Strategies (run config ``strategy``): ``mtf-avg`` / ``mtf-nova`` (:class:`strategies.MTFGrasp`
with FedAvg / FedNova at both tiers), ``fedavg`` (Flower's own FedAvg) and ``fednova``
(:class:`strategies.FedNova`). All four use the same ClientApp.
"""

from __future__ import annotations

import logging
import time
from typing import Any

from flwr.app import ArrayRecord, ConfigRecord, Context, MetricRecord
from flwr.common import log
from flwr.serverapp import Grid, ServerApp

from mtf_grasp_app.settings import ConfigError, RunSettings, load_settings
from mtf_grasp_app.data.dataset import GraspDataset
from mtf_grasp_app.data.loading import load_grasp_data
from mtf_grasp_app.grasp.models import count_parameters
from mtf_grasp_app.federation.results import RunRecorder, load_checkpoint, run_directory
from mtf_grasp_app.federation.robot import evaluate_arrays, new_model
from strategies import MTFGrasp
from strategies.metering import MeteredGrid
from strategies.mtf_grasp import NotEnoughUpdates
from strategies.protocol import EPOCHS, ROUND_OFFSET
from strategies.ranking import Ranking, rank_robots
from strategies.nodes import evaluate_robots, query_robots, wait_for_nodes
from strategies.screened import ScreenedFedAvg, ScreenedFedNova

app = ServerApp()


def _server_test_set(settings: RunSettings) -> GraspDataset | None:
    """The held-out test set for server-side evaluation, when the server has the dataset.

    A ``data-dir`` named by the run config must be usable: a folder without samples or a
    categories file that misses samples stops the run here, before any training, with a
    ConfigError naming the key and the loader's message (which names the file).
    """
    try:
        data = load_grasp_data(settings.dataset, settings.data_dir or None, settings.categories or None,
                               settings.image_size, settings.crop_size, settings.split,
                               settings.test_fraction, settings.seed)
    except (OSError, ValueError) as err:
        if settings.data_dir:
            key = "categories" if settings.categories and "categor" in str(err).lower() else "data-dir"
            raise ConfigError(key, str(err)) from err
        log(logging.WARNING, "No server-side test set (%s): the robots evaluate instead", err)
        return None
    return GraspDataset(data.test, None, augment=False)


def _query_failure(num_reports: int, node_ids: list[int], failures: dict[int, str], min_robots: int) -> str:
    """Why the run cannot start: too few robots answered, with each distinct reason once."""
    by_reason: dict[str, list[int]] = {}
    for node_id, reason in sorted(failures.items()):
        by_reason.setdefault(reason, []).append(node_id)
    reasons = "; ".join(f"{reason} (node{'s' if len(n) > 1 else ''} {', '.join(map(str, n))})"
                        for reason, n in by_reason.items())
    return (f"only {num_reports} of {len(node_ids)} robots answered the query, min-robots={min_robots}: "
            f"{reasons}")


def _ranking_rows(ranking: Ranking, tiers: bool) -> list[dict[str, Any]]:
    key = {r.node_id: r.key for r in ranking.robots}
    rows = []
    for row in ranking.to_rows():
        rows.append({
            "partition-id": int(row["key"]) if str(row["key"]).isdigit() else row["key"],
            "num-examples": row["num-examples"],
            "dds": row["dds"],
            "dqs": row["dqs"],
            "importance": row["importance"],
            "tier": row["tier"] if tiers else "flat",
            "group": key[int(row["group"])] if tiers else None,
        })
    return rows


class _Run:
    """State shared by the callbacks of one ServerApp run."""

    def __init__(self, settings: RunSettings, grid: MeteredGrid, recorder: RunRecorder,
                 test_set: GraspDataset | None) -> None:
        self.settings, self.grid, self.recorder, self.test_set = settings, grid, recorder, test_set
        self.round_started = time.monotonic()
        self.bytes_at_round_start = 0
        self.keys: dict[int, str] = {}

    def evaluate(self, server_round: int, arrays: ArrayRecord) -> MetricRecord | None:
        """Server-side evaluation of the global model on the held-out test set."""
        if self.test_set is None:
            return None
        stats = evaluate_arrays(self.settings, arrays, self.test_set)
        return MetricRecord({"accuracy": stats.accuracy, "loss": stats.loss})

    def federated_evaluate(self, arrays: ArrayRecord) -> MetricRecord | None:
        """Evaluation on the robots' own test sets, weighted by their sizes."""
        results = evaluate_robots(self.grid, self.keys, self.settings.phase_timeout, arrays=arrays)
        usable = [m for m in results.values() if isinstance(m, MetricRecord) and "accuracy" in m]
        total = sum(int(m["num-examples"]) for m in usable)
        if not total:
            return None
        return MetricRecord({k: sum(float(m[k]) * int(m["num-examples"]) for m in usable) / total
                             for k in ("accuracy", "loss")})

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


@app.main()
def main(grid: Grid, context: Context) -> None:
    """Run one federated experiment as the run config describes."""
    settings = load_settings(context.run_config)
    checkpoint = load_checkpoint(settings.resume_from) if settings.resume_from else None
    if checkpoint is not None:
        from pathlib import Path

        resume_path = Path(settings.resume_from).expanduser()
        run_dir = resume_path if resume_path.is_dir() else resume_path.parent
    else:
        run_dir = run_directory(settings)
    model = new_model(settings)
    if checkpoint is not None:
        model.load_state_dict(checkpoint["state_dict"])
    arrays = ArrayRecord(model.state_dict())
    recorder = RunRecorder(run_dir, settings, arrays.count_bytes(), count_parameters(model))
    first_round = 1
    if checkpoint is not None:
        recorder.restore(checkpoint["results"])
        first_round = int(checkpoint["round"]) + 1
        log(logging.INFO, "Resuming %s after round %d", run_dir, first_round - 1)
    log(logging.INFO, "Run folder: %s (strategy %s, %s, %s partitioning)", run_dir, settings.strategy,
        settings.model, settings.partitioning)

    metered = MeteredGrid(grid)
    try:
        # Everything that can stop the run before training: the dataset, the robots, num-top vs n.
        test_set = _server_test_set(settings) if settings.evaluation == "server" else None
        node_ids = wait_for_nodes(metered, settings.min_robots, settings.node_timeout)
        load_settings(context.run_config, num_robots=len(node_ids))  # num-top vs n, before robots load data
        query_failures: dict[int, str] = {}
        reports = query_robots(metered, node_ids, settings.node_timeout, failures=query_failures)
        if len(reports) < settings.min_robots:
            raise NotEnoughUpdates(_query_failure(len(reports), node_ids, query_failures, settings.min_robots))
        settings = load_settings(context.run_config, num_robots=len(reports))  # num-top vs n
        run = _Run(settings, metered, recorder, test_set)
        if settings.is_mtf:
            final_arrays, keys = _run_mtf(settings, metered, run, arrays, reports, first_round, checkpoint)
        else:
            final_arrays, keys = _run_vanilla(settings, metered, run, arrays, reports, first_round)
    except Exception as err:
        recorder.finish({"error": f"{type(err).__name__}: {err}"}, status="failed")
        log(logging.ERROR, "Run failed: %s (finished rounds are kept in %s)", err, recorder.results_path)
        raise
    recorder.save_model(final_arrays)
    final = _final_evaluation(settings, metered, run, final_arrays, keys)
    recorder.finish(final)
    log(logging.INFO, "Final accuracy %.4f; results in %s", final["accuracy"], recorder.results_path)


def _run_mtf(settings: RunSettings, grid: MeteredGrid, run: _Run, arrays: ArrayRecord, reports,
             first_round: int, checkpoint: dict[str, Any] | None) -> tuple[ArrayRecord, dict[int, str]]:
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
    )

    def on_round_end(server_round: int, new_arrays: ArrayRecord, outcome, evaluation) -> None:
        data = outcome.to_dict()
        run.record_round(server_round, new_arrays, evaluation, outcome.seconds, outcome.logical_bytes,
                         outcome.physical_bytes, {"updates": outcome.num_updates, "failures": data["failures"],
                                                  "attempts": data["attempts"],
                                                  "failed-attempts": data["failed-attempts"],
                                                  "groups": data["groups"]})

    strategy.rank_reports(reports)
    assert strategy.ranking is not None
    run.keys = {r.node_id: r.key for r in strategy.ranking.robots}
    run.recorder.data["strategy-ranking"] = strategy.ranking.to_rows()
    run.recorder.set_ranking(_ranking_rows(strategy.ranking, tiers=True))
    if first_round == 1:
        run.recorder.data["initial"] = _initial(run, arrays)
    result = strategy.start(grid, arrays, num_rounds=settings.num_server_rounds,
                            timeout=settings.phase_timeout, evaluate_fn=run.evaluate if run.test_set else None,
                            first_round=first_round, on_round_end=on_round_end)
    return result.arrays, run.keys


def _run_vanilla(settings: RunSettings, grid: MeteredGrid, run: _Run, arrays: ArrayRecord, reports,
                 first_round: int) -> tuple[ArrayRecord, dict[int, str]]:
    ranking = rank_robots(reports, num_top=1, lambda_dds=settings.lambda_dds, lambda_dqs=settings.lambda_dqs)
    run.keys = {r.node_id: r.key for r in reports}
    run.recorder.set_ranking(_ranking_rows(ranking, tiers=False))
    if first_round == 1:
        run.recorder.data["initial"] = _initial(run, arrays)
    kwargs = dict(fraction_evaluate=0.0, min_available_nodes=1, min_train_nodes=1)
    strategy = ScreenedFedNova(**kwargs) if settings.strategy == "fednova" else ScreenedFedAvg(**kwargs)
    offset = first_round - 1  # Flower's strategies count rounds from 1
    strategy.setup(run.keys, settings.min_updates, offset, settings.phase_timeout)

    def evaluate_fn(server_round: int, new_arrays: ArrayRecord) -> MetricRecord | None:
        if server_round == 0:
            run.round_started, run.bytes_at_round_start = time.monotonic(), grid.total_bytes
            return None
        evaluation = run.evaluate(server_round, new_arrays)
        moved = grid.total_bytes - run.bytes_at_round_start
        run.record_round(server_round + offset, new_arrays, evaluation, time.monotonic() - run.round_started,
                         moved, moved, {"updates": strategy.last_updates, "failures": strategy.last_failures,
                                        "attempts": 1})
        run.round_started, run.bytes_at_round_start = time.monotonic(), grid.total_bytes
        return evaluation

    result = strategy.start(grid, arrays, num_rounds=settings.num_server_rounds - offset,
                            timeout=settings.phase_timeout,
                            train_config=ConfigRecord({EPOCHS: settings.local_epochs, ROUND_OFFSET: offset}),
                            evaluate_fn=evaluate_fn)
    return result.arrays, run.keys


def _initial(run: _Run, arrays: ArrayRecord) -> dict[str, float] | None:
    evaluation = run.evaluate(0, arrays)
    return None if evaluation is None else {"accuracy": float(evaluation["accuracy"]), "loss": float(evaluation["loss"])}


def _final_evaluation(settings: RunSettings, grid: MeteredGrid, run: _Run, arrays: ArrayRecord,
                      keys: dict[int, str]) -> dict[str, Any]:
    """The final global model's accuracy and, per robot, its own last local model's accuracy."""
    evaluation = run.evaluate(settings.num_server_rounds, arrays) or run.federated_evaluate(arrays)
    final: dict[str, Any] = {
        "accuracy": float(evaluation["accuracy"]) if evaluation else float("nan"),
        "loss": float(evaluation["loss"]) if evaluation else float("nan"),
    }
    if settings.evaluate_robots:
        per_robot = evaluate_robots(grid, keys, settings.phase_timeout, ConfigRecord({"model": "local"}))
        final["per-robot-accuracy"] = {
            k: (float(v["accuracy"]) if isinstance(v, MetricRecord) else None) for k, v in sorted(
                per_robot.items(), key=lambda kv: (len(kv[0]), kv[0]))
        }
        failed = {k: v for k, v in per_robot.items() if not isinstance(v, MetricRecord)}
        if failed:
            final["per-robot-failures"] = failed
    return final

"""Robots that fail during a run: errors, time-outs, NaN and malformed replies, too few robots.

Most tests run the real ServerApp and ClientApp in one process: ``server_app(grid, context)`` with
a :class:`strategies.LocalGrid` is a whole federation without Ray, fast and deterministic. Faults
come from the run config ``inject-fault`` (``mtf_grasp_app/federation/faults.py``) or from grids whose
robots go silent. One real simulation (marked slow) combines several faults in one ``flwr run``.

With ``partitioning = "quantity"`` and beta 0.8 the tiny synthetic set gives the top-level robots
by construction: robot 0 (group 0, 3) and robot 1 (group 1, 2); :func:`assert_layout` checks it.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from flwr.app import Array, ArrayRecord, Context, Message, MetricRecord, RecordDict

from mtf_grasp_app.client_app import app as client_app
from mtf_grasp_app.data.loading import load_data
from mtf_grasp_app.federation.robot import new_model
from mtf_grasp_app.server_app import app as server_app
from mtf_grasp_app.settings import load_settings
from strategies import LocalGrid, MTFGrasp
from strategies.errors import NotEnoughUpdates
from tests.helpers import sgd_for_fednova, tiny_run_config
from tests.strategies import toy_app

N = 4
BASE_CONFIG: dict[str, Any] = tiny_run_config(N)


@pytest.fixture(autouse=True)
def _one_thread(monkeypatch):
    # The ClientApp sets torch's threads from MTF_GRASP_THREADS on every message.
    monkeypatch.setenv("MTF_GRASP_THREADS", "1")
    torch.set_num_threads(1)


# ---------------------------------------------------------------------------- helpers
def run_config(data_dir: Path, out: Path, name: str, **extra: Any) -> dict[str, Any]:
    """A small run config writing to ``out/name``; ``extra`` overrides (kebab-case keys).

    FedNova strategies train with SGD (the settings refuse them with Adam).
    """
    return {**BASE_CONFIG, **sgd_for_fednova(extra.get("strategy", "")), "data-dir": str(data_dir),
              "output-dir": str(out), "run-name": name, **extra}


def node_configs(n: int = N, first_id: int = 100, step: int = 11) -> dict[int, dict[str, object]]:
    """Node id -> node config of ``n`` simulated robots (partition ``p`` on node ``first_id + step*p``)."""
    return {first_id + step * p: {"partition-id": p, "num-partitions": n} for p in range(n)}


def node_of(partition: int, first_id: int = 100, step: int = 11) -> int:
    return first_id + step * partition


def serve(config: Mapping[str, Any], grid: LocalGrid | None = None) -> LocalGrid:
    """Run the ServerApp to its end on ``grid`` (default: N robots of the real ClientApp)."""
    grid = grid if grid is not None else LocalGrid(client_app, node_configs(), config)
    context = Context(run_id=1, node_id=0, node_config={}, state=RecordDict(), run_config=dict(config))
    server_app(grid, context)
    return grid


def results(config: Mapping[str, Any]) -> dict[str, Any]:
    return json.loads((Path(config["output-dir"]) / config["run-name"] / "results.json").read_text())


def final_model(config: Mapping[str, Any]) -> dict[str, torch.Tensor]:
    path = Path(config["output-dir"]) / config["run-name"] / "model.pt"
    return torch.load(path, map_location="cpu", weights_only=False)["state_dict"]


def assert_layout(res: dict[str, Any]) -> None:
    """The tiers and groups every fault below is planned against."""
    rows = {r["partition-id"]: (r["tier"], r["group"]) for r in res["ranking"]}
    assert rows == {0: ("top", "0"), 1: ("top", "1"), 2: ("low", "1"), 3: ("low", "0")}


def group_of(entry: dict[str, Any], top: str) -> dict[str, Any]:
    (group,) = [g for g in entry["groups"] if g["top"] == top]
    return group


def sent(grid: LocalGrid, node: int, message_type: str, server_round: int) -> list[Message]:
    """Messages of one type the server sent to ``node`` in ``server_round``."""
    return [m for m in grid.delivered + list(grid._queued.values())
            if m.metadata.dst_node_id == node and m.metadata.message_type == message_type
            and int(m.content["config"]["server-round"]) == server_round]


class SilentGrid(LocalGrid):
    """A LocalGrid whose robots stay silent (never answer) on chosen training messages.

    ``silent`` maps a partition id to the number of its training messages, from the first one
    on, that go unanswered; afterwards the robot answers again.
    """

    def __init__(self, config: Mapping[str, Any], silent: Mapping[int, int]) -> None:
        super().__init__(client_app, node_configs(), config)
        self.remaining = {node_of(p): count for p, count in silent.items()}

    def push_messages(self, messages: Iterable[Message]) -> Iterable[str]:
        messages = list(messages)
        for message in messages:
            node = message.metadata.dst_node_id
            if message.metadata.message_type.startswith("train") and node in self.remaining:
                if self.remaining[node] > 0:
                    self.remaining[node] -= 1
                    self.offline.add(node)
                else:
                    self.offline.discard(node)
        return super().push_messages(messages)


# ---------------------------------------------------------------------------- robot faults
@pytest.mark.slow
def test_low_level_robot_error_is_left_out_and_recorded(tiny_synthetic, tmp_path):
    config = run_config(tiny_synthetic, tmp_path, "low-error", **{"inject-fault": "3:1:error"})
    serve(config)
    res = results(config)
    assert_layout(res)
    assert res["status"] == "completed"
    first, second = res["rounds"]
    assert list(first["failures"]) == ["3"]
    assert "injected fault: robot 3 fails" in first["failures"]["3"]
    assert first["updates"] == N - 1 and first["attempts"] == 1
    group = group_of(first, "0")
    assert group["updates"] == ["0"] and group["aggregated-by"] == "top-level robot"
    # the group's weights renormalise over the robots that replied: robot 0's samples only
    samples = {r["partition-id"]: r["num-examples"] for r in res["ranking"]}
    assert group["num-examples"] == samples[0]
    assert group_of(first, "1")["num-examples"] == samples[1] + samples[2]
    # robot 3 is back in round 2
    assert second["failures"] == {} and second["updates"] == N
    assert group_of(second, "0")["num-examples"] == samples[0] + samples[3]


@pytest.mark.slow
def test_top_level_error_group_trains_from_global_model_on_the_server(tiny_synthetic, tmp_path):
    config = run_config(tiny_synthetic, tmp_path, "top-error", **{"inject-fault": "1:1:error:train.top"})
    grid = serve(config)
    res = results(config)
    assert_layout(res)
    assert res["status"] == "completed"
    first, second = res["rounds"]
    assert list(first["failures"]) == ["1"] and "injected fault" in first["failures"]["1"]
    group = group_of(first, "1")
    assert group["aggregated-by"] == "server" and group["updates"] == ["2"]
    assert group_of(first, "0")["aggregated-by"] == "top-level robot"
    # robot 2 trained from the global model (round 1: the initial model), not from a seed
    initial = new_model(load_settings(config)).state_dict()
    (member_message,) = sent(grid, node_of(2), "train", 1)
    for key, tensor in initial.items():
        assert np.array_equal(member_message.content["arrays"][key].numpy(), tensor.numpy()), key
    # the failed relay got nothing else that round
    assert sent(grid, node_of(1), "train.group", 1) == [] and sent(grid, node_of(1), "train.aggregate", 1) == []
    # the ranking is kept: round 2 has the same tiers and groups, relayed normally
    assert second["failures"] == {}
    assert [(g["top"], g["members"], g["aggregated-by"]) for g in second["groups"]] == [
        ("0", ["3"], "top-level robot"), ("1", ["2"], "top-level robot")]


@pytest.mark.slow
def test_nan_reply_is_rejected_not_aggregated(tiny_synthetic, tmp_path):
    config = run_config(tiny_synthetic, tmp_path, "nan", **{"inject-fault": "2:1:nan"})
    serve(config)
    res = results(config)
    first, second = res["rounds"]
    assert list(first["failures"]) == ["2"] and "holds NaN or Inf" in first["failures"]["2"]
    assert first["updates"] == N - 1 and second["updates"] == N
    assert all(torch.isfinite(t).all() for t in final_model(config).values() if t.is_floating_point())
    assert np.isfinite(first["loss"]) and np.isfinite(res["final"]["loss"])
    # the server scored the final model on the whole held-out split, and says on how many images
    assert res["final"]["test-images"] == len(load_data(load_settings(config).data).test) == 3


def test_nan_from_a_relay_falls_back_to_server_aggregation(tiny_synthetic, tmp_path):
    # Robot 0 poisons its own continued model: its group aggregate is NaN and is rejected; the
    # server aggregates the group from its member's update instead.
    config = run_config(tiny_synthetic, tmp_path, "nan-relay", **{"inject-fault": "0:1:nan:train.group",
                                                                  "num-server-rounds": 1})
    serve(config)
    (first,) = results(config)["rounds"]
    assert list(first["failures"]) == ["0"] and "NaN" in first["failures"]["0"]
    group = group_of(first, "0")
    assert group["aggregated-by"] == "server" and group["updates"] == ["3"]


def test_group_without_any_reply_is_skipped(tiny_synthetic, tmp_path):
    config = run_config(tiny_synthetic, tmp_path, "skipped", **{
        "inject-fault": "1:1:error:train.top,2:1:error", "num-server-rounds": 1})
    serve(config)
    res = results(config)
    assert res["status"] == "completed"
    (first,) = res["rounds"]
    assert sorted(first["failures"]) == ["1", "2"]
    assert group_of(first, "1")["skipped"] is True and group_of(first, "1")["updates"] == []
    assert group_of(first, "0")["skipped"] is False and first["updates"] == 2


@pytest.mark.slow
def test_silent_robot_times_out_and_comes_back(tiny_synthetic, tmp_path):
    config = run_config(tiny_synthetic, tmp_path, "silent", **{"phase-timeout": 1.0})
    serve(config, SilentGrid(config, {3: 1}))  # robot 3 ignores its round-1 training message
    first, second = results(config)["rounds"]
    assert first["failures"] == {"3": "no reply within 1s"}
    assert group_of(first, "0")["updates"] == ["0"]
    assert second["failures"] == {} and second["updates"] == N


@pytest.mark.slow
def test_round_short_of_min_updates_is_retried(tiny_synthetic, tmp_path):
    config = run_config(tiny_synthetic, tmp_path, "retry", **{"phase-timeout": 1.0, "min-updates": N,
                                                              "num-server-rounds": 1})
    serve(config, SilentGrid(config, {2: 1}))  # silent on the first attempt only
    (first,) = results(config)["rounds"]
    assert first["attempts"] == 2 and first["updates"] == N and first["failures"] == {}
    assert first["failed-attempts"] == [{"updates": N - 1, "failures": {"2": "no reply within 1s"}}]


@pytest.mark.slow
def test_round_that_stays_short_stops_the_run_and_keeps_finished_rounds(tiny_synthetic, tmp_path):
    config = run_config(tiny_synthetic, tmp_path, "short", **{"min-updates": N, "inject-fault": "3:2:error"})
    with pytest.raises(NotEnoughUpdates, match="round 2: fewer than min-updates=4 usable updates after 2 attempts"):
        serve(config)
    res = results(config)
    assert res["status"] == "failed" and "NotEnoughUpdates" in res["final"]["error"]
    assert [r["round"] for r in res["rounds"]] == [1]
    # nothing is lost: the run resumes from round 1's checkpoint once the robot is fixed
    resumed = {**config, "inject-fault": "", "resume-from": str(tmp_path / "short")}
    serve(resumed)
    res = results(config)
    assert res["status"] == "completed" and res["resumed-after-round"] == 1
    assert [r["round"] for r in res["rounds"]] == [1, 2] and res["rounds"][1]["updates"] == N


def test_fewer_robots_than_min_robots_is_a_clear_stop(tiny_synthetic, tmp_path):
    config = run_config(tiny_synthetic, tmp_path, "absent", **{"node-timeout": 1.0})
    grid = LocalGrid(client_app, node_configs(), config)
    grid.offline.add(node_of(3))  # never connects
    with pytest.raises(TimeoutError, match="only 3 of the 4 required nodes connected within 1s"):
        serve(config, grid)
    res = results(config)
    assert res["status"] == "failed" and res["rounds"] == [] and "TimeoutError" in res["final"]["error"]
    assert grid.delivered == []  # no robot was asked anything


@pytest.mark.slow
@pytest.mark.parametrize("strategy", ["fedavg", "fednova"])
def test_vanilla_strategies_screen_and_record_failures(tiny_synthetic, tmp_path, strategy):
    config = run_config(tiny_synthetic, tmp_path, strategy, strategy=strategy, **{
        "inject-fault": "2:1:nan,3:1:error", "num-server-rounds": 2})
    grid = serve(config)
    res = results(config)
    first, second = res["rounds"]
    assert sorted(first["failures"]) == ["2", "3"]
    assert "holds NaN or Inf" in first["failures"]["2"] and "injected fault" in first["failures"]["3"]
    assert first["updates"] == 2 and second["updates"] == N and second["failures"] == {}
    assert all(torch.isfinite(t).all() for t in final_model(config).values() if t.is_floating_point())
    # every round went to every ranked robot (no node sampling)
    for server_round in (1, 2):
        assert all(len(sent(grid, node_of(p), "train", server_round)) == 1 for p in range(N))


def test_vanilla_strategy_stops_when_short_of_min_updates(tiny_synthetic, tmp_path):
    config = run_config(tiny_synthetic, tmp_path, "vanilla-short", strategy="fedavg", **{
        "min-updates": N, "phase-timeout": 1.0, "num-server-rounds": 1})
    with pytest.raises(NotEnoughUpdates, match=r"round 1: 3 usable updates, fewer than min-updates=4; "
                                               r"failures: \{'1': 'no reply within 1s'\}"):
        serve(config, SilentGrid(config, {1: 1}))
    assert results(config)["status"] == "failed"


# ---------------------------------------------------------------------------- malformed replies
def corrupting_app(kinds: Mapping[int, str]):
    """The toy ClientApp, with the training replies of chosen robots corrupted."""
    inner = toy_app.make_app(relay=False)

    def app(message: Message, context: Context) -> Message:
        reply = inner(message, context)
        kind = kinds.get(int(context.node_config["partition-id"]))
        if kind is None or message.metadata.message_type != "train":
            return reply
        arrays = reply.content["arrays"]
        if kind == "keys":
            arrays = ArrayRecord({"w": arrays["w"], "extra": arrays["b"]})
        elif kind == "shape":
            arrays = ArrayRecord({"w": Array(np.zeros(4, np.float32)), "b": arrays["b"]})
        elif kind == "dtype":
            arrays = ArrayRecord({"w": Array(arrays["w"].numpy().astype(np.float64)), "b": arrays["b"]})
        elif kind == "inf":
            arrays = ArrayRecord({"w": Array(np.full(3, np.inf, np.float32)), "b": arrays["b"]})
        elif kind == "no-metrics":
            return Message(RecordDict({"arrays": arrays}), reply_to=message)
        return Message(RecordDict({"arrays": arrays, "metrics": reply.content["metrics"]}), reply_to=message)

    return app


def test_malformed_updates_are_rejected_and_counted():
    # robots 0 and 1 are the top-level robots; one robot of each tier (1, 6) stays sound, since a
    # round in which a whole tier's updates were lost does not count
    kinds = {0: "keys", 2: "shape", 3: "dtype", 4: "inf", 5: "no-metrics"}
    nodes = {5000 + 37 * p: {"partition-id": p, "num-partitions": 7} for p in range(7)}
    strategy = MTFGrasp(num_top=2, relay="server", min_nodes=7)
    result = strategy.start(LocalGrid(corrupting_app(kinds), nodes), toy_app.initial_arrays(), num_rounds=1,
                            timeout=30)
    failures = strategy.history[0].to_dict()["failures"]
    assert set(failures) == {"0", "2", "3", "4", "5"}
    assert failures["0"] == "wrong keys (missing ['b'], unexpected ['extra'])"
    assert failures["2"] == "array 'w' has shape (4,), expected (3,)"
    assert failures["3"] == "array 'w' has dtype float64, expected float32"
    assert failures["4"] == "array 'w' holds NaN or Inf"
    assert failures["5"] == "expected exactly one MetricRecord, got 0"
    assert strategy.history[0].num_updates == 2
    assert np.isfinite(result.arrays["w"].numpy()).all()


# ---------------------------------------------------------------------------- robots without data
def with_empty_robot(inner):
    """The toy app plus robots (node config ``empty``) that hold no samples and report so."""

    def app(message: Message, context: Context) -> Message:
        if not context.node_config.get("empty"):
            return inner(message, context)
        if message.metadata.message_type == "query":
            metrics = MetricRecord({"num-examples": 0, "dds": 0.0,
                                    "partition-id": int(context.node_config["partition-id"])})
            return Message(RecordDict({"metrics": metrics}), reply_to=message)
        # nothing to train on: the model comes back unchanged, with no samples and no steps
        metrics = MetricRecord({"num-examples": 0, "num-steps": 0, "normaliser": 0.0})
        return Message(RecordDict({"arrays": message.content["arrays"], "metrics": metrics}), reply_to=message)

    return app


@pytest.mark.parametrize("aggregation", ["fedavg", "fednova"])
def test_robot_without_samples_ranks_last_and_weighs_nothing(caplog, aggregation):
    def run(with_empty: bool):
        nodes = {5000 + 37 * p: {"partition-id": p, "num-partitions": 7} for p in range(7)}
        if with_empty:
            nodes[9999] = {"partition-id": 7, "empty": True}
        strategy = MTFGrasp(num_top=2, relay="server", aggregation=aggregation, min_nodes=len(nodes))
        result = strategy.start(LocalGrid(with_empty_robot(toy_app.make_app(relay=False)), nodes),
                                toy_app.initial_arrays(), num_rounds=2, timeout=30)
        return strategy, result

    with caplog.at_level(logging.WARNING):
        strategy, result = run(with_empty=True)
    assert "Robot 7 reports no training samples (DDS 0, DQS 0)" in caplog.text
    empty = strategy.ranking.robot(9999)
    assert (empty.dds, empty.dqs, empty.importance, empty.tier, empty.rank) == (0.0, 0.0, 0.0, "low", 7)
    assert all(o.to_dict()["failures"] == {} for o in strategy.history)
    _, without = run(with_empty=False)
    for key in ("w", "b"):
        assert np.array_equal(result.arrays[key].numpy(), without.arrays[key].numpy())


# ---------------------------------------------------------------------------- error reasons
@pytest.mark.parametrize("reason, expected", [
    ("RuntimeError: disk full", "RuntimeError: disk full"),  # LocalGrid
    ("<class 'RuntimeError'>:<'disk full'>", "RuntimeError: disk full"),  # a SuperNode
    (("<class 'ray.exceptions.RayTaskError(ClientAppException)'>:<'ray::ClientAppActor.run()\n  File \"x.py\", "
      "line 1\nflwr.clientapp.client_app.ClientAppException: \nException ClientAppException occurred. "
      "Message: disk full'>"), "disk full"),  # the simulation engine, traceback and all
])
def test_error_reasons_are_kept_short(reason, expected):
    from flwr.app import Error

    from strategies.replies import error_reason

    LocalGrid(client_app, {})  # gives messages built here a task identity
    query = Message(RecordDict(), dst_node_id=1, message_type="train")
    assert error_reason(Message(Error(code=2, reason=reason), reply_to=query)) == expected


# ---------------------------------------------------------------------------- one real simulation
@pytest.mark.slow
def test_simulation_with_several_faults_finishes_and_records_each(tiny_synthetic, tmp_path):
    """A real ``flwr run`` (Ray simulation engine) with four faults in two rounds.

    Round 1: low-level robot 3 errors, low-level robot 4 replies NaN. Round 2: top-level robot 1
    errors in ``train.top`` (its group trains from the global model, aggregated on the server),
    low-level robot 2 sleeps 12 s, past an 8 s phase-timeout.
    """
    from mtf_grasp_app.commands.simulate import simulate
    from mtf_grasp_app.grasp.models import build_model
    from mtf_grasp_app.settings import RunSettings

    config = {
        "data-dir": str(tiny_synthetic), "output-dir": str(tmp_path), "run-name": "faults",
        "num-server-rounds": 2, "top-epochs": 1, "low-epochs": 1, "image-size": 32, "min-robots": 5,
        "evaluate-robots": False, "phase-timeout": 8.0,
        "inject-fault": "3:1:error,4:1:nan,1:2:error:train.top,2:2:sleep=12:train",
    }
    status, _ = simulate(config, num_robots=5, work_dir=tmp_path / "flower")
    assert status == "finished:completed"
    res = json.loads((tmp_path / "faults" / "results.json").read_text())
    assert res["status"] == "completed"
    tiers = {r["partition-id"]: r["tier"] for r in res["ranking"]}
    assert tiers == {0: "top", 1: "top", 2: "low", 3: "low", 4: "low"}
    first, second = res["rounds"]
    first_array = next(iter(build_model(RunSettings().model).state_dict()))  # the default model's
    assert first["failures"] == {"3": "error reply: injected fault: robot 3 fails (inject-fault)",
                                 "4": f"array {first_array!r} holds NaN or Inf"}
    assert first["updates"] == 3
    assert second["failures"] == {"1": "error reply: injected fault: robot 1 fails (inject-fault)",
                                  "2": "no reply within 8s"}
    assert second["updates"] == 3
    group = group_of(second, "1")
    assert group["aggregated-by"] == "server" and "1" not in group["updates"]
    assert all(r["aggregated-by"] == "top-level robot" for r in first["groups"])
    assert np.isfinite(res["final"]["loss"])


@pytest.mark.slow
def test_server_without_data_evaluates_on_the_robots(tiny_synthetic, tmp_path):
    # Deployment: the robots read their own folders (node config data-dir); the server names no
    # dataset that exists on it and asks the robots to evaluate each round's global model.
    config = run_config(tmp_path / "not-on-the-server", tmp_path, "robots-eval", **{"evaluation": "robots"})
    nodes = {node_of(p): {"partition-id": p, "data-dir": str(tiny_synthetic)} for p in range(N)}
    grid = serve(config, LocalGrid(client_app, nodes, config))
    res = results(config)
    assert res["status"] == "completed" and res["initial"] is None
    assert all(0.0 <= r["accuracy"] <= 1.0 for r in res["rounds"])
    evaluations = [m for m in grid.delivered if m.metadata.message_type == "evaluate"]
    assert len(evaluations) >= N * len(res["rounds"])  # every round, every robot
    assert np.isfinite(res["final"]["accuracy"])


def test_server_with_evaluation_on_the_server_checks_its_dataset(tmp_path):
    with pytest.raises(ValueError, match="data-dir"):
        load_settings({"data-dir": str(tmp_path / "missing")})
    # robots do not check the server's paths
    assert load_settings({"data-dir": str(tmp_path / "missing")}, check_paths=False).data_dir

"""Checkpoints, resume and reproducibility, for all four strategies, in process.

A run interrupted after round k and resumed from its ``checkpoint.pt`` must end with the same
final model, bit for bit, and the same accuracy figures as an uninterrupted run with the same
seed; two runs with the same seed must agree exactly. The resumed run and the repeat get other
node ids, as robots do when they reconnect: nothing may depend on node ids or arrival order.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import torch

from mtf_grasp_app.client_app import app as client_app
from mtf_grasp_app.federation.results import CHECKPOINT_VERSION, load_checkpoint
from strategies import LocalGrid
from tests.federation.test_reliability import final_model, node_configs, results, run_config, serve

ROUNDS = 3
INTERRUPTED_AFTER = 1


@pytest.fixture(autouse=True)
def _one_thread(monkeypatch):
    monkeypatch.setenv("MTF_GRASP_THREADS", "1")
    torch.set_num_threads(1)


def figures(res: dict[str, Any]) -> list[tuple[Any, ...]]:
    """What must not change between equivalent runs: per-round results and the final ones."""
    rounds = [(r["round"], r["accuracy"], r["loss"], r["updates"], r["failures"]) for r in res["rounds"]]
    final = res["final"]
    return [*rounds, (final["accuracy"], final["loss"], final.get("per-robot-accuracy"))]


def robot_rounds(grid: LocalGrid) -> set[int]:
    """Rounds the robots trained for (server round plus the offset of a resumed vanilla run)."""
    return {int(m.content["config"]["server-round"]) + int(m.content["config"].get("round-offset", 0))
            for m in grid.delivered if m.metadata.message_type.startswith("train")}


def run(config: dict[str, Any], first_id: int) -> LocalGrid:
    return serve(config, LocalGrid(client_app, node_configs(first_id=first_id, step=7), config))


@pytest.mark.slow
@pytest.mark.parametrize("strategy", ["mtf-avg", "mtf-nova", "fedavg", "fednova"])
def test_interrupted_then_resumed_run_equals_uninterrupted_run(tiny_synthetic, tmp_path, strategy):
    common = {"strategy": strategy, "evaluate-robots": True, "num-server-rounds": ROUNDS}
    full = run_config(tiny_synthetic, tmp_path, "full", **common)
    run(full, first_id=100)

    part = run_config(tiny_synthetic, tmp_path, "part", **{**common, "num-server-rounds": INTERRUPTED_AFTER})
    run(part, first_id=300)
    checkpoint = load_checkpoint(tmp_path / "part" / "checkpoint.pt")
    assert checkpoint["round"] == INTERRUPTED_AFTER
    assert [r["round"] for r in checkpoint["results"]["rounds"]] == [1]
    assert bool(checkpoint["results"].get("strategy-ranking")) == strategy.startswith("mtf")

    resumed = {**part, "num-server-rounds": ROUNDS, "resume-from": str(tmp_path / "part" / "checkpoint.pt")}
    grid = run(resumed, first_id=500)  # new node ids: the ranking is re-mapped by robot key
    assert robot_rounds(grid) == {2, 3}  # robots draw the seeds of rounds 2 and 3, not 1 and 2

    res_full, res_resumed = results(full), results(resumed)
    assert res_resumed["status"] == "completed" and res_resumed["resumed-after-round"] == INTERRUPTED_AFTER
    assert figures(res_resumed) == figures(res_full)
    assert res_resumed["ranking"] == res_full["ranking"]
    model_full, model_resumed = final_model(full), final_model(resumed)
    assert list(model_full) == list(model_resumed)
    for key, tensor in model_full.items():
        assert torch.equal(tensor, model_resumed[key]), key


@pytest.mark.slow
@pytest.mark.parametrize("strategy", ["mtf-avg", "mtf-nova", "fedavg", "fednova"])
def test_same_seed_gives_identical_results(tiny_synthetic, tmp_path, strategy):
    first = run_config(tiny_synthetic, tmp_path, "first", strategy=strategy, **{"num-server-rounds": 2})
    second = {**first, "run-name": "second"}
    run(first, first_id=100)
    run(second, first_id=700)
    assert figures(results(first)) == figures(results(second))
    assert results(first)["initial"] == results(second)["initial"]
    a, b = final_model(first), final_model(second)
    assert all(torch.equal(a[key], b[key]) for key in a)
    # and another seed really gives another model
    other = {**first, "run-name": "other", "seed": 4}
    run(other, first_id=100)
    c = final_model(other)
    assert not all(torch.equal(a[key], c[key]) for key in a)


@pytest.mark.slow
def test_resume_of_a_finished_run_only_evaluates(tiny_synthetic, tmp_path):
    config = run_config(tiny_synthetic, tmp_path, "done", **{"num-server-rounds": 1})
    run(config, first_id=100)
    before = final_model(config)
    grid = run({**config, "resume-from": str(Path(tmp_path) / "done")}, first_id=100)
    # no training: the ranking query, and the final model delivered again (robots that missed it get it)
    assert {m.metadata.message_type for m in grid.delivered} == {"query", "evaluate.final"}
    res = results(config)
    assert res["status"] == "completed" and [r["round"] for r in res["rounds"]] == [1]
    after = final_model(config)
    assert all(torch.equal(before[key], after[key]) for key in before)


def test_checkpoint_holds_only_tensors_and_plain_values(tiny_synthetic, tmp_path):
    config = run_config(tiny_synthetic, tmp_path, "plain", strategy="mtf-avg", **{"num-server-rounds": 1})
    run(config, first_id=100)
    path = tmp_path / "plain" / "checkpoint.pt"
    raw = torch.load(path, map_location="cpu", weights_only=True)  # a bare safe load reads it
    assert raw["version"] == CHECKPOINT_VERSION and isinstance(raw["results"], str)
    assert load_checkpoint(path)["results"] == results(config) | {"status": "running", "final": None}


class _WritesAMarker:
    """Unpickling this runs ``open(marker, "w")``: what a tampered checkpoint would do."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


def test_a_checkpoint_with_a_pickled_callable_is_refused_naming_the_file(tiny_synthetic, tmp_path):
    marker = tmp_path / "was-run"
    evil = tmp_path / "evil" / "checkpoint.pt"
    evil.parent.mkdir()
    torch.save({"version": CHECKPOINT_VERSION, "round": 1, "state_dict": {}, "results": _WritesAMarker(marker)},
               evil)
    with pytest.raises(ValueError, match=r"evil/checkpoint.pt: refused: it holds Python objects"):
        load_checkpoint(evil.parent)
    # the ServerApp stops on it before any robot is asked anything
    config = {**run_config(tiny_synthetic, tmp_path, "evil"), "resume-from": str(evil)}
    grid = LocalGrid(client_app, node_configs(), config)
    with pytest.raises(ValueError, match="evil/checkpoint.pt"):
        serve(config, grid)
    assert not grid.delivered
    assert not marker.exists()


def test_corrupt_or_foreign_checkpoints_name_the_file(tmp_path):
    truncated = tmp_path / "truncated.pt"
    torch.save({"version": CHECKPOINT_VERSION, "round": 1, "state_dict": {"w": torch.zeros(100)}, "results": "{}"},
               truncated)
    truncated.write_bytes(truncated.read_bytes()[:200])
    with pytest.raises(ValueError, match="truncated.pt: not a readable checkpoint"):
        load_checkpoint(truncated)
    (tmp_path / "empty.pt").write_bytes(b"")
    with pytest.raises(ValueError, match="empty.pt: not a readable checkpoint"):
        load_checkpoint(tmp_path / "empty.pt")
    torch.save({"version": CHECKPOINT_VERSION, "round": 1, "state_dict": {}, "results": "{not json"},
               tmp_path / "bad-json.pt")
    with pytest.raises(ValueError, match="bad-json.pt: its results are not valid JSON"):
        load_checkpoint(tmp_path / "bad-json.pt")
    torch.save({"weights": torch.zeros(1)}, tmp_path / "model.pt")
    with pytest.raises(ValueError, match="model.pt is not a checkpoint"):
        load_checkpoint(tmp_path / "model.pt")
    with pytest.raises(FileNotFoundError, match="nowhere"):
        load_checkpoint(tmp_path / "nowhere")


def test_a_version_1_checkpoint_of_plain_values_still_resumes(tmp_path):
    # version 1 pickled the results dict itself; one of plain values passes the safe load
    previous = {"rounds": [{"round": 1, "accuracy": 0.5}], "ranking": [], "initial": None}
    torch.save({"version": 1, "round": 1, "state_dict": {"w": torch.ones(2)}, "results": previous},
               tmp_path / "checkpoint.pt")
    checkpoint = load_checkpoint(tmp_path)
    assert checkpoint["results"] == previous and checkpoint["round"] == 1

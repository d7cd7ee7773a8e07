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
from mtf_grasp_app.federation.results import load_checkpoint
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


def test_resume_of_a_finished_run_only_evaluates(tiny_synthetic, tmp_path):
    config = run_config(tiny_synthetic, tmp_path, "done", **{"num-server-rounds": 1})
    run(config, first_id=100)
    before = final_model(config)
    grid = run({**config, "resume-from": str(Path(tmp_path) / "done")}, first_id=100)
    assert {m.metadata.message_type for m in grid.delivered} == {"query"}
    res = results(config)
    assert res["status"] == "completed" and [r["round"] for r in res["rounds"]] == [1]
    after = final_model(config)
    assert all(torch.equal(before[key], after[key]) for key in before)

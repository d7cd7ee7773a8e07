"""results.json's per-round timeline from the real ServerApp and ClientApp (in process, LocalGrid)."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import pytest
import torch
from flwr.app import Context, RecordDict

from mtf_grasp_app.client_app import app as client_app
from mtf_grasp_app.server_app import app as server_app
from strategies import LocalGrid

NUM_ROBOTS = 5
CONFIG: dict[str, Any] = {
    "image-size": 32, "batch-size": 8, "num-top": 2, "top-epochs": 1, "low-epochs": 1, "local-epochs": 1,
    "min-robots": NUM_ROBOTS, "node-timeout": 5.0, "phase-timeout": 60.0, "evaluate-robots": False,
    "num-server-rounds": 2,
}


@pytest.fixture(autouse=True)
def _one_thread(monkeypatch):
    monkeypatch.setenv("MTF_GRASP_THREADS", "1")
    torch.set_num_threads(1)


def serve(data_dir: Path, out: Path, strategy: str) -> dict[str, Any]:
    config = {**CONFIG, "data-dir": str(data_dir), "output-dir": str(out), "run-name": strategy, "strategy": strategy}
    nodes = {500 + 7 * p: {"partition-id": p, "num-partitions": NUM_ROBOTS} for p in range(NUM_ROBOTS)}
    context = Context(run_id=1, node_id=0, node_config={}, state=RecordDict(), run_config=dict(config))
    server_app(LocalGrid(client_app, nodes, config), context)
    return json.loads((out / strategy / "results.json").read_text())


@pytest.mark.slow
@pytest.mark.parametrize("strategy", ["mtf-avg", "fedavg"])
def test_every_round_records_which_robot_trained_when_on_which_worker(tiny_synthetic, tmp_path, strategy):
    # Execute
    results = serve(tiny_synthetic, tmp_path, strategy)

    # Assert
    assert results["status"] == "completed"
    top = {row["partition-id"] for row in results["ranking"] if row["tier"] == "top"}
    if strategy == "mtf-avg":
        expected = sorted([(p, "top") for p in top] + [(p, "own") for p in top]
                          + [(p, "member") for p in range(NUM_ROBOTS) if p not in top])
    else:
        expected = [(p, "local") for p in range(NUM_ROBOTS)]
    ended = 0.0
    for entry in results["rounds"]:
        jobs = entry["timeline"]
        assert list(jobs[0]) == ["partition-id", "phase", "worker", "start", "end", "seconds"]
        assert sorted((j["partition-id"], j["phase"]) for j in jobs) == expected
        assert {j["worker"] for j in jobs} == {os.getpid()}  # in process: one worker, this one
        # in order, one after another (one worker), each round after the one before
        starts = [j["start"] for j in jobs]
        assert starts == sorted(starts) and starts[0] >= ended
        for j in jobs:
            assert j["start"] <= j["end"] and j["seconds"] == pytest.approx(j["end"] - j["start"], abs=2e-3)
        ended = max(j["end"] for j in jobs)

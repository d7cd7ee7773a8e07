"""``fednova-max-extrapolation`` reaches FedNova's step in the real ServerApp and ClientApp (in process)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import torch
from flwr.app import Context, RecordDict

from mtf_grasp_app.client_app import app as client_app
from mtf_grasp_app.server_app import app as server_app
from strategies import LocalGrid
from tests.helpers import sgd_for_fednova, tiny_run_config

NUM_ROBOTS = 5
CONFIG: dict[str, Any] = tiny_run_config(NUM_ROBOTS, **{"num-server-rounds": 1})


@pytest.fixture(autouse=True)
def _one_thread(monkeypatch):
    monkeypatch.setenv("MTF_GRASP_THREADS", "1")
    torch.set_num_threads(1)


def serve(data_dir: Path, out: Path, strategy: str, bound: float) -> tuple[dict[str, Any], dict, LocalGrid]:
    """One round of ``strategy``; results.json, the final state dict and the grid (its messages)."""
    name = f"{strategy}-{bound:g}"
    config = {**CONFIG, **sgd_for_fednova(strategy), "strategy": strategy, "fednova-max-extrapolation": bound,
              "data-dir": str(data_dir), "output-dir": str(out), "run-name": name}
    nodes = {500 + 7 * p: {"partition-id": p, "num-partitions": NUM_ROBOTS} for p in range(NUM_ROBOTS)}
    grid = LocalGrid(client_app, nodes, config)
    server_app(grid, Context(run_id=1, node_id=0, node_config={}, state=RecordDict(), run_config=dict(config)))
    results = json.loads((out / name / "results.json").read_text())
    model = torch.load(out / name / "model.pt", map_location="cpu", weights_only=True)["state_dict"]
    return results, model, grid


@pytest.mark.slow
@pytest.mark.parametrize("strategy", ["fednova", "mtf-nova"])
def test_the_bound_changes_fednovas_step_and_only_when_asked(strategy, tiny_synthetic, tmp_path):
    # Execute: the paper's step (0) and the strongest bound (1: the updates weigh 1x at most)
    paper, paper_model, paper_grid = serve(tiny_synthetic, tmp_path, strategy, 0.0)
    bounded, bounded_model, bounded_grid = serve(tiny_synthetic, tmp_path, strategy, 1.0)

    # Assert: both runs complete, record the key, and end at different models (beta = 0.8 makes
    # the step counts uneven, so the paper's step weighs the updates more than 1x)
    assert paper["status"] == bounded["status"] == "completed"
    assert (paper["config"]["fednova-max-extrapolation"], bounded["config"]["fednova-max-extrapolation"]) == (0, 1)
    assert any(not torch.equal(paper_model[k], bounded_model[k]) for k in paper_model)
    if strategy == "mtf-nova":  # the relays were told, and only when there is a bound
        aggregates = [m for m in bounded_grid.delivered if m.metadata.message_type == "train.aggregate"]
        assert aggregates and all(m.content["config"]["max-extrapolation"] == 1.0 for m in aggregates)
        assert all("max-extrapolation" not in m.content["config"]
                   for m in paper_grid.delivered if m.metadata.message_type == "train.aggregate")
        assert not bounded["rounds"][0]["failures"]

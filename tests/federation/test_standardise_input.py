"""``standardise-input`` reaches every model of a run: the robots', the server's and every model.pt."""

from __future__ import annotations

import json

import pytest
import torch
from flwr.app import Context, RecordDict

from mtf_grasp_app.client_app import app as client_app
from mtf_grasp_app.grasp.checkpoint import load_model
from mtf_grasp_app.grasp.models.common import StandardisedInput
from mtf_grasp_app.server_app import app as server_app
from strategies import LocalGrid
from strategies.protocol import ARRAYS_KEY
from tests.helpers import tiny_run_config

NUM_ROBOTS = 4


@pytest.fixture(autouse=True)
def _one_thread(monkeypatch):
    monkeypatch.setenv("MTF_GRASP_THREADS", "1")
    torch.set_num_threads(1)


def test_a_run_with_standardise_input_writes_models_that_standardise(tiny_synthetic, tmp_path):
    config = {**tiny_run_config(NUM_ROBOTS, **{"num-server-rounds": 1}), "standardise-input": True,
              "strategy": "mtf-avg", "data-dir": str(tiny_synthetic), "output-dir": str(tmp_path),
              "run-name": "standardised"}
    nodes = {800 + p: {"partition-id": p, "num-partitions": NUM_ROBOTS} for p in range(NUM_ROBOTS)}
    grid = LocalGrid(client_app, nodes, config)
    server_app(grid, Context(run_id=1, node_id=0, node_config={}, state=RecordDict(), run_config=dict(config)))

    run = tmp_path / "standardised"
    results = json.loads((run / "results.json").read_text())
    assert results["status"] == "completed" and not results["rounds"][0]["failures"]
    # the global model the robots were sent is the wrapped network: its weights travel under "network."
    sent = [m.content.array_records[ARRAYS_KEY] for m in grid.delivered if ARRAYS_KEY in m.content.array_records]
    assert sent and all(key.startswith("network.") for arrays in sent for key in arrays.keys())
    # the server's model.pt and every robot's delivered copy rebuild the standardising network
    delivered = sorted((run / "robots").glob("*/model.pt"))
    assert len(delivered) == NUM_ROBOTS
    for path in [run / "model.pt", *delivered]:
        model, meta = load_model(path)
        assert isinstance(model, StandardisedInput) and meta["standardise_input"] is True, path

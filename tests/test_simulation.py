"""A real `flwr run` in Flower's Ray-backed simulation engine, 7 simulated robots."""

from __future__ import annotations

import json
import os

import pytest

from mtf_grasp_app.commands.deploy_local import processes_of
from mtf_grasp_app.commands.simulate import simulate

pytestmark = pytest.mark.slow


def test_mtf_grasp_simulation_completes_and_records(tiny_synthetic, tmp_path):
    status, _ = simulate(
        {"data-dir": str(tiny_synthetic), "output-dir": str(tmp_path), "run-name": "sim",
         "num-server-rounds": 2, "top-epochs": 1, "low-epochs": 1, "image-size": 32, "min-robots": 7,
         "node-timeout": 600.0},  # the ranking query reaches seven robots two at a time; a loaded CI is slow
        num_robots=7, work_dir=tmp_path / "flower",
    )
    assert status == "finished:completed"
    results = json.loads((tmp_path / "sim" / "results.json").read_text())
    assert results["status"] == "completed"
    assert [r["round"] for r in results["rounds"]] == [1, 2]
    theta = results["model-bytes"]
    for entry in results["rounds"]:
        assert entry["bytes"]["logical"] == 2 * 7 * theta
        assert entry["bytes"]["physical"] == 3 * 7 * theta
        assert 0.0 <= entry["accuracy"] <= 1.0
        # the timeline: 2 top-level jobs, 2 own e_r jobs, 5 members, on the Ray actors (one CPU each)
        assert sorted(j["phase"] for j in entry["timeline"]) == ["member"] * 5 + ["own"] * 2 + ["top"] * 2
        workers = {j["worker"] for j in entry["timeline"]}
        assert 1 <= len(workers) <= min(7, os.cpu_count() or 1) and os.getpid() not in workers
        assert all(j["start"] <= j["end"] for j in entry["timeline"])
    tiers = [r["tier"] for r in results["ranking"]]
    assert tiers.count("top") == 2 and len(tiers) == 7
    assert set(results["final"]["per-robot-accuracy"]) == {str(i) for i in range(7)}
    assert (tmp_path / "sim" / "model.pt").is_file()
    # every robot holds the final model, saved in the run's folder (the robots share this disk)
    assert results["final"]["delivered"] == {str(i): str(tmp_path / "sim" / "robots" / str(i) / "model.pt")
                                             for i in range(7)}
    assert results["final"]["delivery-failures"] == {}
    assert all((tmp_path / "sim" / "robots" / str(i) / "model.pt").is_file() for i in range(7))
    # nothing this run started is left: every process carrying its FLWR_HOME has ended
    assert processes_of(tmp_path / "flower" / "flwr-home") == []

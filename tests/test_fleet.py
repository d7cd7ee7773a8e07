"""300 simulated robots through ``mtf-grasp simulate`` and the fleet profile (docs/fleet.md).

Kept as small as the fleet allows: the built-in synthetic set at 340 images (306 training samples,
one or two per robot, so iid partitioning), 32 px, 1 round of 1 epoch per tier, no per-robot
evaluation. About 3 minutes on 2 cores, most of it generating the images and the 300 robots'
messages.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import pytest

from mtf_grasp_app.commands import main
from mtf_grasp_app.commands.deploy_local import processes_of

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
N, J = 300, 30


def test_three_hundred_robots_complete_a_round(tmp_path: Path) -> None:
    overrides = ["num-top=30", "synthetic-images=340", 'partitioning="iid"', f'output-dir="{tmp_path}"',
                 'run-name="fleet"']
    argv = ["simulate", "--num-robots", str(N), "--work-dir", str(tmp_path / "flower"),
            "--run-config", str(REPO / "conf" / "fleet.toml")]
    for item in overrides:
        argv += ["--run-config", item]
    assert main(argv) == 0
    results_path = tmp_path / "fleet" / "results.json"
    results = json.loads(results_path.read_text())
    assert results["status"] == "completed"
    assert results["config"]["synthetic-images"] == 340
    # every robot ranked, j of them top-level, the rest in groups of equal data
    ranking = results["ranking"]
    assert sorted(r["partition-id"] for r in ranking) == list(range(N))
    assert Counter(r["tier"] for r in ranking) == {"top": J, "low": N - J}
    assert sum(r["num-examples"] for r in ranking) == 306 and min(r["num-examples"] for r in ranking) >= 1
    group_sizes = Counter(r["group"] for r in ranking)
    assert len(group_sizes) == J and set(group_sizes.values()) == {N // J}
    # the round: every robot's update is in the global model
    (entry,) = results["rounds"]
    assert entry["updates"] == N and entry["failures"] in ({}, [])
    assert 0.0 <= entry["accuracy"] <= 1.0
    # what a fleet writes stays proportionate: results.json and the Flower log grow by at most a
    # couple of kB and a few lines per robot
    assert results_path.stat().st_size < 2_000 * N
    log_lines = (tmp_path / "flower" / "flwr-run.log").read_text().count("\n")
    assert log_lines < 5 * N
    assert processes_of(tmp_path / "flower" / "flwr-home") == []

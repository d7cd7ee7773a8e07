"""examples/quickstart-mtf: MTFGrasp in a small Flower / PyTorch app, both relay modes.

In process on a LocalGrid (fast), and as a real ``flwr run`` in Flower's simulation engine (slow),
with the SuperLink started and stopped here by PID as tests/test_simulation.py does. Also: every
code block of docs/strategies.md is the example's own code.
"""

from __future__ import annotations

import json
import re
import sys
import tomllib
from pathlib import Path

import pytest
from flwr.app import Context, RecordDict

from mtf_grasp_app.commands.flwr_cli import flower_env, flwr_run, write_connection
from mtf_grasp_app.commands.processes import FlowerProcesses, free_port
from strategies.local_grid import LocalGrid
from tests.conftest import REPO_ROOT

EXAMPLE = REPO_ROOT / "examples" / "quickstart-mtf"
GUIDE = REPO_ROOT / "docs" / "strategies.md"
NUM_ROBOTS = 5


def example_config(**overrides: object) -> dict[str, object]:
    config = tomllib.loads((EXAMPLE / "pyproject.toml").read_text())["tool"]["flwr"]["app"]["config"]
    return {**config, **overrides}


def check_rounds(out: Path, relay: str, num_rounds: int) -> None:
    """Every round used every robot, the top-level robots included, aggregated where ``relay`` says."""
    rounds = json.loads((out / "rounds.json").read_text())
    assert [r["round"] for r in rounds] == list(range(1, num_rounds + 1))
    aggregated_by = "top-level robot" if relay == "client" else "server"
    for entry in rounds:
        assert entry["failures"] == {}
        assert len(entry["groups"]) == 2
        for group in entry["groups"]:
            assert group["top"] in group["updates"]  # the top-level robot's own update is in its group model
            assert sorted(group["updates"]) == sorted([group["top"], *group["members"]])
            assert group["aggregated-by"] == aggregated_by
        assert sum(len(g["updates"]) for g in entry["groups"]) == NUM_ROBOTS
    assert (out / "final_model.pt").is_file()


@pytest.fixture()
def example_modules(monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLE))
    yield
    for name in [m for m in sys.modules if m.startswith("quickstart_mtf")]:
        del sys.modules[name]


@pytest.mark.slow
@pytest.mark.parametrize("relay", ["server", "client"])
def test_example_in_process(example_modules, tmp_path, relay):
    # Prepare
    from quickstart_mtf.client_app import app as client_app
    from quickstart_mtf.server_app import app as server_app

    config = example_config(relay=relay, **{"output-dir": str(tmp_path), "num-server-rounds": 2})
    nodes = {100 + 7 * p: {"partition-id": p, "num-partitions": NUM_ROBOTS} for p in range(NUM_ROBOTS)}
    grid = LocalGrid(client_app, nodes, config)

    # Execute
    server_app(grid, Context(run_id=1, node_id=0, node_config={}, state=RecordDict(), run_config=config))

    # Assert
    check_rounds(tmp_path, relay, num_rounds=2)
    types = {m.metadata.message_type for m in grid.delivered}
    relay_types = {"train.top", "train.group", "train.aggregate"}
    assert types & relay_types == (relay_types if relay == "client" else set())


def python_blocks(markdown: str) -> list[str]:
    return re.findall(r"```python\n(.*?)```", markdown, flags=re.DOTALL)


def test_every_code_block_of_the_guide_is_the_example_code():
    # Prepare
    sources = "\n".join(p.read_text() for p in sorted((EXAMPLE / "quickstart_mtf").glob("*.py")))
    blocks = python_blocks(GUIDE.read_text())

    # Assert: verbatim, so the guide cannot drift from code that CI runs
    assert len(blocks) >= 5
    for block in blocks:
        assert block in sources, f"docs/strategies.md shows code that is not in the example:\n{block}"


@pytest.mark.slow
@pytest.mark.parametrize("relay", ["server", "client"])
def test_example_completes_in_flower_simulation(tmp_path, relay):
    """``flwr run examples/quickstart-mtf`` on a simulation SuperLink, 5 robots, 2 rounds."""
    # Prepare
    home, out = tmp_path / "flwr-home", tmp_path / "out"
    env = flower_env(home)
    port = free_port()
    write_connection(home, f"127.0.0.1:{port}")

    # Execute
    with FlowerProcesses(env, tmp_path) as processes:
        processes.superlink(port, simulation=True)
        _, status = flwr_run(env, app_dir=EXAMPLE,
                             run_config={"relay": relay, "output-dir": str(out), "num-server-rounds": 2},
                             federation_config={"num-supernodes": NUM_ROBOTS, "client-resources-num-cpus": 1},
                             log_path=tmp_path / "flwr-run.log", timeout=300)

    # Assert
    assert status == "finished:completed", (tmp_path / "flwr-run.log").read_text()[-3000:]
    check_rounds(out, relay, num_rounds=2)

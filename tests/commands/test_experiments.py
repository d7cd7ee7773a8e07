"""Experiment runner: the cells of every grid, skipping finished cells, restarting interrupted ones."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path

import pytest

from mtf_grasp_app.commands import experiments
from mtf_grasp_app.commands.experiments import (
    PAPER_LAMBDAS,
    PAPER_NUM_TOP,
    Cell,
    cell_state,
    grid_cells,
    load_profile,
    run_grid,
    select_cells,
)
from mtf_grasp_app.commands.processes import Interrupted
from mtf_grasp_app.settings import load_settings


def test_quantity_grid_is_table_ii():
    cells = grid_cells("quantity", 1)
    assert len(cells) == 16
    pairs = [(c.overrides["beta"], c.overrides["strategy"]) for c in cells]
    assert pairs == [(b, s) for b in (0.5, 0.6, 0.7, 0.8) for s in ("fedavg", "fednova", "mtf-avg", "mtf-nova")]
    assert all(c.overrides["partitioning"] == "quantity" and c.overrides["seed"] == 0 for c in cells)
    assert cells[0].name == "quantity-b0.5-fedavg-s0"
    assert len({c.name for c in cells}) == 16


def test_class_grid_is_table_iv():
    cells = grid_cells("class", 1)
    assert [c.name for c in cells] == [
        "iid-fedavg-s0", "iid-mtf-avg-s0",
        "class-a0.5-fedavg-s0", "class-a0.5-mtf-avg-s0",
        "class-a0.25-fedavg-s0", "class-a0.25-mtf-avg-s0",
        "class-a0.1-fedavg-s0", "class-a0.1-mtf-avg-s0",
        "class-a0-fedavg-s0", "class-a0-mtf-avg-s0",
    ]
    assert cells[0].overrides == {"strategy": "fedavg", "partitioning": "iid", "seed": 0}
    assert cells[-1].overrides == {"strategy": "mtf-avg", "partitioning": "class", "seed": 0, "alpha": 0.0}


def test_robots_grid_shares_the_quantity_cells():
    robots = grid_cells("robots", 2)
    assert [c.name for c in robots[:4]] == ["quantity-b0.5-fedavg-s0", "quantity-b0.5-mtf-avg-s0",
                                            "quantity-b0.8-fedavg-s0", "quantity-b0.8-mtf-avg-s0"]
    assert len(robots) == 8 and robots[4].name == "quantity-b0.5-fedavg-s1"
    quantity = {c.name for c in grid_cells("quantity", 2)}
    assert {c.name for c in robots} <= quantity


def test_topj_grid_sweeps_j_and_lambdas():
    cells = grid_cells("topj", [3])
    assert len(cells) == 9
    assert {(c.overrides.get("num-top", 2), c.overrides.get("lambda-dds", 0.5), c.overrides.get("lambda-dqs", 0.5))
            for c in cells} == {(j, a, b) for j in (1, 2, 3) for a, b in ((1.0, 0.0), (0.5, 0.5), (0.0, 1.0))}
    # the paper's own choice is the quantity grid's cell: one run, one name
    assert cells[4].name == "quantity-b0.8-mtf-avg-s3" and "num-top" not in cells[4].overrides
    assert cells[4].name in {c.name for c in grid_cells("quantity", [3])}
    defaults = load_settings({}, check_paths=False)
    assert (defaults.num_top, (defaults.lambda_dds, defaults.lambda_dqs)) == (PAPER_NUM_TOP, PAPER_LAMBDAS)
    assert all(c.overrides["strategy"] == "mtf-avg" and c.overrides["beta"] == 0.8 and c.overrides["seed"] == 3
               for c in cells)
    assert cells[0].name == "quantity-b0.8-j1-l1_0-mtf-avg-s3"


def test_seeds_are_outer_and_bad_grids_refused():
    cells = grid_cells("class", 3)
    assert [c.overrides["seed"] for c in cells] == [0] * 10 + [1] * 10 + [2] * 10
    with pytest.raises(ValueError, match="unknown grid 'table9'"):
        grid_cells("table9", 1)
    with pytest.raises(ValueError, match="at least one seed"):
        grid_cells("class", 0)


def test_select_cells_by_glob():
    cells = grid_cells("class", 1)
    assert [c.name for c in select_cells(cells, ["class-a0-*", "iid-fedavg-*"])] == [
        "iid-fedavg-s0", "class-a0-fedavg-s0", "class-a0-mtf-avg-s0"]
    assert select_cells(cells, []) == cells
    with pytest.raises(ValueError, match="match none"):
        select_cells(cells, ["quantity-*"])


def test_laptop_profile_keeps_the_paper_structure():
    profile = load_profile(experiments.DEFAULT_PROFILE)
    assert profile["num-server-rounds"] == 10
    assert profile["low-epochs"] == 3 * profile["top-epochs"]
    assert profile["local-epochs"] == profile["low-epochs"]
    # one optimiser for every algorithm, one that FedNova's normaliser is exact for
    assert profile["optimizer"] == "sgd" and load_settings({**profile, "strategy": "fednova"}).momentum == 0.9
    # the labels every grid of docs/experiments.md was measured on, not the built-in set's default
    assert profile["synthetic-version"] == 1 and load_settings(profile).data.builtin_version == 1
    assert load_profile("none") == {}
    with pytest.raises(FileNotFoundError, match="no file"):
        load_profile("/nonexistent/profile.toml")


@pytest.fixture(autouse=True)
def prepared(monkeypatch, request):
    """Record prepare_data calls instead of preprocessing a dataset (except in the real cell)."""
    calls: list[dict] = []
    if "slow" not in request.keywords:
        monkeypatch.setattr(experiments, "prepare_data", lambda config: calls.append(dict(config)))
    return calls


class FakeSimulate:
    """Stands in for mtf_grasp_app.commands.simulate.simulate: writes results.json as the ServerApp would."""

    def __init__(self, fail_on: set[str] | None = None) -> None:
        self.calls: list[dict] = []
        self.options: list[dict] = []
        self.fail_on = fail_on or set()

    def __call__(self, run_config, num_robots=7, cpus_per_robot=1, work_dir=None, **options):
        self.calls.append(dict(run_config))
        self.options.append({"num_robots": num_robots, "cpus_per_robot": cpus_per_robot, **options})
        folder = Path(run_config["output-dir"]) / run_config["run-name"]
        folder.mkdir(parents=True, exist_ok=True)
        failed = run_config["run-name"] in self.fail_on
        results = {"config": run_config, "status": "failed" if failed else "completed", "rounds": [],
                   "final": {"accuracy": 0.5}}
        (folder / "results.json").write_text(json.dumps(results))
        return ("finished:failed" if failed else "finished:completed"), Path(work_dir)


def test_run_grid_runs_every_cell_with_profile_and_overrides(tmp_path):
    fake = FakeSimulate()
    cells = grid_cells("robots", 1)
    rows = run_grid(cells, tmp_path, profile={"image-size": 32, "seed": 99}, extra={"data-dir": "/d"},
                    simulate_fn=fake)
    assert [r["outcome"] for r in rows] == ["completed"] * 4
    assert [c["run-name"] for c in fake.calls] == [c.name for c in cells]
    first = fake.calls[0]
    assert first["image-size"] == 32 and first["data-dir"] == "/d"
    assert first["seed"] == 0  # the cell's own keys win over the profile
    assert first["output-dir"] == str(tmp_path.resolve()) and first["min-robots"] == 7
    assert all(cell_state(tmp_path, c) == "completed" for c in cells)
    record = json.loads((tmp_path / cells[0].name / "cell.json").read_text())
    assert record["flower-status"] == "finished:completed"


def test_finished_cells_are_skipped_and_interrupted_ones_restart(tmp_path):
    cells = grid_cells("robots", 1)
    done, interrupted, empty = cells[0], cells[1], cells[2]
    run_grid([done], tmp_path, simulate_fn=FakeSimulate())
    # An interrupted run: results.json still "running", a stale checkpoint beside it.
    folder = tmp_path / interrupted.name
    folder.mkdir()
    (folder / "results.json").write_text(json.dumps({"config": {}, "status": "running"}))
    (folder / "checkpoint.pt").write_text("stale")
    (tmp_path / empty.name).mkdir()  # killed before results.json was written
    assert [cell_state(tmp_path, c) for c in cells] == ["completed", "interrupted", "interrupted", "pending"]

    fake = FakeSimulate()
    rows = run_grid(cells, tmp_path, simulate_fn=fake)
    assert [r["state"] for r in rows] == ["completed", "interrupted", "interrupted", "pending"]
    assert [r["outcome"] for r in rows] == ["skipped", "completed", "completed", "completed"]
    assert [c["run-name"] for c in fake.calls] == [interrupted.name, empty.name, cells[3].name]
    assert not (folder / "checkpoint.pt").exists()  # restarted from scratch

    again = FakeSimulate()
    assert [r["outcome"] for r in run_grid(cells, tmp_path, simulate_fn=again)] == ["skipped"] * 4
    assert again.calls == []


def test_data_is_prepared_once_before_pending_cells(tmp_path, prepared):
    cells = grid_cells("robots", 1)
    run_grid(cells, tmp_path, profile={"image-size": 32}, extra={"data-dir": "/d"}, simulate_fn=FakeSimulate())
    assert prepared == [{"image-size": 32, "data-dir": "/d"}]
    run_grid(cells, tmp_path, simulate_fn=FakeSimulate())  # nothing left to run: nothing prepared
    assert len(prepared) == 1


def test_failed_cell_is_reported_and_rerun_next_time(tmp_path):
    cells = grid_cells("robots", 1)[:2]
    rows = run_grid(cells, tmp_path, simulate_fn=FakeSimulate(fail_on={cells[0].name}))
    assert [r["outcome"] for r in rows] == ["failed", "completed"]
    assert cell_state(tmp_path, cells[0]) == "interrupted"
    fake = FakeSimulate()
    assert [r["outcome"] for r in run_grid(cells, tmp_path, simulate_fn=fake)] == ["completed", "skipped"]


def test_simulate_that_raises_does_not_stop_the_grid(tmp_path):
    def broken(run_config, **kwargs):
        raise RuntimeError("superlink did not start")

    rows = run_grid([Cell("a", {"seed": 0}), Cell("b", {"seed": 1})], tmp_path, simulate_fn=broken)
    assert [r["outcome"] for r in rows] == ["failed", "failed"]
    assert rows[0]["flower-status"] == "error: RuntimeError: superlink did not start"


def test_dry_run_runs_nothing(tmp_path):
    fake = FakeSimulate()
    rows = run_grid(grid_cells("quantity", 1), tmp_path / "g", simulate_fn=fake, dry_run=True)
    assert {r["outcome"] for r in rows} == {"would-run"} and fake.calls == []
    assert not (tmp_path / "g").exists()


class SlowFakeSimulate(FakeSimulate):
    """A fake run that takes a while, counting how many run at once; stops when asked to."""

    def __init__(self, seconds: float = 0.3) -> None:
        super().__init__()
        self.seconds = seconds
        self.lock = threading.Lock()
        self.running = 0
        self.most_at_once = 0
        self.stopped: list[str] = []

    def __call__(self, run_config, **options):
        with self.lock:
            self.running += 1
            self.most_at_once = max(self.most_at_once, self.running)
        try:
            deadline = time.monotonic() + self.seconds
            while time.monotonic() < deadline:
                signum = options.get("stop_requested", lambda: None)()
                if signum is not None:
                    self.stopped.append(run_config["run-name"])
                    raise Interrupted(signum)
                time.sleep(0.02)
            return super().__call__(run_config, **options)
        finally:
            with self.lock:
                self.running -= 1


def test_parallel_cells_run_k_at_once_and_the_grid_stays_resumable(tmp_path):
    cells = grid_cells("quantity", 1)[:6]
    done, interrupted = cells[1], cells[4]
    run_grid([done], tmp_path, simulate_fn=FakeSimulate())
    (tmp_path / interrupted.name).mkdir()
    (tmp_path / interrupted.name / "results.json").write_text(json.dumps({"status": "running"}))
    fake = SlowFakeSimulate()
    rows = run_grid(cells, tmp_path, simulate_fn=fake, parallel=2, cpus_per_robot=1, ray_address="10.0.0.5:6379")
    assert fake.most_at_once == 2
    assert [r["cell"] for r in rows] == [c.name for c in cells]  # grid order, whatever finished first
    assert [r["outcome"] for r in rows] == ["completed", "skipped"] + ["completed"] * 4
    assert sorted(c["run-name"] for c in fake.calls) == sorted(c.name for c in cells if c != done)
    # each robot reserves parallel x cpus-per-robot CPUs: two cells' actor pools fill the cluster once
    assert {o["cpus_per_robot"] for o in fake.options} == {2}
    assert all(o["ray_address"] == "10.0.0.5:6379" and o["echo"] is False for o in fake.options)
    record = json.loads((tmp_path / cells[0].name / "cell.json").read_text())
    assert (record["parallel"], record["cpus-per-robot"], record["ray-address"]) == (2, 2, "10.0.0.5:6379")
    again = FakeSimulate()
    assert [r["outcome"] for r in run_grid(cells, tmp_path, simulate_fn=again, parallel=2)] == ["skipped"] * 6
    assert again.calls == []


def test_sequential_cells_get_the_plain_options(tmp_path):
    fake = FakeSimulate()
    run_grid(grid_cells("robots", 1)[:1], tmp_path, simulate_fn=fake, cpus_per_robot=3)
    assert fake.options == [{"num_robots": 7, "cpus_per_robot": 3, "ray_address": None}]
    assert "parallel" not in json.loads((tmp_path / grid_cells("robots", 1)[0].name / "cell.json").read_text())


def test_a_signal_stops_every_running_cell_and_starts_no_other(tmp_path):
    cells = grid_cells("quantity", 1)[:5]
    fake = SlowFakeSimulate(seconds=60)
    timer = threading.Timer(1.0, os.kill, (os.getpid(), signal.SIGTERM))
    timer.start()
    started = time.monotonic()
    try:
        with pytest.raises(Interrupted) as caught:
            run_grid(cells, tmp_path, simulate_fn=fake, parallel=2, ray_address="10.0.0.5:6379")
    finally:
        timer.cancel()
    assert caught.value.signum == signal.SIGTERM
    assert time.monotonic() - started < 30
    assert sorted(fake.stopped) == sorted(c.name for c in cells[:2])  # the two running cells stopped
    assert not any((tmp_path / c.name).exists() for c in cells[2:])  # the others never started
    assert [cell_state(tmp_path, c) for c in cells[:2]] == ["interrupted"] * 2  # rerun from scratch next time


def test_parallel_needs_a_cluster(tmp_path, monkeypatch, capsys):
    from mtf_grasp_app.commands import main

    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    assert main(["experiments", "--grid", "robots", "--out", str(tmp_path), "--parallel", "2"]) == 2
    assert "mtf-grasp experiments: --parallel needs a Ray cluster" in capsys.readouterr().err
    assert main(["experiments", "--grid", "robots", "--out", str(tmp_path), "--parallel", "0"]) == 2
    assert "mtf-grasp experiments: --parallel must be >= 1" in capsys.readouterr().err


def test_cli_uses_the_simulate_commands_run(tmp_path, monkeypatch, capsys):
    from mtf_grasp_app.commands import main
    from mtf_grasp_app.commands import simulate as simulate_module

    fake = FakeSimulate()
    monkeypatch.setattr(simulate_module, "simulate", fake)
    code = main(["experiments", "--grid", "robots", "--seeds", "1", "--out", str(tmp_path), "--profile", "none",
                 "--run-config", "image-size=32"])
    assert code == 0
    assert len(fake.calls) == 4 and fake.calls[0]["image-size"] == 32 and "num-server-rounds" not in fake.calls[0]
    summary = json.loads((tmp_path / "experiments-robots.json").read_text())
    assert [c["outcome"] for c in summary["cells"]] == ["completed"] * 4
    assert "4 of 4 cells completed" in capsys.readouterr().out


@pytest.mark.slow
def test_one_real_tiny_cell(tiny_synthetic, tmp_path):
    cell = grid_cells("robots", 1)[1]  # quantity beta 0.5, mtf-avg
    profile = {"num-server-rounds": 1, "top-epochs": 1, "low-epochs": 1, "local-epochs": 1, "image-size": 32}
    rows = run_grid([cell], tmp_path, profile=profile, extra={"data-dir": str(tiny_synthetic)})
    assert rows[0]["outcome"] == "completed", rows
    results = json.loads((tmp_path / cell.name / "results.json").read_text())
    assert results["status"] == "completed"
    assert results["config"]["strategy"] == "mtf-avg" and results["config"]["beta"] == 0.5
    assert [r["round"] for r in results["rounds"]] == [1]
    assert set(results["final"]["per-robot-accuracy"]) == {str(i) for i in range(7)}
    assert run_grid([cell], tmp_path)[0]["outcome"] == "skipped"

"""`mtf-grasp report`: tables, CSV and plots from hand-made results.json files."""

from __future__ import annotations

import csv
import json
import math

import pytest

from mtf_grasp_app.commands.report import (
    PAPER_NUMBERS,
    format_mean_std,
    load_results,
    mean_std,
    paired_gains,
    paper_gain,
    rounds_mean,
    table_class,
    table_gains,
    table_quantity,
    table_robots,
    table_topj,
    write_report,
)
from mtf_grasp_app.commands.report.tables import format_mean_interval
from mtf_grasp_app.settings import load_settings

LOW = {"2": 0.0, "3": 0.0, "4": 0.0, "5": 0.0, "6": 0.0}


def make_run(root, name, strategy, partitioning, seed, accuracy, *, beta=None, alpha=None, status="completed",
             per_robot=None, num_top=2, lambdas=(0.5, 0.5), rounds=(0.2, 0.4), seconds=None, robots=7,
             extra=None, test_images=None):
    config = {"strategy": strategy, "partitioning": partitioning, "seed": seed, "beta": beta or 0.5,
              "alpha": alpha if alpha is not None else 0.5, "num-top": num_top, "lambda-dds": lambdas[0],
              "lambda-dqs": lambdas[1], "num-server-rounds": len(rounds), "image-size": 32, **(extra or {})}
    tier = (lambda pid: "top" if pid < num_top else "low") if strategy.startswith("mtf") else (lambda pid: "flat")
    results = {
        "config": config,
        "status": status,
        "ranking": [{"partition-id": pid, "tier": tier(pid)} for pid in range(robots)],
        "initial": {"accuracy": 0.0, "loss": 1.0},
        "rounds": [{"round": i + 1, "accuracy": a, "loss": 0.1, "seconds": 2.0,
                    "bytes": {"logical": 1000 * (i + 1), "physical": 1500 * (i + 1)}} for i, a in enumerate(rounds)],
        "final": None if status != "completed" else {"accuracy": accuracy, "loss": 0.05,
                                                       "per-robot-accuracy": per_robot or {}},
    }
    if test_images is not None:
        results["final"]["test-images"] = test_images
    folder = root / name
    folder.mkdir(parents=True)
    (folder / "results.json").write_text(json.dumps(results))
    if seconds is not None:
        (folder / "cell.json").write_text(json.dumps({"seconds": seconds}))


@pytest.fixture()
def runs_dir(tmp_path):
    root = tmp_path / "grid"
    make_run(root, "q05-fedavg-s0", "fedavg", "quantity", 0, 0.80, beta=0.5,
             per_robot={"0": 0.9, "1": 0.9, "2": 0.30, "3": 0.40, "4": 0.5, "5": 0.5, "6": 0.5}, seconds=100.0)
    make_run(root, "q05-fedavg-s1", "fedavg", "quantity", 1, 0.90, beta=0.5,
             per_robot={"0": 0.9, "1": 0.9, "2": 0.50, "3": 0.40, "4": 0.5, "5": 0.5, "6": 0.5}, seconds=120.0)
    make_run(root, "q05-mtf-avg-s0", "mtf-avg", "quantity", 0, 0.85, beta=0.5,
             per_robot={"0": 0.9, "1": 0.9, "2": 0.60, "3": 0.70, "4": 0.7, "5": 0.7, "6": 0.7})
    make_run(root, "q05-mtf-avg-s1", "mtf-avg", "quantity", 1, 0.95, beta=0.5,
             per_robot={"0": 0.9, "1": 0.9, "2": 0.70, "3": 0.70, "4": 0.7, "5": 0.7, "6": 0.7})
    make_run(root, "q08-fedavg-s0", "fedavg", "quantity", 0, 0.60, beta=0.8)
    make_run(root, "q08-mtf-avg-s0", "mtf-avg", "quantity", 0, 0.0, beta=0.8, status="running")
    make_run(root, "iid-fedavg-s0", "fedavg", "iid", 0, 0.70)
    make_run(root, "iid-mtf-avg-s0", "mtf-avg", "iid", 0, 0.75)
    make_run(root, "a0-fedavg-s0", "fedavg", "class", 0, 0.20, alpha=0.0)
    make_run(root, "a0-fedavg-s1", "fedavg", "class", 1, 0.40, alpha=0.0)
    make_run(root, "a05-mtf-avg-s0", "mtf-avg", "class", 0, 0.50, alpha=0.5)
    make_run(root, "topj-j1-s0", "mtf-avg", "quantity", 0, 0.55, beta=0.8, num_top=1, lambdas=(1.0, 0.0))
    make_run(root, "topj-j3-s0", "mtf-avg", "quantity", 0, 0.65, beta=0.8, num_top=3, lambdas=(0.0, 1.0))
    return root


def test_mean_std_exact():
    mean, std, n = mean_std([0.8, 0.9])
    assert (mean, n) == (pytest.approx(0.85), 2)
    assert std == pytest.approx(math.sqrt(0.005))  # sample std: sqrt(((0.05)^2 * 2) / 1)
    assert mean_std([0.5]) == (0.5, 0.0, 1)
    assert mean_std([float("nan"), 0.5, 0.7])[2] == 2
    assert format_mean_std([0.8, 0.9]) == "85.0 ± 7.1"
    assert format_mean_std([0.6, 0.6, 0.9]) == "70.0 ± 17.3"
    assert format_mean_std([0.6]) == "60.0 (n=1)"
    assert format_mean_std([]) == "—"


def test_mean_interval_cells_by_hand():
    # three seeds 0.7, 0.8, 0.9: s = 0.1, t(0.975, 2) = 4.303, half-width 4.303 · 0.1 / sqrt(3) = 24.8 points
    assert format_mean_interval([0.7, 0.8, 0.9], [88, 88, 88]) == "80.0 ± 24.8 (3×88)"
    assert format_mean_interval([0.7, 0.8, 0.9]) == "80.0 ± 24.8 (n=3)"  # no run recorded its test images
    assert format_mean_interval([0.7, 0.9], [85, None]) == "80.0 ± 127.1 (2×85)"
    assert format_mean_interval([0.7, 0.9], [85, 88]) == "80.0 ± 127.1 (2×85–88)"
    assert format_mean_interval([0.6], [12]) == "60.0 (1×12)"
    assert format_mean_interval([]) == "—"


def test_grids_show_the_interval_and_the_test_images_of_each_cell(tmp_path):
    root = tmp_path / "grid"
    for seed, accuracy in enumerate((0.70, 0.80, 0.90)):
        make_run(root, f"f-s{seed}", "fedavg", "quantity", seed, accuracy, beta=0.5, test_images=88)
    make_run(root, "m-s0", "mtf-avg", "iid", 0, 0.75, test_images=88)
    make_run(root, "m-s1", "mtf-avg", "iid", 1, 0.85)  # a run that did not record its test images
    runs = load_results(root)
    assert sorted((r.name, r.test_images) for r in runs)[:2] == [("f-s0", 88), ("f-s1", 88)]
    quantity = table_quantity(runs).splitlines()
    assert quantity[0].startswith("| Algorithm | β=0.5 (ours, ±95% CI) |")
    assert quantity[2] == "| FedAvg | 80.0 ± 24.8 (3×88) | 77.14 |"
    assert table_class(runs).splitlines()[2] == "| IID | 80.0 ± 63.5 (2×88) | 87.14 |"
    written = write_report(root, tmp_path / "rep", plots=False)
    assert "95% t interval over seeds" in written["report"].read_text()
    with written["csv"].open() as handle:
        rows = {row["cell"]: row for row in csv.DictReader(handle)}
    assert rows["f-s0"]["test-images"] == "88" and rows["m-s1"]["test-images"] == ""


def test_table_ii_layout_and_values(runs_dir):
    lines = table_quantity(load_results(runs_dir)).splitlines()
    assert lines[0] == ("| Algorithm | β=0.5 (ours, ±95% CI) | β=0.5 (paper) | β=0.8 (ours, ±95% CI) | "
                        "β=0.8 (paper) |")
    # the paper's Cornell Table II beside the synthetic runs; two seeds 0.80 and 0.90: s = 0.0707,
    # t(0.975, 1) = 12.706, half-width 12.706 · 0.0707 / sqrt(2) = 63.5 points
    assert lines[2] == "| FedAvg | 85.0 ± 63.5 (n=2) | 77.14 | 60.0 (n=1) | 74.20 |"
    # the running beta 0.8 mtf-avg run is left out; the topj runs (j != 2) too
    assert lines[3] == "| MTF-Grasp-Avg | 90.0 ± 63.5 (n=2) | 85.72 | — | 81.40 |"
    assert len(lines) == 4


def test_paper_numbers_are_the_papers_tables():
    # spot checks against the paper's text (../shared/paper): Table II Cornell and Jacquard-4k, III, IV
    assert PAPER_NUMBERS[("II", "cornell", "fednova", 0.6)] == 84.60
    assert PAPER_NUMBERS[("II", "jacquard", "mtf-nova", 0.8)] == 87.40
    assert PAPER_NUMBERS[("III", "cornell", "mtf-avg", 0.5, "2")] == 92.80  # R3
    assert PAPER_NUMBERS[("III", "cornell", "fedavg", 0.8, "6")] == 79.45  # R7
    assert PAPER_NUMBERS[("IV", "cornell", "fedavg", "α=0")] == 72.13
    assert len(PAPER_NUMBERS) == 16 + 16 + 20 + 10


def test_paper_gain_from_the_papers_tables():
    assert paper_gain("mtf-avg", "fedavg", ("quantity", 0.5)) == "+8.58"  # the paper's "up to 8 %"
    assert paper_gain("mtf-avg", "fedavg", ("class", 0.0)) == "+4.57"
    assert paper_gain("mtf-nova", "fednova", ("class", 0.5)) == "n/a"  # Table IV has no FedNova


def test_table_iii_low_level_robots(runs_dir):
    lines = table_robots(load_results(runs_dir)).splitlines()
    assert lines[0] == ("| Robot | β=0.5 FedAvg (ours, ±95% CI) | β=0.5 FedAvg (paper) | "
                        "β=0.5 MTF-Grasp-Avg (ours, ±95% CI) | β=0.5 MTF-Grasp-Avg (paper) | "
                        "β=0.8 FedAvg (ours, ±95% CI) | β=0.8 FedAvg (paper) | "
                        "β=0.8 MTF-Grasp-Avg (ours, ±95% CI) | β=0.8 MTF-Grasp-Avg (paper) |")
    assert [line.split(" | ")[0] for line in lines[2:]] == ["| R3", "| R4", "| R5", "| R6", "| R7"]
    assert lines[2] == "| R3 | 40.0 ± 127.1 (n=2) | 82.80 | 65.0 ± 63.5 (n=2) | 92.80 | — | 80.00 | — | 82.80 |"
    assert lines[3].startswith("| R4 | 40.0 ± 0.0 (n=2) | 78.10 | 70.0 ± 0.0 (n=2) | 84.60 |")


def test_table_iv_and_topj(runs_dir):
    runs = load_results(runs_dir)
    lines = table_class(runs).splitlines()
    assert lines[0] == ("| Distribution | FedAvg (ours, ±95% CI) | FedAvg (paper) | MTF-Grasp-Avg (ours, ±95% CI) | "
                        "MTF-Grasp-Avg (paper) |")
    assert lines[2:] == ["| IID | 70.0 (n=1) | 87.14 | 75.0 (n=1) | 87.14 |",
                         "| α=0.5 | — | 82.80 | 50.0 (n=1) | 84.80 |",
                         "| α=0 | 30.0 ± 127.1 (n=2) | 72.13 | — | 76.70 |"]
    topj = table_topj(runs).splitlines()
    assert topj[0] == "| β=0.8: j (ours, ±95% CI) | λ_DDS=1, λ_DQS=0 | λ_DDS=0, λ_DQS=1 |"
    assert topj[2:] == ["| 1 | 55.0 (n=1) | — |", "| 3 | — | 65.0 (n=1) |"]


@pytest.mark.slow
def test_csv_has_every_run(runs_dir, tmp_path):
    written = write_report(runs_dir, tmp_path / "rep", partition_plot=False)
    with written["csv"].open() as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == 13
    by_cell = {r["cell"]: r for r in rows}
    first = by_cell["q05-fedavg-s0"]
    assert first["status"] == "completed" and first["strategy"] == "fedavg" and first["beta"] == "0.5"
    assert first["alpha"] == "" and float(first["final-accuracy"]) == 0.8
    assert float(first["best-accuracy"]) == 0.4 and first["rounds"] == "2"
    assert float(first["logical-bytes-per-round"]) == 1500.0 and float(first["physical-bytes-per-round"]) == 2250.0
    assert float(first["wall-seconds"]) == 100.0
    assert json.loads(first["per-robot-accuracy"])["2"] == 0.3
    assert by_cell["q08-mtf-avg-s0"]["status"] == "running"
    assert by_cell["a0-fedavg-s0"]["alpha"] == "0.0" and by_cell["a0-fedavg-s0"]["beta"] == ""


@pytest.mark.slow
def test_report_markdown_and_plots(runs_dir, tmp_path):
    written = write_report(runs_dir, tmp_path / "rep", partition_plot=False)
    text = written["report"].read_text()
    assert "## Table II" in text and "## Table III" in text and "## Table IV" in text
    assert "quote the paper's Tables II-IV" in text and "not the same experiment" in text
    assert "13 runs found, 12 completed; seeds [0, 1]." in text
    for name in ("accuracy-quantity", "accuracy-class", "accuracy-topj", "bytes"):
        assert written[name].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"![{name}]({name}.png)" in text


def test_bad_inputs_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="no results.json"):
        load_results(tmp_path)
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "results.json").write_text("{not json")
    with pytest.raises(ValueError, match="x/results.json: not valid JSON"):
        load_results(tmp_path)


def test_partition_plot_draws_the_robots_own_shares(tiny_synthetic, tmp_path):
    from mtf_grasp_app.commands.report import plot_partitions
    from mtf_grasp_app.commands.report.plots import PAPER_SPLITS, _choose_partition_runs, _partition_panel
    from mtf_grasp_app.federation.robot import load_robot_data

    root = tmp_path / "runs"
    extra = {"data-dir": str(tiny_synthetic)}
    make_run(root, "q-s1", "mtf-avg", "quantity", 1, 0.5, beta=0.8, robots=4, extra=extra)
    make_run(root, "q-s0", "mtf-avg", "quantity", 0, 0.5, beta=0.8, robots=4, extra=extra)
    make_run(root, "a", "fedavg", "class", 0, 0.5, alpha=0.5, robots=4, extra=extra)
    runs = load_results(root)
    path = plot_partitions(runs, tmp_path / "partitions.png")
    assert path is not None and path.read_bytes()[:4] == b"\x89PNG"
    # one panel per partitioning, quantity skew first, at the lowest seed
    chosen = _choose_partition_runs(runs, all_splits=False)
    assert [r.name for r in chosen] == ["q-s0", "a"]
    for run in chosen:
        panel = _partition_panel(run)
        # the drawn counts are the robots' own: a robot of this run loads and splits the same way
        robots = [load_robot_data(run.settings, {"partition-id": i, "num-partitions": 4}) for i in range(4)]
        assert panel.class_counts == [robot.class_counts for robot in robots]
        assert sum(map(sum, panel.class_counts)) == len(robots[0].data.train)
    assert _partition_panel(chosen[0]).title == "β=0.8"
    # --all-partitions: the paper's nine splits, drawn on the lowest-seed run's dataset; the runs' own
    # splits are among them
    everything = _choose_partition_runs(runs, all_splits=True)
    assert [r.setting for r in everything] == list(PAPER_SPLITS)
    assert {r.settings.data for r in everything} == {runs[0].settings.data}


def test_settings_come_from_run_settings(tmp_path):
    from mtf_grasp_app.settings import RunSettings

    root = tmp_path / "runs"
    make_run(root, "j3", "mtf-avg", "quantity", 0, 0.5, beta=0.7, num_top=3)
    folder = root / "sparse"
    folder.mkdir()
    # a config that names only what differs from the defaults (and a key no setting has)
    (folder / "results.json").write_text(json.dumps({"config": {"strategy": "fedavg", "retired-key": 1},
                                                     "status": "completed", "final": {"accuracy": 0.5}}))
    runs = {r.name: r for r in load_results(root)}
    defaults = RunSettings()
    sparse = runs["sparse"]
    assert sparse.settings == load_settings({"strategy": "fedavg"})
    assert (sparse.num_top, sparse.lambdas, sparse.seed) == (defaults.num_top, (defaults.lambda_dds,
                                                                                defaults.lambda_dqs), defaults.seed)
    assert sparse.setting == (defaults.partitioning, defaults.beta) and sparse.is_default_topology
    assert not runs["j3"].is_default_topology and runs["j3"].setting == ("quantity", 0.7)
    bad = root / "bad"
    bad.mkdir()
    (bad / "results.json").write_text(json.dumps({"config": {"beta": 2.0}, "status": "completed"}))
    with pytest.raises(ValueError, match="bad/results.json: run config 'beta'"):
        load_results(root)


def test_gains_are_paired_by_seed(tmp_path):
    root = tmp_path / "gains"
    # seed 1's split is easier for both: paired differences ignore that, per-algorithm std would not
    make_run(root, "f-s0", "fedavg", "quantity", 0, 0.50, beta=0.7, rounds=(0.1, 0.2, 0.3, 0.4, 0.5, 0.5))
    make_run(root, "f-s1", "fedavg", "quantity", 1, 0.80, beta=0.7, rounds=(0.3, 0.4, 0.5, 0.6, 0.7, 0.8))
    make_run(root, "m-s0", "mtf-avg", "quantity", 0, 0.55, beta=0.7, rounds=(0.3, 0.4, 0.5, 0.6, 0.7, 0.55))
    make_run(root, "m-s1", "mtf-avg", "quantity", 1, 0.83, beta=0.7, rounds=(0.4, 0.5, 0.6, 0.7, 0.8, 0.83))
    make_run(root, "m-s2", "mtf-avg", "quantity", 2, 0.99, beta=0.7)  # no FedAvg partner: left out
    make_run(root, "n-s0", "fednova", "iid", 0, 0.40)
    runs = load_results(root)
    by_name = {r.name: r for r in runs}
    assert rounds_mean(by_name["f-s0"], 1, 5) == pytest.approx(0.3)  # round 6 is not counted
    final = paired_gains(runs, "mtf-avg", "fedavg", ("quantity", 0.7), lambda r: r.final_accuracy)
    assert final == pytest.approx([0.05, 0.03])
    early = paired_gains(runs, "mtf-avg", "fedavg", ("quantity", 0.7), lambda r: rounds_mean(r, 1, 5))
    assert early == pytest.approx([0.2, 0.1])
    table = table_gains(runs)
    lines = table.splitlines()
    assert lines[0] == ("| Setting | MTF-Grasp-Avg − FedAvg: final (ours, ±95% CI) | "
                        "MTF-Grasp-Avg − FedAvg: final (paper) | MTF-Grasp-Avg − FedAvg: rounds 1–5 (ours, ±95% CI) |")
    # gains 0.05 and 0.03: s = 0.01414, half-width t(0.975, 1) · s / sqrt(2) = 12.706 · 0.01 = 12.7 points
    assert lines[2] == "| β=0.7 | +4.0 ± 12.7 (n=2) | +4.42 | +15.0 ± 63.5 (n=2) |"
    assert len(lines) == 3  # the IID FedNova run has no MTF-Grasp-Nova partner and no pair column


"""The ``real-fewshot`` grid: its cells, its in-process cells, its flags and its report table."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from mtf_grasp_app.commands import experiments, real_fewshot
from mtf_grasp_app.commands.experiments import grid_cells, run_grid
from mtf_grasp_app.commands.report import write_report
from mtf_grasp_app.commands.report.folds import fold_runs, paired_fold_gains, table_real_fewshot
from mtf_grasp_app.commands.report.tables import load_results
from mtf_grasp_app.errors import ArgumentError
from mtf_grasp_app.settings import RunSettings, load_settings

OBJECT_OF = {f"{100 + i:04d}": str(i // 3) for i in range(12)}
# One round of one epoch: central gets round(1 x (1 + 0 / 2)) = 1 epoch, each robot alone 1 x 1.
TINY = {"num-server-rounds": 1, "local-epochs": 1, "low-epochs": 1, "top-epochs": 0, "image-size": 32,
        "batch-size": 4}


@pytest.fixture
def fewshot_config(cornell_dir: Path, tmp_path: Path) -> dict[str, object]:
    z_txt = tmp_path / "z.txt"
    z_txt.write_text("".join(f"{image} {obj} thing{obj} 0\n" for image, obj in OBJECT_OF.items()))
    categories = tmp_path / "categories.csv"  # two classes, alternating, so every training fold holds both
    categories.write_text("sample_id,category\n" + "".join(
        f"pcd{image},{'tools' if int(image) % 2 else 'others'}\n" for image in OBJECT_OF))
    return {"dataset": "cornell", "data-dir": str(cornell_dir), "objects": str(z_txt), "split": "object-wise",
            "categories": str(categories), **TINY}


def test_the_grid_is_method_by_partitioning_by_start_by_fold_by_seed() -> None:
    cells = grid_cells("real-fewshot", 2, folds=3, initial_model="/models/pre.pt")
    # per seed, fold and start: 2 partitionings x (alone + 3 Flower methods) + one central
    assert len(cells) == 2 * 3 * 2 * (2 * 4 + 1)
    assert len({c.name for c in cells}) == len(cells)
    assert cells[0].name == "quantity-b0.5-scratch-f0-alone-s0" and cells[0].trainer == "alone"
    assert [c.name for c in cells[1:4]] == [f"quantity-b0.5-scratch-f0-{m}-s0" for m in ("fedavg", "mtf-avg",
                                                                                       "mtf-nova")]
    assert cells[8].name == "all-scratch-f0-central-s0" and cells[8].trainer == "central"
    assert all(c.trainer == "flower" for c in cells if c.overrides.get("strategy"))
    nova = [c for c in cells if c.overrides.get("strategy") == "mtf-nova"]  # FedNova's normaliser needs SGD
    assert nova and all(c.overrides["optimizer"] == "sgd" for c in nova)
    assert not any("optimizer" in c.overrides for c in cells if c.overrides.get("strategy") != "mtf-nova")
    pretrained = [c for c in cells if "-pretrained-" in c.name]
    assert len(pretrained) == len(cells) // 2
    assert all(c.overrides["initial-model"] == "/models/pre.pt" for c in pretrained)
    assert all("initial-model" not in c.overrides for c in cells if "-scratch-" in c.name)
    class_cells = [c for c in cells if c.name.startswith("class-a0.5")]
    assert all(c.overrides["alpha"] == 0.5 and c.overrides["partitioning"] == "class" for c in class_cells)
    assert {(c.overrides["fold"], c.overrides["seed"]) for c in cells} == {(f, s) for f in range(3) for s in (0, 1)}


def test_without_an_initial_model_there_is_no_pretrained_start() -> None:
    cells = grid_cells("real-fewshot", 1, folds=2)
    assert len(cells) == 2 * 9 and not any("pretrained" in c.name for c in cells)


def test_every_cell_is_a_valid_run_config(tmp_path: Path) -> None:
    for cell in grid_cells("real-fewshot", 1, folds=5):
        settings = load_settings(experiments.cell_run_config(cell, tmp_path), check_paths=False)
        assert settings.folds == 5 and 0 <= settings.fold < 5
        settings.check_trainable()  # what simulate refuses before Flower starts


@pytest.mark.parametrize("folds", [0, 1])
def test_the_grid_needs_two_folds(folds: int) -> None:
    with pytest.raises(ArgumentError, match="--folds"):
        grid_cells("real-fewshot", 1, folds=folds)


def _args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    experiments.configure_parser(parser)
    return parser.parse_args(["--out", "/tmp/unused", *argv])


def test_the_data_flags_become_run_config_keys(tmp_path: Path) -> None:
    args = _args("--grid", "real-fewshot", "--data-dir", str(tmp_path), "--categories", str(tmp_path / "c.csv"),
                 "--objects", str(tmp_path / "z.txt"), "--folds", "5", "--fold-by", "image")
    assert experiments._fewshot_run_config(args) == {
        "dataset": "cornell", "data-dir": str(tmp_path.resolve()), "split": "image-wise",
        "categories": str((tmp_path / "c.csv").resolve()), "objects": str((tmp_path / "z.txt").resolve())}


@pytest.mark.parametrize("argv", [["--grid", "quantity", "--folds", "5"], ["--grid", "class", "--data-dir", "x"],
                                  ["--grid", "real-fewshot", "--folds", "5"]])
def test_the_data_flags_are_refused_where_they_cannot_apply(argv: list[str]) -> None:
    with pytest.raises(ArgumentError):
        experiments._fewshot_run_config(_args(*argv))


def test_the_schedules_follow_the_run_config() -> None:
    paper = RunSettings()
    assert real_fewshot.central_epochs(paper) == 175  # train-central's PAPER_SCHEDULE_EPOCHS rule
    assert real_fewshot.alone_epochs(paper) == 150
    assert real_fewshot.central_epochs(paper.replace(num_server_rounds=2, low_epochs=3, top_epochs=2)) == 8


def _write_run(root: Path, name: str, config: dict[str, object], final: dict[str, object],
               method: str | None = None) -> None:
    folder = root / name
    folder.mkdir(parents=True)
    record: dict[str, object] = {"status": "completed", "config": config, "final": final}
    if method:
        record["method"] = method
    (folder / "results.json").write_text(json.dumps(record))


def test_the_table_pools_folds_and_pairs_mtf_with_fedavg(tmp_path: Path) -> None:
    # fold 0: 5 and 10 test images; FedAvg 2/5 and 6/10, MTF-Avg 4/5 and 6/10; central 5/5 and 9/10
    for fold, (images, fed, mtf, central) in enumerate(((5, 2, 4, 5), (10, 6, 6, 9))):
        base = {"folds": 2, "fold": fold, "partitioning": "quantity", "beta": 0.5}
        _write_run(tmp_path, f"fed{fold}", {**base, "strategy": "fedavg"},
                   {"accuracy": fed / images, "test-images": images})
        _write_run(tmp_path, f"mtf{fold}", {**base, "strategy": "mtf-avg"},
                   {"accuracy": mtf / images, "test-images": images})
        _write_run(tmp_path, f"central{fold}", base, {"accuracy": central / images, "test-images": images,
                                                      "successes": central, "trials": images}, method="central")
    _write_run(tmp_path, "usual-split", {"strategy": "fedavg"}, {"accuracy": 0.5, "test-images": 10})
    runs = load_results(tmp_path)
    rows = fold_runs(runs)
    assert len(rows) == 6  # the usual-split run is not a fold
    table = table_real_fewshot(runs)
    assert table is not None
    assert "| β=0.5 | scratch | FedAvg | adam | 2×1 | 53.3 (8/15;" in table
    assert "| β=0.5 | scratch | MTF-Grasp-Avg | adam | 2×1 | 66.7 (10/15;" in table
    assert "| all training images | scratch | central (all training images) | adam | 2×1 | 93.3 (14/15;" in table
    assert "| FedAvg | adam | 2×1 | 53.3 (8/15; 30.1–75.2) | 50.0 ± 127.1 (n=2) |" in table
    assert paired_fold_gains(rows, "mtf-avg", "fedavg", "β=0.5", "scratch") == pytest.approx([0.4, 0.0])
    report = write_report(tmp_path, tmp_path / "report", plots=False)["report"].read_text()
    assert "| MTF-Grasp-Avg − FedAvg | β=0.5 | scratch | +20.0 ± 254.1 (n=2) |" in report
    assert "Real images, cross-validated by fold" in report


@pytest.mark.slow
def test_an_alone_and_a_central_cell_write_results_the_report_reads(fewshot_config: dict[str, object],
                                                                    tmp_path: Path) -> None:
    out = tmp_path / "grid"
    cells = [c for c in grid_cells("real-fewshot", 1, folds=2) if c.trainer != "flower" and "f0" in c.name
             and not c.name.startswith("class")]
    # 6 training images: 3 robots (7 would leave some without any)
    rows = run_grid(cells, out, extra=fewshot_config, num_robots=3,
                    simulate_fn=lambda *a, **k: pytest.fail("no Flower here"))
    assert [r["outcome"] for r in rows] == ["completed", "completed"]
    alone = json.loads((out / "quantity-b0.5-scratch-f0-alone-s0" / "results.json").read_text())
    assert alone["method"] == "alone" and alone["config"]["fold"] == 0
    assert len(alone["final"]["per-robot-accuracy"]) == 3
    trained = [r for r in alone["alone"]["robots"] if r["train-images"]]
    assert sum(r["train-images"] for r in alone["alone"]["robots"]) == 6  # two objects of three views
    assert alone["final"]["trials"] == len(trained) * alone["final"]["test-images"] == len(trained) * 6
    central = json.loads((out / "all-scratch-f0-central-s0" / "results.json").read_text())
    assert central["final"]["test-images"] == 6 and central["central"]["train-images"] == 6
    assert central["central"]["epochs"] == 1
    assert (out / "all-scratch-f0-central-s0" / "model.pt").is_file()
    table = table_real_fewshot(load_results(out))
    assert table is not None and "each robot alone" in table and "central" in table


@pytest.mark.slow
def test_a_flower_cell_holds_out_its_fold(fewshot_config: dict[str, object], tmp_path: Path) -> None:
    out = tmp_path / "grid"
    cells = [c for c in grid_cells("real-fewshot", 1, folds=2) if c.name == "quantity-b0.5-scratch-f1-fedavg-s0"]
    rows = run_grid(cells, out, extra={**fewshot_config, "node-timeout": 300.0}, num_robots=3)
    assert rows[0]["outcome"] == "completed", rows
    results = json.loads((out / cells[0].name / "results.json").read_text())
    assert results["config"]["folds"] == 2 and results["config"]["fold"] == 1
    assert results["final"]["test-images"] == 6
    assert fold_runs(load_results(out))[0].method == "fedavg"

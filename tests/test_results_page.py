"""docs/results.md is generated from docs/results.json and the grid CSVs, and the committed page is current."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "benchmarks" / "results_page.py"


def _load_script():
    spec = importlib.util.spec_from_file_location("results_page", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up by name
    spec.loader.exec_module(module)
    return module


results_page = _load_script()

CELLS_HEADER = ("cell,status,strategy,partitioning,beta,alpha,num-top,lambda-dds,lambda-dqs,seed,num-server-rounds,"
                "top-epochs,low-epochs,local-epochs,image-size,initial-accuracy,final-accuracy,final-loss,best-accuracy,"
                "rounds,logical-bytes-per-round,physical-bytes-per-round,seconds-per-round,wall-seconds,"
                "per-robot-accuracy,tiers")


def _cells_row(cell: str, strategy: str, seed: int, accuracy: float) -> str:
    per_robot = json.dumps({"2": 0.5}).replace('"', '""')
    tiers = json.dumps({"0": "top", "1": "top", "2": "low"}).replace('"', '""')
    return (f"{cell},completed,{strategy},quantity,0.8,,2,0.5,0.5,{seed},10,1,3,3,32,0.0,{accuracy},0.03,{accuracy},"
            f'10,1.0,1.0,1.0,1.0,"{per_robot}","{tiers}"')


def _figure(**changes: object) -> dict[str, object]:
    figure = {"group": "The main job", "name": "grasp accuracy", "value": 93.2, "unit": "%",
              "n": "82 of 88 held-out images", "data": "built-in set", "command": "bash scripts/run.sh",
              "version": "0.1.0", "commit": "fc10dad", "machine": "2-core VM"}
    figure.update(changes)
    return figure


@pytest.fixture
def record(tmp_path: Path) -> Path:
    """A record with one figure and a grid of four quantity cells (two seeds, FedAvg and MTF-Grasp-Avg)."""
    (tmp_path / "cells.csv").write_text("\n".join([
        CELLS_HEADER,
        _cells_row("quantity-b0.8-fedavg-s0", "fedavg", 0, 0.5),
        _cells_row("quantity-b0.8-fedavg-s1", "fedavg", 1, 0.6),
        _cells_row("quantity-b0.8-mtf-avg-s0", "mtf-avg", 0, 0.7),
        _cells_row("quantity-b0.8-mtf-avg-s1", "mtf-avg", 1, 0.8),
    ]) + "\n")
    (tmp_path / "fresh.csv").write_text("\n".join([
        "folder,cell,seed,test-accuracy,test-images,fresh-accuracy,fresh-images",
        "outputs,central-s0,0,0.9,88,0.85,1000",
        "exp,quantity-b0.8-fedavg-s0,0,0.5,88,0.55,1000",
        "exp,quantity-b0.8-fedavg-s1,1,0.6,88,0.65,1000",
        "exp,quantity-b0.8-mtf-avg-s0,0,0.7,88,0.75,1000",
        "exp,quantity-b0.8-mtf-avg-s1,1,0.8,88,0.85,1000",
    ]) + "\n")
    path = tmp_path / "results.json"
    path.write_text(json.dumps({"figures": [_figure()], "grids": [{
        "title": "A grid", "about": "Four cells.", "cells": "cells.csv", "new-objects": "fresh.csv",
        "commands": ["mtf-grasp experiments --grid quantity"], "version": "0.1.0", "commit": "fc10dad",
        "machine": "2-core VM"}]}))
    return path


@pytest.mark.slow
def test_the_committed_results_page_is_what_its_record_gives():
    # Execute: the same command CI and a benchmark author run
    result = subprocess.run([sys.executable, str(SCRIPT), "--check"], capture_output=True, text=True, cwd=REPO,
                            timeout=300)

    # Assert
    assert result.returncode == 0, result.stderr


def test_a_figure_is_rendered_with_its_command_version_and_commit(record):
    # Execute
    page = results_page.render(record)

    # Assert
    row = next(line for line in page.splitlines() if line.startswith("| grasp accuracy |"))
    assert "**93.2** %" in row
    assert "`bash scripts/run.sh`" in row
    assert "0.1.0 (fc10dad)" in row
    assert "82 of 88 held-out images" in row


def _row(page: str, title: str, label: str) -> str:
    """The first table row starting with ``label`` after the heading ``title``."""
    lines = page.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("#") and title in line)
    return next(line for line in lines[start:] if line.startswith(f"| {label} |"))


def test_the_grid_tables_come_from_the_report_code(record):
    # Execute
    page = results_page.render(record)

    # Assert: Table II's beta = 0.8 cells are the two seeds' means (50/60 % and 70/80 %), beside the paper's
    fedavg = _row(page, "Table II", "FedAvg")
    assert fedavg.split("|")[2].strip().startswith("55.0")
    assert "74.20" in fedavg
    assert _row(page, "Table II", "MTF-Grasp-Avg").split("|")[2].strip().startswith("75.0")
    # Table III: the low-level robot R3 (partition 2), from the cells' per-robot accuracy and tiers
    assert _row(page, "Table III", "R3").split("|")[2].strip().startswith("50.0")
    # the same models on new objects (55/65 % and 75/85 %), and the central run as the upper bound
    assert _row(page, "Quantity skew β, new objects", "FedAvg").split("|")[2].strip().startswith("60.0")
    assert _row(page, "Quantity skew β, new objects", "MTF-Grasp-Avg").split("|")[2].strip().startswith("80.0")
    bound = next(line for line in page.splitlines() if line.startswith("The upper bound"))
    assert "90.0" in bound.split("on the test splits")[0]
    assert "85.0" in bound.split("on the test splits")[1]


def test_check_fails_on_a_stale_page_and_passes_once_rewritten(record, tmp_path, capsys):
    # Prepare
    page = tmp_path / "results.md"
    page.write_text("# Results\n\nan old figure\n")

    # Execute / Assert
    assert results_page.main(["--record", str(record), "--out", str(page), "--check"]) == 1
    assert "is not what" in capsys.readouterr().err
    assert results_page.main(["--record", str(record), "--out", str(page)]) == 0
    assert results_page.main(["--record", str(record), "--out", str(page), "--check"]) == 0


def test_a_figure_without_its_command_is_refused_naming_the_entry(tmp_path, capsys):
    # Prepare
    figure = _figure()
    del figure["command"]
    record = tmp_path / "results.json"
    record.write_text(json.dumps({"figures": [figure]}))

    # Execute
    status = results_page.main(["--record", str(record), "--out", str(tmp_path / "results.md")])

    # Assert
    assert status == 2
    err = capsys.readouterr().err
    assert "figures[0] ('grasp accuracy') lacks command" in err
    assert str(record) in err
    assert not (tmp_path / "results.md").exists()


def test_a_value_that_is_not_a_number_is_refused(tmp_path):
    # Prepare
    record = tmp_path / "results.json"
    record.write_text(json.dumps({"figures": [_figure(value="93.2")]}))

    # Execute / Assert
    with pytest.raises(results_page.RecordError, match="'value' must be a finite number"):
        results_page.render(record)


def test_a_new_object_csv_that_disagrees_with_the_grid_is_refused_naming_the_cell(record):
    # Prepare: the new-object CSV's test accuracy of one cell no longer matches cells.csv
    fresh = record.parent / "fresh.csv"
    fresh.write_text(fresh.read_text().replace("quantity-b0.8-fedavg-s1,1,0.6,", "quantity-b0.8-fedavg-s1,1,0.61,"))

    # Execute / Assert
    with pytest.raises(results_page.RecordError, match=r"fresh.csv: cell 'quantity-b0.8-fedavg-s1': test accuracy"):
        results_page.render(record)

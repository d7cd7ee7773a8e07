"""A user's mistake ends in one line naming the key, flag or file, with exit status 2, and no traceback.

Every command's most common mistakes go through :func:`mtf_grasp_app.commands.main` as a user runs
them. The ones the ServerApp would refuse inside Flower (``num-top`` not below the number of robots,
a missing ``data-dir`` or categories file) are refused before any Flower process starts.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from mtf_grasp_app.commands import main
from mtf_grasp_app.commands.processes import FlowerProcesses


@pytest.fixture(autouse=True)
def _no_flower(monkeypatch):
    """A command that got as far as starting Flower failed the test: every refusal here comes first."""
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    monkeypatch.setattr(FlowerProcesses, "start", lambda *a, **k: pytest.fail("a Flower process was started"))


def refused(capsys, argv: list[str], *named: str) -> str:
    """Run ``mtf-grasp argv``; check exit status 2 and one line naming each of ``named``; return it."""
    code = main(argv)
    captured = capsys.readouterr()
    assert code == 2, captured
    assert "Traceback" not in captured.err + captured.out
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    command = next(a for a in argv if not a.startswith("-"))
    assert lines[0].startswith(f"mtf-grasp {command}: "), lines[0]
    for text in named:
        assert text in lines[0], (text, lines[0])
    return lines[0]


# ---------------------------------------------------------------------------- refused before Flower starts
@pytest.mark.parametrize("command", ["simulate", "deploy-local"])
def test_num_top_not_below_the_robots_is_refused_before_flower_starts(command, tmp_path, capsys):
    started = time.monotonic()
    line = refused(capsys, [command, "--num-robots", "3", "--work-dir", str(tmp_path / "w"),
                            "--run-config", "num-top=3"], "run config 'num-top'", "3 robots")
    assert "must be in [1, 2]" in line
    assert time.monotonic() - started < 10  # the ServerApp's own check comes ~25 s after Flower starts


@pytest.mark.parametrize("command", ["simulate", "deploy-local"])
def test_a_missing_data_folder_or_categories_file_is_refused_before_flower_starts(command, tmp_path, capsys):
    missing = tmp_path / "no-such-folder"
    refused(capsys, [command, "--work-dir", str(tmp_path / "w"), "--run-config", f'data-dir="{missing}"'],
            "run config 'data-dir'", str(missing))
    refused(capsys, [command, "--work-dir", str(tmp_path / "w"), "--run-config",
                     f'categories="{tmp_path / "classes.csv"}"'], "run config 'categories'", "classes.csv")


def test_simulate_refuses_a_bad_value_and_a_bad_flag(tmp_path, capsys):
    refused(capsys, ["simulate", "--work-dir", str(tmp_path), "--run-config", "num-server-rounds=0"],
            "run config 'num-server-rounds': must be >= 1, got 0")
    refused(capsys, ["simulate", "--gpus-per-robot", "-1"], "--gpus-per-robot must be >= 0")
    refused(capsys, ["simulate", "--run-config", str(tmp_path / "profile.toml")], "--run-config", "profile.toml")


def test_deploy_local_refuses_a_missing_robot_folder(tmp_path, capsys):
    refused(capsys, ["deploy-local", "--robot-data-dir", str(tmp_path / "robot-1")], str(tmp_path / "robot-1"))


def test_experiments_refuse_the_grid_before_its_first_cell(tmp_path, capsys):
    out = tmp_path / "grid"
    refused(capsys, ["experiments", "--grid", "robots", "--out", str(out), "--run-config",
                     f'data-dir="{tmp_path / "missing"}"'], "cell ", "run config 'data-dir'", "missing")
    # the j = 3 cells of the top-j grid cannot rank 3 of 3 robots as top-level
    refused(capsys, ["experiments", "--grid", "topj", "--out", str(out), "--num-robots", "3"],
            "cell ", "-j3-", "run config 'num-top'", "3 robots")
    refused(capsys, ["experiments", "--grid", "robots", "--out", str(out), "--cells", "nothing-*"], "--cells")
    refused(capsys, ["experiments", "--grid", "robots", "--out", str(out), "--profile", str(tmp_path / "p.toml")],
            "--profile", "p.toml")
    assert not out.exists()  # nothing was started, not even the grid folder


# ---------------------------------------------------------------------------- the other commands
def test_synth_refuses_a_bad_size_and_a_folder_in_the_way(tmp_path, capsys):
    refused(capsys, ["synth", "--num-images", "3", "--quiet"], "--num-images", "[7, 9900]")
    occupied = tmp_path / "set"
    occupied.mkdir()
    (occupied / "notes.txt").write_text("mine")
    refused(capsys, ["synth", "--out", str(occupied), "--num-images", "7", "--quiet"], str(occupied))


def test_train_central_refuses_missing_data_and_a_folder_without_images(tmp_path, capsys):
    refused(capsys, ["train-central", "--data-dir", str(tmp_path / "missing"), "--epochs", "0"],
            "run config 'data-dir'", "missing")
    refused(capsys, ["train-central", "--categories", str(tmp_path / "classes.csv"), "--epochs", "0"],
            "run config 'categories'", "classes.csv")
    empty = tmp_path / "cornell"
    empty.mkdir()
    (empty / "readme.txt").write_text("no images here")
    refused(capsys, ["train-central", "--dataset", "cornell", "--data-dir", str(empty), "--epochs", "0",
                     "--out", str(tmp_path / "out")], "no Cornell images", str(empty))


def test_predict_refuses_a_missing_or_unreadable_model_file(tmp_path, capsys):
    image = tmp_path / "pcd0100r.png"
    image.write_bytes(b"")
    images = ["--rgb", str(image), "--depth", str(image), "--out", str(tmp_path / "o.png")]
    refused(capsys, ["predict", "--checkpoint", str(tmp_path / "missing.pt"), *images],
            "model file not found", "missing.pt")
    refused(capsys, ["predict", "--checkpoint", str(image), *images], str(image), "not a readable model file")


def test_evaluate_refuses_a_missing_or_unreadable_model_file(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    refused(capsys, ["evaluate", "--checkpoint", "missing.pt"], "model file not found: missing.pt")
    garbage = tmp_path / "model.pt"
    garbage.write_bytes(b"not a torch file")
    refused(capsys, ["evaluate", "--checkpoint", str(tmp_path)], str(garbage), "not a readable model file")
    refused(capsys, ["evaluate", "--checkpoint", str(garbage), "--worst", "-1"], "--worst must be >= 0")


def test_partition_refuses_missing_data_and_num_top_not_below_the_robots(tmp_path, capsys):
    refused(capsys, ["partition", "--data-dir", str(tmp_path / "missing")], "run config 'data-dir'", "missing")
    refused(capsys, ["partition", "--num-robots", "4", "--num-top", "4"], "run config 'num-top'", "4 robots")


def test_report_refuses_a_missing_folder_and_a_broken_results_file(tmp_path, capsys):
    refused(capsys, ["report", str(tmp_path / "grid")], "no folder", "grid")
    refused(capsys, ["report", str(tmp_path)], "no results.json under", str(tmp_path))
    broken = tmp_path / "run" / "results.json"
    broken.parent.mkdir()
    broken.write_text(json.dumps({"status": "completed"}))
    refused(capsys, ["report", str(tmp_path)], str(broken), "no 'config' object")


# ---------------------------------------------------------------------------- --debug, and bugs
def test_debug_shows_the_traceback_of_a_user_error(tmp_path, capsys):
    assert main(["--debug", "report", str(tmp_path / "grid")]) == 2
    err = capsys.readouterr().err
    assert "Traceback (most recent call last)" in err and "load_results" in err
    assert err.strip().splitlines()[-1] == (f"mtf-grasp report: no folder {tmp_path / 'grid'}: give the folder of "
                                            "an experiments grid or of one run")


def test_a_bug_is_not_dressed_as_a_user_error(monkeypatch):
    from mtf_grasp_app.commands import report

    def broken(args):
        raise KeyError("a bug")

    monkeypatch.setattr(report, "run", broken)
    with pytest.raises(KeyError, match="a bug"):
        main(["report", str(Path.cwd())])

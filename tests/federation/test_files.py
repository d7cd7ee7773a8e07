"""The file system is checked, not trusted.

A run name cannot leave ``output-dir``; a resume cannot change what the checkpoint trained; a run
folder is held by one ServerApp at a time (a stale lock of a dead process is taken over); a new
run never writes over an earlier run's results; a run cut short by a signal says ``interrupted``.
Every case runs the real ServerApp in process.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

from mtf_grasp_app.client_app import app as client_app
from mtf_grasp_app.federation.results import (
    LOCK_FILE,
    RESUMABLE_KEYS,
    RunFolderBusy,
    RunFolderLock,
    check_resume_config,
    clear_stale_lock,
    mark_unfinished,
)
from mtf_grasp_app.settings import ConfigError, RunSettings, load_settings
from strategies import LocalGrid
from tests.federation.test_reliability import node_configs, results, run_config, serve

ONE_ROUND = {"num-server-rounds": 1}


@pytest.fixture(autouse=True)
def _one_thread(monkeypatch):
    monkeypatch.setenv("MTF_GRASP_THREADS", "1")
    torch.set_num_threads(1)


def grid_for(config: dict) -> LocalGrid:
    return LocalGrid(client_app, node_configs(), config)


def test_a_run_name_that_leaves_output_dir_is_refused_before_anything_is_written(tiny_synthetic, tmp_path):
    out = tmp_path / "a" / "b" / "out"
    for name in ("../../../ESCAPED", str(tmp_path / "ABSOLUTE")):
        config = run_config(tiny_synthetic, out, name)
        grid = grid_for(config)
        with pytest.raises(ConfigError) as caught:
            serve(config, grid)
        assert caught.value.key == "run-name" and not grid.delivered
    assert not list(tmp_path.rglob("ESCAPED")) and not (tmp_path / "ABSOLUTE").exists()
    assert not out.exists()


@pytest.mark.slow
def test_a_rerun_with_the_same_run_name_stops_naming_the_folder(tiny_synthetic, tmp_path):
    config = run_config(tiny_synthetic, tmp_path, "once", **ONE_ROUND)
    serve(config)
    folder = tmp_path / "once"
    def contents() -> dict[str, bytes]:
        return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}

    before = contents()
    grid = grid_for(config)
    with pytest.raises(ConfigError) as caught:
        serve(config, grid)
    message = str(caught.value)
    assert caught.value.key == "run-name" and f"run folder {folder} already holds an earlier run" in message
    assert f'resume-from = "{folder}"' in message and "another run-name" in message
    assert not grid.delivered
    assert contents() == before  # nothing overwritten
    assert not (folder / LOCK_FILE).exists()


@pytest.mark.slow
def test_a_folder_without_results_may_be_used(tiny_synthetic, tmp_path):
    # mtf-grasp experiments makes the cell folder (with Flower's logs) before the run
    (tmp_path / "cell" / "flower").mkdir(parents=True)
    config = run_config(tiny_synthetic, tmp_path, "cell", **ONE_ROUND)
    serve(config)
    assert results(config)["status"] == "completed"


_HOLDER = textwrap.dedent("""
    import sys, time
    from mtf_grasp_app.federation.results import RunFolderLock
    lock = RunFolderLock(sys.argv[1]).acquire()
    print("held", flush=True)
    time.sleep(120)
""")


def test_a_second_run_on_a_folder_in_use_stops_naming_the_owner(tiny_synthetic, tmp_path):
    folder = tmp_path / "busy"
    holder = subprocess.Popen([sys.executable, "-c", _HOLDER, str(folder)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        config = run_config(tiny_synthetic, tmp_path, "busy", **ONE_ROUND)
        grid = grid_for(config)
        with pytest.raises(RunFolderBusy) as caught:
            serve(config, grid)
        assert f"run folder {folder} is in use by process {holder.pid}" in str(caught.value)
        assert not grid.delivered and not (folder / "results.json").exists()
        assert not clear_stale_lock(folder)  # a live holder's lock is never cleared
    finally:
        holder.kill()
        holder.wait()


def test_a_lock_in_this_process_is_exclusive_too(tmp_path):
    with RunFolderLock(tmp_path / "r"), pytest.raises(RunFolderBusy, match=f"process {os.getpid()}"):
        RunFolderLock(tmp_path / "r").acquire()
    assert not (tmp_path / "r" / LOCK_FILE).exists()  # released, file removed


def _dead_pid() -> int:
    process = subprocess.Popen([sys.executable, "-c", "pass"])
    process.wait()
    return process.pid


@pytest.mark.slow
def test_a_stale_lock_of_a_dead_process_is_taken_over_with_a_warning(tiny_synthetic, tmp_path, caplog):
    folder = tmp_path / "stale"
    folder.mkdir()
    pid = _dead_pid()
    (folder / LOCK_FILE).write_text(f"{pid} somehost\n")
    config = run_config(tiny_synthetic, tmp_path, "stale", **ONE_ROUND)
    with caplog.at_level(logging.WARNING):
        serve(config)
    assert results(config)["status"] == "completed"
    assert f"stale lock of process {pid} on somehost (no longer running) taken over" in caplog.text
    assert not (folder / LOCK_FILE).exists()


def test_the_lock_is_released_when_a_run_fails(tiny_synthetic, tmp_path):
    every_robot_fails = ",".join(f"{robot}:*:error" for robot in range(4))
    config = run_config(tiny_synthetic, tmp_path, "fails", **{"inject-fault": every_robot_fails})
    with pytest.raises(Exception, match="NotEnoughUpdates|fewer than"):
        serve(config)
    assert results(config)["status"] == "failed"
    assert not (tmp_path / "fails" / LOCK_FILE).exists()


# ---------------------------------------------------------------- resume
@pytest.fixture(scope="module")
def one_round_checkpoint(tiny_synthetic, tmp_path_factory) -> tuple[dict, Path]:
    out = tmp_path_factory.mktemp("resume")
    config = run_config(tiny_synthetic, out, "part", **ONE_ROUND)
    serve(config)
    return config, out / "part" / "checkpoint.pt"


@pytest.mark.slow
@pytest.mark.parametrize(
    "changes, named",
    [
        ({"model": "ggcnn"}, ["model (checkpoint 'grconvnet-lite', now 'ggcnn')"]),
        ({"image-size": 40}, ["image-size (checkpoint 32, now 40)"]),
        ({"seed": 4, "strategy": "fedavg"}, ["strategy (checkpoint 'mtf-avg', now 'fedavg')",
                                             "seed (checkpoint 3, now 4)"]),
        ({"partitioning": "iid"}, ["partitioning (checkpoint 'quantity', now 'iid')"]),
        ({"beta": 0.5, "lambda-dds": 0.9}, ["lambda-dds (checkpoint 0.5, now 0.9)",
                                            "beta (checkpoint 0.8, now 0.5)"]),
        ({"lr": 0.01, "top-epochs": 2}, ["top-epochs (checkpoint 1, now 2)", "lr (checkpoint 0.001, now 0.01)"]),
    ],
)
def test_a_resume_that_changes_training_is_refused_naming_the_keys(one_round_checkpoint, changes, named):
    config, checkpoint = one_round_checkpoint
    resumed = {**config, **changes, "num-server-rounds": 2, "resume-from": str(checkpoint)}
    grid = grid_for(resumed)
    with pytest.raises(ConfigError) as caught:
        serve(resumed, grid)
    assert caught.value.key == "resume-from" and "was trained with another configuration" in str(caught.value)
    for text in named:
        assert text in str(caught.value)
    assert not grid.delivered
    assert results(config)["status"] == "completed"  # the finished run is untouched


def test_a_checkpoint_from_before_synthetic_version_resumes_on_version_1_only(tmp_path):
    # its config has no synthetic-version: the built-in set it trained on was version 1
    old_config = {k: v for k, v in RunSettings().to_run_config().items() if k != "synthetic-version"}
    checkpoint = {"results": {"config": old_config}, "round": 1}
    resume = {"resume-from": str(tmp_path / "checkpoint.pt")}
    with pytest.raises(ConfigError, match=r"synthetic-version \(checkpoint 1, now 3\)"):
        check_resume_config(checkpoint, load_settings(resume, check_paths=False))
    check_resume_config(checkpoint, load_settings({**resume, "synthetic-version": 1}, check_paths=False))
    # a run on a folder of its own reads no built-in labels: the key does not matter
    own = {**old_config, "data-dir": str(tmp_path)}
    check_resume_config({"results": {"config": own}, "round": 1},
                        load_settings({**resume, "data-dir": str(tmp_path)}, check_paths=False))


def test_a_resume_may_change_timeouts_rounds_and_where_results_go(one_round_checkpoint, tmp_path):
    config, checkpoint = one_round_checkpoint
    resumed = {**config, "num-server-rounds": 1, "phase-timeout": 99.0, "node-timeout": 9.0, "run-name": "other",
               "output-dir": str(tmp_path), "evaluate-robots": True, "resume-from": str(checkpoint)}
    serve(resumed)  # a finished run only evaluates again, in its own folder
    assert json.loads((checkpoint.parent / "results.json").read_text())["status"] == "completed"


@pytest.mark.slow
def test_a_resume_with_fewer_rounds_than_the_checkpoint_is_refused(tiny_synthetic, tmp_path):
    config = run_config(tiny_synthetic, tmp_path, "two", **{"num-server-rounds": 2})
    serve(config)
    with pytest.raises(ConfigError, match="holds round 2, more than num-server-rounds = 1"):
        serve({**config, "num-server-rounds": 1, "resume-from": str(tmp_path / "two")})


def test_every_training_key_is_guarded():
    # what a resume may change is an explicit list; a key added to the settings later is guarded
    keys = set(RunSettings().to_run_config())
    assert RESUMABLE_KEYS <= keys
    for key in ("model", "image-size", "strategy", "seed", "partitioning", "beta", "alpha", "num-top",
                "lambda-dds", "lambda-dqs", "top-epochs", "low-epochs", "local-epochs", "lr", "optimizer",
                "dataset", "data-dir", "split", "batch-size", "crop-size", "num-inner-rounds", "relay", "grouping"):
        assert key in keys and key not in RESUMABLE_KEYS, key


# ---------------------------------------------------------------- interruption
class InterruptedGrid(LocalGrid):
    """A LocalGrid cut by Ctrl-C (KeyboardInterrupt) when round 2's group waves start.

    Round 2's first wave (``train.top``) leaves while the server still evaluates and records round 1
    (``MTFGrasp.begin_round``); once a group wave of round 2 leaves, round 1 is on disk.
    """

    def push_messages(self, messages):
        messages = list(messages)
        if any(m.metadata.message_type in ("train", "train.group") and int(m.content["config"]["server-round"]) == 2
               for m in messages):
            raise KeyboardInterrupt
        return super().push_messages(messages)


@pytest.mark.slow
def test_an_interrupted_run_says_interrupted_and_keeps_its_finished_rounds(tiny_synthetic, tmp_path):
    config = run_config(tiny_synthetic, tmp_path, "cut", **{"num-server-rounds": 3})
    with pytest.raises(KeyboardInterrupt):
        serve(config, InterruptedGrid(client_app, node_configs(), config))
    res = results(config)
    assert res["status"] == "interrupted" and [r["round"] for r in res["rounds"]] == [1]
    assert not (tmp_path / "cut" / LOCK_FILE).exists()
    # and it resumes
    serve({**config, "resume-from": str(tmp_path / "cut")})
    assert results(config)["status"] == "completed" and len(results(config)["rounds"]) == 3


def test_mark_unfinished_changes_only_a_run_left_running(tmp_path):
    def write(status: str) -> Path:
        folder = tmp_path / status
        folder.mkdir()
        (folder / "results.json").write_text(json.dumps({"status": status, "final": None}))
        return folder

    running, completed = write("running"), write("completed")
    (running / LOCK_FILE).write_text(f"{_dead_pid()} host\n")  # its ServerApp was killed
    assert mark_unfinished(running, "interrupted", "stopped by SIGTERM")
    assert json.loads((running / "results.json").read_text()) == {"status": "interrupted",
                                                                   "final": {"error": "stopped by SIGTERM"}}
    assert not (running / LOCK_FILE).exists()
    assert not mark_unfinished(completed, "failed", "x")
    assert json.loads((completed / "results.json").read_text())["status"] == "completed"
    assert not mark_unfinished(tmp_path / "missing", "failed", "x")
    held = tmp_path / "held"
    held.mkdir()
    (held / "results.json").write_text(json.dumps({"status": "running"}))
    data = (held / "results.json").read_text()
    with RunFolderLock(held):  # a live ServerApp records its own end
        assert not mark_unfinished(held, "failed", "x")
    assert (held / "results.json").read_text() == data

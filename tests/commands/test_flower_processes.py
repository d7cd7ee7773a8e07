"""The commands' hold on Flower's processes: signals, bounded waits, dead runs.

Fast checks with stand-ins: a fake ``flwr`` on ``PATH``, ``sleep`` processes carrying a
``FLWR_HOME``. The real SIGTERM/SIGINT runs and the dead SuperExec are in ``test_signals.py`` (slow).
"""

from __future__ import annotations

import json
import os
import signal
import stat
import subprocess
import time

import pytest

from mtf_grasp_app.commands import processes as processes_module
from mtf_grasp_app.commands import simulate as simulate_module
from mtf_grasp_app.commands.flwr_cli import FlowerRunError, flwr_run, run_status
from mtf_grasp_app.commands.processes import FlowerProcesses, Interrupted, processes_of, stop_on_signals
from mtf_grasp_app.commands.run_folders import fix_run_folder
from mtf_grasp_app.settings import ConfigError

FAKE_FLWR = """#!/bin/sh
# stands in for flwr: 'run' starts run 42 and then streams nothing; 'ls' says it is still running
case "$1" in
  run) echo "Successfully started run 42"; exec sleep 300 ;;
  ls) echo '{"runs": [{"status": "running"}]}' ;;
  stop) echo "stopped" >> "$(dirname "$0")/stopped" ;;
esac
"""


@pytest.fixture
def fake_flwr(tmp_path) -> dict[str, str]:
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    script = bin_dir / "flwr"
    script.write_text(FAKE_FLWR)
    script.chmod(script.stat().st_mode | stat.S_IEXEC)
    return {**os.environ, "PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}", "FLWR_HOME": str(tmp_path / "home")}


@pytest.mark.slow
def test_a_dead_essential_process_ends_the_wait_at_once_and_stops_the_run(fake_flwr, tmp_path):
    answers = iter([None, "flower-superexec started by superlink (pid 1) exited"])
    started = time.monotonic()
    with pytest.raises(FlowerRunError, match=r"run 42 cannot finish: flower-superexec started by superlink"):
        flwr_run(fake_flwr, watch=lambda: next(answers), timeout=600)
    assert time.monotonic() - started < 60  # not the 300 s the stream would last
    assert (tmp_path / "bin" / "stopped").is_file()  # the run was asked to stop
    assert processes_of(tmp_path / "home") == []  # and flwr run itself is gone


def test_a_run_past_its_deadline_is_a_clear_failure(fake_flwr):
    with pytest.raises(FlowerRunError, match=r"run 42 cannot finish: the run did not end within 2s"):
        flwr_run(fake_flwr, timeout=2)


@pytest.mark.slow
def test_run_status_waits_a_bounded_time(fake_flwr):
    started = time.monotonic()
    assert run_status(fake_flwr, 42, timeout=3) == "running"
    assert time.monotonic() - started < 30


def test_dead_reports_an_essential_process_that_exited(tmp_path):
    processes = FlowerProcesses(dict(os.environ), tmp_path)
    processes.start("robot", ["sleep", "0.1"])  # not essential: a robot may die
    essential = processes.start("superlink", ["sleep", "0.5"], essential=True)
    assert processes.dead() is None
    essential.wait()
    time.sleep(0.2)
    assert processes.dead() == f"superlink (pid {essential.pid}) exited with 0; see {tmp_path / 'superlink.log'}"
    processes.stop()


def test_stop_leaves_no_process_of_its_flwr_home(tmp_path):
    home = tmp_path / "home"
    env = {**os.environ, "FLWR_HOME": str(home)}
    processes = FlowerProcesses(env, tmp_path / "logs")
    processes.start("superlink", ["sleep", "300"])
    # a grandchild in a session of its own, as Flower's SuperExec and Ray's processes are
    stray = subprocess.Popen(["sleep", "300"], env=env, start_new_session=True)
    # one that ignores SIGTERM must still go
    stubborn = subprocess.Popen(["sh", "-c", "trap '' TERM; sleep 300"], env=env, start_new_session=True)
    deadline = time.monotonic() + 30  # sh forks its sleep when the (possibly busy) machine gets to it
    while len(processes_of(home)) < 4 and time.monotonic() < deadline:
        time.sleep(0.1)
    assert len(processes_of(home)) == 4  # sleep, sleep, and sh with its sleep (which inherits the ignored TERM)
    processes.stop(timeout=2)
    assert processes_of(home) == []
    assert stray.wait(timeout=5) == -signal.SIGTERM
    stubborn.wait(timeout=5)


def test_stop_processes_of_looks_again_after_a_scan_that_missed_a_process(tmp_path, monkeypatch):
    home = tmp_path / "home"
    sleeper = subprocess.Popen(["sleep", "300"], env={**os.environ, "FLWR_HOME": str(home)})
    try:
        deadline = time.monotonic() + 30
        while sleeper.pid not in processes_module.processes_of(home) and time.monotonic() < deadline:
            time.sleep(0.05)
        real_scan, scans = processes_module.processes_of, []

        def first_scan_misses(h):  # as a scan that falls inside the process's exec would
            scans.append(h)
            return [] if len(scans) == 1 else real_scan(h)

        monkeypatch.setattr(processes_module, "processes_of", first_scan_misses)
        assert processes_module.stop_processes_of(home, timeout=10) == []  # none had to be killed
        assert sleeper.wait(timeout=5) == -signal.SIGTERM
    finally:
        sleeper.kill()
        sleeper.wait()


def test_a_stop_signal_becomes_interrupted_and_waits_for_the_cleanup(tmp_path):
    before = signal.getsignal(signal.SIGTERM)  # the suite's own (tests/conftest.py)
    with pytest.raises(Interrupted) as caught, stop_on_signals():
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)  # the handler raises before this ends
    assert caught.value.signum == signal.SIGTERM
    cleaned = []
    with pytest.raises(Interrupted), stop_on_signals():
        with processes_module.cleaning_up():
            os.kill(os.getpid(), signal.SIGHUP)
            time.sleep(0.2)
            cleaned.append("done")  # not cut short
    assert cleaned == ["done"]
    assert signal.getsignal(signal.SIGTERM) is before  # handlers restored


def test_fix_run_folder_names_the_folder_before_flower_starts(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    values, run_dir = fix_run_folder({"strategy": "fedavg", "seed": 2})
    assert values["output-dir"] == str(tmp_path / "outputs")
    assert values["run-name"].startswith("fedavg-synthetic-quantity-beta0.5-seed2-")
    assert run_dir == tmp_path / "outputs" / values["run-name"]
    checkpoint = tmp_path / "old" / "checkpoint.pt"
    with pytest.raises(ConfigError, match="resume-from"):  # the ServerApp's own check, before Flower starts
        fix_run_folder({"resume-from": str(checkpoint)})
    checkpoint.parent.mkdir()
    checkpoint.write_bytes(b"")
    values, run_dir = fix_run_folder({"resume-from": str(checkpoint)})
    assert run_dir == tmp_path / "old" and "run-name" not in values
    with pytest.raises(ConfigError, match="run-name"):
        fix_run_folder({"run-name": "../x"})
    with pytest.raises(ConfigError, match="optimizer"):  # before Flower starts, not in the ServerApp
        fix_run_folder({"strategy": "fednova", "optimizer": "adam"})


def test_simulate_marks_a_run_cut_by_a_signal_interrupted(tmp_path, monkeypatch):
    run_dir = tmp_path / "out" / "cut"

    def killed_mid_run(env, run_config=None, **_):
        run_dir.mkdir(parents=True)
        (run_dir / "results.json").write_text(json.dumps({"status": "running", "rounds": [{"round": 1}]}))
        raise Interrupted(signal.SIGTERM)

    monkeypatch.setattr(simulate_module, "flwr_run", killed_mid_run)
    monkeypatch.setattr(FlowerProcesses, "superlink", lambda *a, **k: None)
    with pytest.raises(Interrupted):
        simulate_module.simulate({"output-dir": str(tmp_path / "out"), "run-name": "cut"}, work_dir=tmp_path / "f")
    res = json.loads((run_dir / "results.json").read_text())
    assert res["status"] == "interrupted" and res["rounds"] == [{"round": 1}]


def test_simulate_marks_a_run_left_running_failed(tmp_path, monkeypatch):
    run_dir = tmp_path / "out" / "dead"

    def server_app_died(env, run_config=None, **_):
        run_dir.mkdir(parents=True)
        (run_dir / "results.json").write_text(json.dumps({"status": "running"}))
        return 7, "finished:failed"

    monkeypatch.setattr(simulate_module, "flwr_run", server_app_died)
    monkeypatch.setattr(FlowerProcesses, "superlink", lambda *a, **k: None)
    status, _ = simulate_module.simulate({"output-dir": str(tmp_path / "out"), "run-name": "dead"},
                                         work_dir=tmp_path / "f")
    assert status == "finished:failed"
    res = json.loads((run_dir / "results.json").read_text())
    assert res["status"] == "failed" and "finished:failed" in res["final"]["error"]


def test_simulate_command_refuses_a_bad_value_before_flower_starts(tmp_path, monkeypatch, capsys):
    from mtf_grasp_app.commands import main

    monkeypatch.setattr(FlowerProcesses, "superlink", lambda *a, **k: pytest.fail("Flower was started"))
    assert main(["simulate", "--work-dir", str(tmp_path), "--run-config", "strategy=fedavg"]) == 2
    assert 'run config \'strategy\': --run-config \'strategy=fedavg\'' in capsys.readouterr().err
    assert main(["simulate", "--work-dir", str(tmp_path), "--run-config", 'run-name="../x"']) == 2
    assert "run config 'run-name'" in capsys.readouterr().err

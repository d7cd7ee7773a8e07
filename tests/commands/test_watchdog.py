"""The watchdog of a command's Flower processes, and the wait for processes that no scan shows any more.

These use ``sleep`` and ``sh`` in place of Flower's processes: they run in sessions of their own and
carry the command's ``FLWR_HOME``, as the SuperLink, its SuperExec and Ray's processes do. The real
runs killed with SIGKILL are in ``tests/commands/test_signals.py`` (slow).
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

from mtf_grasp_app.commands import processes as processes_module
from mtf_grasp_app.commands.processes import FlowerProcesses, processes_of, stop_processes_of
from mtf_grasp_app.federation.results import LOCK_FILE, RunFolderLock

# A command that starts two processes of FLWR_HOME and then waits to be killed; the first holds
# the run folder's lock, as the ServerApp does.
COMMAND = textwrap.dedent("""
    import os, subprocess, sys, time
    from pathlib import Path
    from mtf_grasp_app.commands.processes import FlowerProcesses
    home, logs, run_dir = sys.argv[1:]
    env = {**os.environ, "FLWR_HOME": home}
    processes = FlowerProcesses(env, Path(logs))
    processes.watch_run_folder(Path(run_dir))
    holder = ("import sys, time; from mtf_grasp_app.federation.results import RunFolderLock; "
              "RunFolderLock(sys.argv[1]).acquire(); print('locked', flush=True); time.sleep(300)")
    processes.start("serverapp", [sys.executable, "-c", holder, run_dir])
    subprocess.Popen(["sleep", "300"], env=env, start_new_session=True)  # a grandchild of its own session
    print("started", flush=True)
    time.sleep(300)
""")


def wait_until(condition, timeout: float = 60.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.1)
    return condition()


def watchdogs_of(home: Path) -> list[int]:
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                argv = (entry / "cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            if b"mtf_grasp_app.commands.watchdog" in argv and str(home).encode() in argv:
                found.append(int(entry.name))
    return found


def test_a_killed_command_takes_its_processes_with_it_and_its_run_is_marked_interrupted(tmp_path):
    home, logs, run_dir = tmp_path / "home", tmp_path / "logs", tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "results.json").write_text(json.dumps({"status": "running", "rounds": [{"round": 1}]}))
    command = subprocess.Popen([sys.executable, "-c", COMMAND, str(home), str(logs), str(run_dir)],
                               stdout=subprocess.PIPE, text=True, start_new_session=True)
    try:
        assert command.stdout is not None and command.stdout.readline() == "started\n"
        assert wait_until(lambda: len(processes_of(home)) == 2 and (run_dir / LOCK_FILE).is_file())
        assert wait_until(lambda: "locked" in (logs / "serverapp.log").read_text())
        assert watchdogs_of(home)
        os.killpg(command.pid, signal.SIGKILL)  # the command and its process group; nothing is caught
        command.wait(timeout=10)
        assert wait_until(lambda: processes_of(home) == [] and watchdogs_of(home) == []), processes_of(home)
    finally:
        if command.poll() is None:
            os.killpg(command.pid, signal.SIGKILL)
        for pid in processes_of(home):
            os.kill(pid, signal.SIGKILL)
    results = json.loads((run_dir / "results.json").read_text())
    assert results["status"] == "interrupted", results
    assert "the command that started the run died" in results["final"]["error"]
    assert not (run_dir / LOCK_FILE).exists()
    with RunFolderLock(run_dir):  # free for a resume
        pass
    assert "the command died" in (logs / "watchdog.log").read_text()


def test_a_command_that_stops_its_processes_releases_its_watchdog(tmp_path):
    home = tmp_path / "home"
    processes = FlowerProcesses({**os.environ, "FLWR_HOME": str(home)}, tmp_path / "logs")
    processes.start("superlink", ["sleep", "300"])
    assert wait_until(lambda: len(watchdogs_of(home)) == 1)
    processes.stop(timeout=5)
    assert processes_of(home) == []
    assert wait_until(lambda: watchdogs_of(home) == [], timeout=10)
    assert "the command died" not in (tmp_path / "logs" / "watchdog.log").read_text()


def test_no_watchdog_without_a_flwr_home(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "FLWR_HOME"}
    processes = FlowerProcesses(env, tmp_path)
    processes.start("robot", ["sleep", "0.1"])
    assert not (tmp_path / "watchdog.log").exists()
    processes.stop()


def test_a_process_seen_before_is_waited_for_when_no_scan_shows_it(tmp_path, monkeypatch):
    # An exiting process frees its memory (so its environment reads empty) before it closes its
    # files: it can hold a run folder's lock while no scan finds it. Here every scan misses it.
    slow_to_exit = subprocess.Popen(["sh", "-c", "trap 'sleep 1; exit 0' TERM; while :; do sleep 0.1; done"],
                                    start_new_session=True)
    try:
        time.sleep(0.3)  # sh has set its trap
        monkeypatch.setattr(processes_module, "processes_of", lambda home: [])
        started = time.monotonic()
        assert stop_processes_of(tmp_path / "home", timeout=20, known=[slow_to_exit.pid]) == []
        assert time.monotonic() - started >= 0.9  # it waited for the trap's second
        assert wait_until(lambda: slow_to_exit.poll() is not None, timeout=1)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(slow_to_exit.pid, signal.SIGKILL)
        slow_to_exit.wait()


def test_a_pid_is_the_same_process_only_with_its_start_time():
    sleeper = subprocess.Popen(["sleep", "300"])
    try:
        started = processes_module._start_time(sleeper.pid)
        assert started is not None and processes_module._running(sleeper.pid, started)
        # a later process given the same PID has another start time: never waited for, never signalled
        assert not processes_module._running(sleeper.pid, str(int(started) - 1))
    finally:
        sleeper.kill()
        sleeper.wait()
    assert not processes_module._running(sleeper.pid, started)

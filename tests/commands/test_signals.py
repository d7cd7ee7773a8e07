"""Real runs stopped by a signal or a dead process (slow).

``mtf-grasp simulate`` and ``mtf-grasp deploy-local`` run as the user starts them, in a process of
their own; a SIGTERM (``timeout 50 mtf-grasp simulate …``) or SIGINT (Ctrl-C) mid-run must leave no
process behind (none carrying the run's FLWR_HOME, none under its RAY_TMPDIR) and a results.json
that says ``interrupted``. A deployment whose SuperExec dies is a clear failure at once.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest

from mtf_grasp_app.commands.deploy_local import deploy_local, robot_node_configs
from mtf_grasp_app.commands.flwr_cli import FlowerRunError
from mtf_grasp_app.commands.processes import _children_by_parent_flag, processes_of

pytestmark = pytest.mark.slow

QUICK = 'top-epochs=1 low-epochs=1 image-size=32 evaluate-robots=false num-server-rounds=100'
START_TIMEOUT = 600.0  # seconds until round 1 is recorded, on a loaded 2-core machine


@pytest.fixture
def ray_tmpdir():
    # short (Ray's socket paths must fit 107 bytes) and this test's own, to look for survivors
    path = Path(tempfile.mkdtemp(prefix="mtfray", dir="/tmp"))
    yield path
    shutil.rmtree(path, ignore_errors=True)


def processes_under(folder: Path) -> list[str]:
    """Command lines of live processes that name ``folder`` (Ray's carry its session folder)."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and int(entry.name) != os.getpid():
            try:
                cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
                state = (entry / "stat").read_text().rsplit(")", 1)[1].split()[0]
            except OSError:
                continue
            if str(folder) in cmdline and state != "Z":
                found.append(cmdline[:120])
    return found


def wait_for_round(results_path: Path, command: subprocess.Popen, server_round: int = 1) -> None:
    deadline = time.monotonic() + START_TIMEOUT
    while time.monotonic() < deadline:
        assert command.poll() is None, f"the command ended early ({command.returncode})"
        try:
            if len(json.loads(results_path.read_text())["rounds"]) >= server_round:
                return
        except (OSError, ValueError, KeyError):
            pass
        time.sleep(0.5)
    pytest.fail(f"round {server_round} not recorded in {results_path} within {START_TIMEOUT:.0f}s")


def stop_and_check(command: subprocess.Popen, sig: int, work_dir: Path, ray_tmpdir: Path, results_path: Path):
    home = work_dir / "flwr-home"
    assert processes_of(home)  # the run's processes are there
    started = time.monotonic()
    command.send_signal(sig)
    returncode = command.wait(timeout=120)
    seconds = time.monotonic() - started
    output = (work_dir.parent / "command.log").read_text()
    assert returncode == 128 + sig, output[-3000:]
    assert processes_of(home) == []
    assert processes_under(ray_tmpdir) == []
    assert processes_under(work_dir) == []
    res = json.loads(results_path.read_text())
    assert res["status"] == "interrupted" and res["rounds"], res
    assert not (results_path.parent / ".lock").exists()
    return seconds, output


def mtf_grasp(args: list[str], ray_tmpdir: Path, log_path: Path) -> subprocess.Popen:
    """The command as a user starts it, its output in ``log_path`` (a pipe left unread would fill)."""
    env = {**os.environ, "RAY_TMPDIR": str(ray_tmpdir), "OMP_NUM_THREADS": "1", "MTF_GRASP_THREADS": "1"}
    script = Path(sys.executable).parent / "mtf-grasp"
    with log_path.open("w") as sink:
        return subprocess.Popen([str(script), *args], stdout=sink, stderr=subprocess.STDOUT, env=env,
                                start_new_session=True)


def test_sigterm_to_simulate_stops_everything_and_marks_the_run_interrupted(tiny_synthetic, tmp_path, ray_tmpdir):
    out, work_dir = tmp_path / "out", tmp_path / "flower"
    command = mtf_grasp(["simulate", "--work-dir", str(work_dir), "--run-config",
                         f'data-dir="{tiny_synthetic}" output-dir="{out}" run-name="cut" {QUICK}'],
                        ray_tmpdir, tmp_path / "command.log")
    try:
        wait_for_round(out / "cut" / "results.json", command)
        seconds, output = stop_and_check(command, signal.SIGTERM, work_dir, ray_tmpdir, out / "cut" / "results.json")
    finally:
        if command.poll() is None:
            os.killpg(command.pid, signal.SIGKILL)
    assert "stopped by SIGTERM" in output
    print(f"simulate stopped {seconds:.1f}s after SIGTERM")


def test_sigint_to_deploy_local_stops_everything_and_marks_the_run_interrupted(tiny_synthetic, tmp_path,
                                                                               ray_tmpdir):
    out, work_dir = tmp_path / "out", tmp_path / "flower"
    command = mtf_grasp(["deploy-local", "--num-robots", "3", "--work-dir", str(work_dir), "--run-config",
                         f'data-dir="{tiny_synthetic}" output-dir="{out}" run-name="cut" num-top=1 '
                         f'node-timeout=300.0 {QUICK}'], ray_tmpdir, tmp_path / "command.log")
    try:
        wait_for_round(out / "cut" / "results.json", command)
        seconds, output = stop_and_check(command, signal.SIGINT, work_dir, ray_tmpdir, out / "cut" / "results.json")
    finally:
        if command.poll() is None:
            os.killpg(command.pid, signal.SIGKILL)
    assert "stopped by SIGINT" in output
    print(f"deploy-local stopped {seconds:.1f}s after SIGINT")


def test_a_deployment_whose_superexec_dies_fails_at_once(tiny_synthetic, tmp_path):
    out, work_dir = tmp_path / "out", tmp_path / "flower"
    results_path = out / "dead" / "results.json"
    killed: list[int] = []

    def kill_the_superexec_after_the_ranking() -> None:
        deadline = time.monotonic() + START_TIMEOUT
        while time.monotonic() < deadline and not results_path.is_file():
            time.sleep(0.3)
        superlink = [p for p in processes_of(work_dir / "flwr-home")
                     if b"flower-superlink" in Path(f"/proc/{p}/cmdline").read_bytes()]
        for pid in _children_by_parent_flag(superlink[0]):  # the SuperExec that runs the ServerApp
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)

    killer = threading.Thread(target=kill_the_superexec_after_the_ranking, daemon=True)
    killer.start()
    config = {"data-dir": str(tiny_synthetic), "output-dir": str(out), "run-name": "dead", "num-top": 1,
              "min-robots": 2, "top-epochs": 1, "low-epochs": 1, "image-size": 32, "evaluate-robots": False,
              "num-server-rounds": 100, "node-timeout": 300.0}
    started = time.monotonic()
    with pytest.raises(FlowerRunError, match=r"cannot finish: flower-superexec started by superlink \(pid \d+\)"):
        deploy_local(config, robot_node_configs(2), work_dir)
    killer.join(timeout=10)
    assert killed
    assert processes_of(work_dir / "flwr-home") == []
    res = json.loads(results_path.read_text())
    # the ServerApp (killed with its SuperExec's children, or still waiting) never said so itself
    assert res["status"] in ("failed", "interrupted"), res["status"]
    print(f"dead SuperExec reported {time.monotonic() - started:.1f}s after the run started")

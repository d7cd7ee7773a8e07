"""Real runs stopped by a signal or a dead process (slow).

``mtf-grasp simulate`` and ``mtf-grasp deploy-local`` run as the user starts them, in a process of
their own; a SIGTERM (``timeout 50 mtf-grasp simulate …``) or SIGINT (Ctrl-C) mid-run must leave no
process behind (none carrying the run's FLWR_HOME, none under its RAY_TMPDIR) and a results.json
that says ``interrupted``. A deployment whose SuperExec dies is a clear failure at once.

A SIGKILL, which the command cannot catch, leaves no process either (its watchdog stops them), the
run ``interrupted`` and its folder free for ``resume-from``. SIGTERM at seeded moments of a short
run (6 in the suite, ``MTF_GRASP_SIGTERM_MOMENTS`` more), from the command's start-up to after its end,
always leaves ``interrupted`` (or ``completed``) and no lock.
"""

from __future__ import annotations

import json
import os
import random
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
from mtf_grasp_app.federation.processes import pid_alive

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


# ---------------------------------------------------------------- SIGKILL: the watchdog stops everything

SHORT = 'top-epochs=1 low-epochs=1 image-size=32 evaluate-robots=false'
GONE_TIMEOUT = 90.0  # seconds for a killed command's processes to be gone, on a loaded 2-core machine
KILLED_RUN_ROUNDS = 4  # rounds of a run killed after its first


def processes_of_the_run(work_dir: Path, ray_tmpdir: Path) -> list[str]:
    """Every live process of a run: carrying its FLWR_HOME, or naming its work folder or Ray folder.

    The watchdog names the run's FLWR_HOME (inside ``work_dir``) on its command line.
    """
    home = work_dir / "flwr-home"
    return [f"pid {pid}" for pid in processes_of(home)] + processes_under(ray_tmpdir) + processes_under(work_dir)


def kill_and_check(command: subprocess.Popen, work_dir: Path, ray_tmpdir: Path, run_dir: Path) -> float:
    """SIGKILL the command alone, as ``kill -9`` or the OOM killer would; check what it leaves.

    Returns the seconds until the last process of the run was gone.
    """
    before = processes_of(work_dir / "flwr-home")
    assert before  # the SuperLink, its SuperExec, flwr-simulation or the SuperNodes, Ray's processes
    started = time.monotonic()
    os.kill(command.pid, signal.SIGKILL)
    assert command.wait(timeout=30) == -signal.SIGKILL
    deadline = started + GONE_TIMEOUT
    while processes_of_the_run(work_dir, ray_tmpdir) and time.monotonic() < deadline:
        time.sleep(0.2)
    seconds = time.monotonic() - started
    assert processes_of_the_run(work_dir, ray_tmpdir) == [], [p.read_text() for p in work_dir.rglob("watchdog.log")]
    assert not any(pid_alive(pid) for pid in before)
    res = json.loads((run_dir / "results.json").read_text())
    assert res["status"] == "interrupted" and res["rounds"], res["status"]
    assert not (run_dir / ".lock").exists()
    return seconds


def resume(command_args: list[str], run_dir: Path, tmp_path: Path, ray_tmpdir: Path) -> dict:
    """Run ``command_args`` with ``resume-from`` the run folder to its end; its results."""
    log_path = tmp_path / "resume.log"
    command = mtf_grasp(command_args, ray_tmpdir, log_path)
    try:
        returncode = command.wait(timeout=START_TIMEOUT)
    finally:
        if command.poll() is None:
            os.killpg(command.pid, signal.SIGKILL)
    assert returncode == 0, log_path.read_text()[-3000:]
    assert "RunFolderBusy" not in log_path.read_text()
    return json.loads((run_dir / "results.json").read_text())


def wait_for_checkpoint(run_dir: Path, command: subprocess.Popen) -> None:
    """Round 1 recorded and its checkpoint written (the checkpoint comes right after results.json)."""
    wait_for_round(run_dir / "results.json", command)
    deadline = time.monotonic() + 60
    while not (run_dir / "checkpoint.pt").is_file() and time.monotonic() < deadline:
        time.sleep(0.2)
    assert (run_dir / "checkpoint.pt").is_file()
    time.sleep(1.0)  # the checkpoint's write is atomic (a rename): done once it is there


@pytest.mark.parametrize("command_name, extra", [("simulate", ""), ("deploy-local", " node-timeout=300.0")],
                         ids=["simulate", "deploy-local"])
def test_sigkill_leaves_no_process_and_the_run_resumes(command_name, extra, tiny_synthetic, tmp_path, ray_tmpdir):
    out, work_dir = tmp_path / "out", tmp_path / "flower"
    run_dir = out / "cut"
    # four rounds: the kill comes after round 1, and rounds 2-4 outlast the watchdog's stop even on tiny data
    config = (f'data-dir="{tiny_synthetic}" output-dir="{out}" {SHORT} num-top=1{extra} '
              f'num-server-rounds={KILLED_RUN_ROUNDS}')
    command = mtf_grasp([command_name, "--num-robots", "3", "--work-dir", str(work_dir), "--run-config",
                         f'{config} run-name="cut"'], ray_tmpdir, tmp_path / "command.log")
    try:
        wait_for_checkpoint(run_dir, command)
        seconds = kill_and_check(command, work_dir, ray_tmpdir, run_dir)
    finally:
        if command.poll() is None:
            os.killpg(command.pid, signal.SIGKILL)
    res = resume([command_name, "--num-robots", "3", "--work-dir", str(tmp_path / "flower-resumed"),
                  "--run-config", f'{config} resume-from="{run_dir}"'], run_dir, tmp_path, ray_tmpdir)
    assert res["status"] == "completed" and [r["round"] for r in res["rounds"]] == list(range(1, KILLED_RUN_ROUNDS + 1))
    print(f"{command_name}'s processes gone {seconds:.1f}s after SIGKILL")


# ---------------------------------------------------------------- SIGTERM at any moment of a run

# A one-round run of 2 robots; SIGTERM comes at a seeded random share of the full run's length, most
# of them early (start-up is where most can go wrong, and each costs only its share), some in the
# round, about one after the end. Each case costs about a third of a full run (20 cases with a full run
# of 52 s: 9.8 minutes in all on 2 busy cores), so the suite takes the first 6 of the seeded draws and
# MTF_GRASP_SIGTERM_MOMENTS=20 runs the whole drill.
FULL = f'{SHORT} num-top=1 num-server-rounds=1'
_rng = random.Random(20)
SIGTERM_SHARES = sorted(round(1.1 * _rng.random() ** 2, 3)
                        for _ in range(int(os.environ.get("MTF_GRASP_SIGTERM_MOMENTS", "6"))))


@pytest.fixture(scope="module")
def full_run_seconds(tiny_synthetic, tmp_path_factory) -> float:
    """Seconds a whole short run takes here, from the command's start to its exit; it completes."""
    tmp_path = tmp_path_factory.mktemp("full-run")
    ray_tmp = Path(tempfile.mkdtemp(prefix="mtfray", dir="/tmp"))
    out = tmp_path / "out"
    started = time.monotonic()
    command = mtf_grasp(["simulate", "--num-robots", "2", "--work-dir", str(tmp_path / "flower"), "--run-config",
                         f'data-dir="{tiny_synthetic}" output-dir="{out}" run-name="full" {FULL}'],
                        ray_tmp, tmp_path / "command.log")
    try:
        returncode = command.wait(timeout=START_TIMEOUT)
    finally:
        if command.poll() is None:
            os.killpg(command.pid, signal.SIGKILL)
        shutil.rmtree(ray_tmp, ignore_errors=True)
    assert returncode == 0, (tmp_path / "command.log").read_text()[-3000:]
    assert json.loads((out / "full" / "results.json").read_text())["status"] == "completed"
    assert not (out / "full" / ".lock").exists()
    return time.monotonic() - started


@pytest.mark.parametrize("share", SIGTERM_SHARES, ids=[f"at-{s:.3f}" for s in SIGTERM_SHARES])
def test_sigterm_at_any_moment_leaves_the_run_interrupted_or_completed_and_no_lock(
        share, full_run_seconds, tiny_synthetic, tmp_path, ray_tmpdir):
    out, work_dir = tmp_path / "out", tmp_path / "flower"
    run_dir = out / "cut"
    command = mtf_grasp(["simulate", "--num-robots", "2", "--work-dir", str(work_dir), "--run-config",
                         f'data-dir="{tiny_synthetic}" output-dir="{out}" run-name="cut" {FULL}'],
                        ray_tmpdir, tmp_path / "command.log")
    try:
        moment = time.monotonic() + share * full_run_seconds
        while time.monotonic() < moment and command.poll() is None:
            time.sleep(0.05)
        if command.poll() is None:
            command.send_signal(signal.SIGTERM)
        returncode = command.wait(timeout=180)
    finally:
        if command.poll() is None:
            os.killpg(command.pid, signal.SIGKILL)
    output = (tmp_path / "command.log").read_text()
    # -SIGTERM: the signal came before the command set its handler, when it had started nothing
    assert returncode in (0, 128 + signal.SIGTERM, -signal.SIGTERM), output[-3000:]
    assert processes_of_the_run(work_dir, ray_tmpdir) == []
    assert not (run_dir / ".lock").exists(), output[-3000:]
    results = run_dir / "results.json"
    if returncode == 0:
        assert json.loads(results.read_text())["status"] == "completed"
    elif results.exists():
        assert json.loads(results.read_text())["status"] in ("interrupted", "completed"), output[-3000:]
    else:  # stopped before the ServerApp wrote anything: nothing to mark, nothing left to resume
        assert not (run_dir / "checkpoint.pt").exists()
    print(f"SIGTERM at {share:.3f} x {full_run_seconds:.0f}s: exit {returncode}, "
          f"{json.loads(results.read_text())['status'] if results.exists() else 'no results.json'}")

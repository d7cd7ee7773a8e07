"""The ``flwr`` command line for a run: its environment, its SuperLink connection, ``flwr run`` and ``flwr ls``.

:func:`flwr_run` runs ``flwr run APP CONNECTION --stream`` with a deadline and a watch on the
run's essential processes, and reads the final status with ``flwr ls`` (:func:`run_status`),
because ``flwr run --stream`` exits 0 even when the ServerApp crashed. A run whose essential
process died, or that passed its deadline, is asked to stop (``flwr stop``) and reported as a
:class:`FlowerRunError`, never left ``running``. :func:`flower_env` and :func:`write_connection`
give each command a ``FLWR_HOME`` of its own, with nothing fetched at run time.
"""

from __future__ import annotations

import json
import logging
import os
import queue
import re
import shlex
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path

from flwr.common import log

from mtf_grasp_app.commands.processes import config_arg, signal_group
from mtf_grasp_app.federation.roots import ROBOT_ROOT_ENV, SERVER_ROOT_ENV

__all__ = ["APP_DIR", "CONNECTION", "WATCH_INTERVAL", "FlowerRunError", "flower_env", "flwr_run", "run_status",
           "write_connection"]

APP_DIR = Path(__file__).resolve().parents[2]  # the folder holding pyproject.toml
#: Name of the one SuperLink connection in a command's ``FLWR_HOME/config.toml``.
CONNECTION = "mtf-grasp"
#: Seconds between two checks that a run's essential processes are alive.
WATCH_INTERVAL = 2.0


class FlowerRunError(RuntimeError):
    """A Flower run could not end normally: an essential process died, or the deadline passed."""


def flower_env(home: Path, base: Mapping[str, str] | None = None) -> dict[str, str]:
    """Environment for Flower commands: own FLWR_HOME and Ray folder, nothing fetched at run time.

    No telemetry, no update check, no per-run dependency installation (which would download a
    CUDA torch).

    The folder of the running interpreter goes first on ``PATH`` so that ``flwr``,
    ``flower-superlink`` and the processes they start (``flower-superexec``, ``flwr-clientapp``)
    come from this environment even when it was never activated (``.venv/bin/python -m ...``).
    """
    env = dict(os.environ if base is None else base)
    scripts = str(Path(sys.executable).parent)
    env["PATH"] = os.pathsep.join([scripts, *[p for p in env.get("PATH", "").split(os.pathsep) if p and p != scripts]])
    ray_tmp = Path(tempfile.gettempdir()) / f"mtf-ray-{os.getuid()}"
    ray_tmp.mkdir(parents=True, exist_ok=True)
    env.update({
        "FLWR_HOME": str(home),
        "FLWR_TELEMETRY_ENABLED": "0",
        "FLWR_DISABLE_UPDATE_CHECK": "1",
        "FLWR_DISABLE_RUNTIME_DEPENDENCY_INSTALLATION": "1",
        "RAY_TMPDIR": env.get("RAY_TMPDIR", str(ray_tmp)),
        "PYTHONUNBUFFERED": "1",
    })
    # The processes started here (SuperLink, SuperNodes, their ServerApp and ClientApps) run on this
    # machine for its operator's own run: every path the operator can read is fair game (roots: /).
    # A variable the operator set is kept. A remote SuperLink's apps never see this environment.
    for variable in (SERVER_ROOT_ENV, ROBOT_ROOT_ENV):
        env.setdefault(variable, os.sep)
    return env


def write_connection(home: Path, address: str, name: str = CONNECTION, root_certificates: Path | None = None) -> None:
    """Write ``FLWR_HOME/config.toml`` with one SuperLink connection (insecure unless certificates)."""
    home.mkdir(parents=True, exist_ok=True)
    lines = ["[superlink]", f'default = "{name}"', "", f"[superlink.{name}]", f'address = "{address}"']
    if root_certificates is None:
        lines.append("insecure = true")
    else:
        lines.append(f'root-certificates = "{root_certificates}"')
    (home / "config.toml").write_text("\n".join(lines) + "\n")


def flwr_run(env: Mapping[str, str], connection: str = CONNECTION, app_dir: Path = APP_DIR,
             run_config: Mapping[str, object] | None = None, federation_config: Mapping[str, object] | None = None,
             log_path: Path | None = None, timeout: float = 7200,
             watch: Callable[[], str | None] | None = None, echo: bool = True) -> tuple[int, str]:
    """``flwr run APP CONNECTION --stream``; return the run id and the final status from ``flwr ls``.

    Parameters
    ----------
    echo : bool
        Copy the run's stream to stdout (it always goes to ``log_path``); off when several runs
        stream at once.
    timeout : float
        Seconds the run may take; past them ``flwr run`` is stopped and the run reported.
    watch : callable, optional
        Called every :data:`WATCH_INTERVAL` seconds while the run streams; a non-None answer (why
        the run cannot go on, e.g. :meth:`FlowerProcesses.dead`) ends the wait at once.

    Raises
    ------
    FlowerRunError
        ``flwr run`` started no run, the deadline passed, or ``watch`` reported a dead process;
        the message names the run and the reason. The run is asked to stop (``flwr stop``).
    """
    command = ["flwr", "run", str(app_dir), connection, "--stream"]
    if run_config:
        command += ["--run-config", config_arg(run_config)]
    if federation_config:
        command += ["--federation-config", config_arg(federation_config)]
    log(logging.INFO, "$ %s", shlex.join(command))
    output: list[str] = []
    failure = None
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=dict(env), text=True,
                               start_new_session=True)
    lines: queue.Queue[str | None] = queue.Queue()
    reader = threading.Thread(target=_pump, args=(process, lines), daemon=True)
    reader.start()
    sink = open(log_path, "w") if log_path else None  # noqa: SIM115
    try:
        deadline = time.monotonic() + timeout
        next_watch = time.monotonic() + WATCH_INTERVAL
        while True:
            try:
                line = lines.get(timeout=0.5)
            except queue.Empty:
                line = ""
            if line is None:
                break
            if line:
                output.append(line)
                if echo:
                    sys.stdout.write(line)
                if sink:
                    sink.write(line)
            now = time.monotonic()
            if now > deadline:
                failure = f"the run did not end within {timeout:.0f}s"
                break
            if watch is not None and now >= next_watch:
                next_watch = now + WATCH_INTERVAL
                failure = watch()
                if failure is not None:
                    break
    finally:
        if process.poll() is None:
            signal_group(process.pid, signal.SIGTERM)
        try:
            process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            signal_group(process.pid, signal.SIGKILL)
            process.wait()
        if sink:
            sink.close()
    text = "".join(output)
    match = re.search(r"Successfully started run (\d+)", text)
    if not match:
        reason = f" ({failure})" if failure else ""
        raise FlowerRunError(f"flwr run did not start a run{reason}:\n" + text[-3000:])
    run_id = int(match.group(1))
    if failure is not None:
        _stop_run(env, run_id, connection)
        raise FlowerRunError(f"run {run_id} cannot finish: {failure}")
    return run_id, run_status(env, run_id, connection)


def _pump(process: subprocess.Popen, lines: queue.Queue) -> None:
    """Copy a process's output into ``lines``, then None at its end."""
    assert process.stdout is not None
    for line in process.stdout:
        lines.put(line)
    lines.put(None)


def _stop_run(env: Mapping[str, str], run_id: int, connection: str) -> None:
    """Ask the SuperLink to stop a run (``flwr stop``), at most 30 s; a dead SuperLink is no error."""
    try:
        subprocess.run(["flwr", "stop", str(run_id), connection], capture_output=True, text=True, env=dict(env),
                       timeout=30, check=False)
    except (OSError, subprocess.TimeoutExpired):
        pass


def run_status(env: Mapping[str, str], run_id: int, connection: str = CONNECTION, timeout: float = 60) -> str:
    """The status of a run as ``flwr ls`` reports it (e.g. ``finished:completed``).

    Waits at most ``timeout`` seconds for the run to finish, then returns what it last read
    (``running``, or ``unknown`` when the SuperLink does not answer): never waits without bound.
    """
    deadline = time.monotonic() + timeout
    status = "unknown"
    while time.monotonic() < deadline:
        try:
            result = subprocess.run(["flwr", "ls", connection, "--run-id", str(run_id), "--format", "json"],
                                    capture_output=True, text=True, env=dict(env),
                                    timeout=max(5.0, deadline - time.monotonic()))
            runs = json.loads(result.stdout).get("runs", [])
            status = runs[0]["status"] if runs else "unknown"
        except (subprocess.TimeoutExpired, json.JSONDecodeError, KeyError, IndexError, AttributeError):
            status = "unknown"
        if status.startswith("finished"):
            return status
        time.sleep(1)
    return status

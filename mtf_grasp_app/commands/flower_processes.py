"""Starting Flower's own processes for a run, and stopping every one of them afterwards.

:func:`simulate` (behind ``mtf-grasp simulate``) runs the app with ``flwr run`` on a simulation SuperLink (Flower's
Ray-backed simulation engine) that it starts itself, checks the run's final status with
``flwr ls`` (``flwr run --stream`` exits 0 even when the ServerApp crashed), and stops the
SuperLink and its children by PID, so nothing is left running.

The same pieces (:class:`FlowerProcesses`, :func:`flwr_run`) start a real SuperLink and
SuperNodes for deployment trials on loopback.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
import shlex
import signal
import socket
import subprocess
import sys
import tempfile
import time
import tomllib
from collections.abc import Mapping, Sequence
from pathlib import Path

from flwr.common import log

__all__ = ["APP_DIR", "flower_env", "write_connection", "FlowerProcesses", "flwr_run", "run_status",
           "free_port", "simulate"]

APP_DIR = Path(__file__).resolve().parents[2]  # the folder holding pyproject.toml
CONNECTION = "mtf-grasp"


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def flower_env(home: Path, base: Mapping[str, str] | None = None) -> dict[str, str]:
    """Environment for Flower commands: own FLWR_HOME and Ray folder, no telemetry, no update check,
    no per-run dependency installation (which would download a CUDA torch).

    The folder of the running interpreter goes first on ``PATH`` so that ``flwr``,
    ``flower-superlink`` and the processes they start (``flower-superexec``, ``flwr-clientapp``)
    come from this environment even when it was never activated (``.venv/bin/python -m ...``)."""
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


def _wait_for_port(port: int, timeout: float, process: subprocess.Popen, log_path: Path) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"process exited with {process.returncode}; see {log_path}:\n"
                               + log_path.read_text()[-2000:])
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.3)
    raise TimeoutError(f"nothing listens on 127.0.0.1:{port} after {timeout:.0f}s; see {log_path}")


class FlowerProcesses:
    """Flower processes started here, each in its own session, stopped by PID on exit."""

    def __init__(self, env: Mapping[str, str], log_dir: Path) -> None:
        self.env = dict(env)
        self.log_dir = log_dir
        log_dir.mkdir(parents=True, exist_ok=True)
        self.processes: list[tuple[str, subprocess.Popen]] = []

    def start(self, name: str, command: Sequence[str], wait_port: int | None = None, timeout: float = 60) -> subprocess.Popen:
        """Start ``command`` (logging to ``log_dir/name.log``); optionally wait for its port."""
        log_path = self.log_dir / f"{name}.log"
        handle = open(log_path, "w")  # noqa: SIM115 - kept open for the process's lifetime
        process = subprocess.Popen(list(command), stdout=handle, stderr=subprocess.STDOUT, env=self.env,
                                   start_new_session=True)
        self.processes.append((name, process))
        if wait_port is not None:
            _wait_for_port(wait_port, timeout, process, log_path)
        return process

    def superlink(self, port: int, simulation: bool, database: Path | None = None,
                  tls: tuple[Path, Path, Path] | None = None, extra: Sequence[str] = ()) -> subprocess.Popen:
        """Start ``flower-superlink`` on 127.0.0.1:``port`` (TLS = (ca, cert, key), else insecure)."""
        command = ["flower-superlink", "--disable-runtime-dependency-installation", "--host", "127.0.0.1",
                   "--port", str(port)]
        if simulation:
            command.append("--simulation")
        if database is not None:
            command += ["--database", str(database)]
        if tls is None:
            command.append("--insecure")
        else:
            ca, cert, key = tls
            command += ["--ssl-ca-certfile", str(ca), "--ssl-certfile", str(cert), "--ssl-keyfile", str(key)]
        return self.start("superlink", [*command, *extra], wait_port=port)

    def supernode(self, name: str, superlink: str, port: int, node_config: Mapping[str, object],
                  root_certificates: Path | None = None, auth_private_key: Path | None = None,
                  isolation: str = "subprocess", extra: Sequence[str] = (),
                  wait: bool = True, timeout: float = 60) -> subprocess.Popen:
        """Start ``flower-supernode`` connecting to ``superlink`` (``host:port``), serving its
        Runtime API on 127.0.0.1:``port`` (waited for unless ``wait`` is False); TLS when
        ``root_certificates`` is given, else insecure."""
        command = ["flower-supernode", "--superlink", superlink, "--host", "127.0.0.1", "--port", str(port),
                   "--isolation", isolation, "--node-config", _config_arg(node_config)]
        if root_certificates is None:
            command.append("--insecure")
        else:
            command += ["--root-certificates", str(root_certificates)]
        if auth_private_key is not None:
            command += ["--auth-supernode-private-key", str(auth_private_key)]
        return self.start(name, [*command, *extra], wait_port=port if wait else None, timeout=timeout)

    def stop(self, name: str | None = None, timeout: float = 15) -> None:
        """Stop the named processes (default all) with their process groups and any Flower child
        that points back at them (``--parent-pid``)."""
        for pname, process in list(self.processes):
            if name is not None and pname != name:
                continue
            pids = [process.pid, *_children_by_parent_flag(process.pid)]
            for pid in pids:
                _signal_group(pid, signal.SIGTERM)
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline and any(_alive(p) for p in pids):
                process.poll()
                time.sleep(0.2)
            for pid in pids:
                if _alive(pid):
                    _signal_group(pid, signal.SIGKILL)
            try:
                process.wait(timeout=5)
            except subprocess.TimeoutExpired:
                pass
            self.processes.remove((pname, process))

    def __enter__(self) -> FlowerProcesses:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:  # a zombie has exited
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


def _signal_group(pid: int, sig: signal.Signals) -> None:
    try:
        os.killpg(os.getpgid(pid), sig)
    except (ProcessLookupError, PermissionError):
        try:
            os.kill(pid, sig)
        except (ProcessLookupError, PermissionError):
            pass


def _children_by_parent_flag(pid: int) -> list[int]:
    """Flower's SuperExec runs in a session of its own with ``--parent-pid PID``."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            argv = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"--parent-pid" in argv:
            i = argv.index(b"--parent-pid")
            if i + 1 < len(argv) and argv[i + 1] == str(pid).encode():
                found.append(int(entry.name))
    return found


def _config_arg(values: Mapping[str, object]) -> str:
    parts = []
    for key, value in values.items():
        if isinstance(value, bool):
            text = "true" if value else "false"
        elif isinstance(value, str):
            text = json.dumps(value)
        else:
            text = repr(value)
        parts.append(f"{key}={text}")
    return " ".join(parts)


def flwr_run(env: Mapping[str, str], connection: str = CONNECTION, app_dir: Path = APP_DIR,
             run_config: Mapping[str, object] | None = None, federation_config: Mapping[str, object] | None = None, log_path: Path | None = None,
             timeout: float = 7200) -> tuple[int, str]:
    """``flwr run APP CONNECTION --stream``; return the run id and the final status from ``flwr ls``."""
    command = ["flwr", "run", str(app_dir), connection, "--stream"]
    if run_config:
        command += ["--run-config", _config_arg(run_config)]
    if federation_config:
        command += ["--federation-config", _config_arg(federation_config)]
    log(logging.INFO, "$ %s", shlex.join(command))
    output = []
    with subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=dict(env), text=True,
                          start_new_session=True) as process:
        sink = open(log_path, "w") if log_path else None  # noqa: SIM115
        deadline = time.monotonic() + timeout
        assert process.stdout is not None
        for line in process.stdout:
            output.append(line)
            sys.stdout.write(line)
            if sink:
                sink.write(line)
            if time.monotonic() > deadline:
                _signal_group(process.pid, signal.SIGTERM)
                break
        process.wait()
        if sink:
            sink.close()
    text = "".join(output)
    match = re.search(r"Successfully started run (\d+)", text)
    if not match:
        raise RuntimeError("flwr run did not start a run:\n" + text[-3000:])
    run_id = int(match.group(1))
    return run_id, run_status(env, run_id, connection)


def run_status(env: Mapping[str, str], run_id: int, connection: str = CONNECTION, timeout: float = 60) -> str:
    """The status of a run as ``flwr ls`` reports it (e.g. ``finished:completed``)."""
    deadline = time.monotonic() + timeout
    status = "unknown"
    while time.monotonic() < deadline:
        result = subprocess.run(["flwr", "ls", connection, "--run-id", str(run_id), "--format", "json"],
                                capture_output=True, text=True, env=dict(env), timeout=60)
        try:
            runs = json.loads(result.stdout).get("runs", [])
            status = runs[0]["status"] if runs else "unknown"
        except (json.JSONDecodeError, KeyError, IndexError):
            status = "unknown"
        if status.startswith("finished"):
            return status
        time.sleep(1)
    return status


def simulate(run_config: Mapping[str, object], num_robots: int = 7,
             cpus_per_robot: int = 1, work_dir: Path | None = None, gpus_per_robot: float = 0.0) -> tuple[str, Path]:
    """Run the app once in Flower's simulation engine; return the final status and the log folder.

    ``gpus_per_robot`` is Flower's ``client-resources-num-gpus``: the share of a GPU each ClientApp
    actor reserves (0.5 lets two robots share one GPU). With 0, Ray hides every GPU from the
    actors, so ``device = "auto"`` trains on the CPU and ``"cuda"`` is refused.
    """
    work_dir = Path(work_dir or tempfile.mkdtemp(prefix="mtf-grasp-sim-"))
    home = work_dir / "flwr-home"
    env = flower_env(home)
    port = free_port()
    write_connection(home, f"127.0.0.1:{port}")
    with FlowerProcesses(env, work_dir) as processes:
        processes.superlink(port, simulation=True)
        federation: dict[str, object] = {"num-supernodes": num_robots, "client-resources-num-cpus": cpus_per_robot}
        if gpus_per_robot:
            federation["client-resources-num-gpus"] = float(gpus_per_robot)
        run_id, status = flwr_run(env, run_config=dict(run_config), federation_config=federation,
                                  log_path=work_dir / "flwr-run.log")
    log(logging.INFO, "Run %d ended %s (logs in %s)", run_id, status, work_dir)
    return status, work_dir

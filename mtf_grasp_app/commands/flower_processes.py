"""Starting Flower's own processes for a run, and stopping every one of them afterwards.

:func:`simulate` (behind ``mtf-grasp simulate``) runs the app with ``flwr run`` on a simulation SuperLink (Flower's
Ray-backed simulation engine) that it starts itself, checks the run's final status with
``flwr ls`` (``flwr run --stream`` exits 0 even when the ServerApp crashed), and stops the
SuperLink and its children by PID, so nothing is left running.

The same pieces (:class:`FlowerProcesses`, :func:`flwr_run`) start a real SuperLink and
SuperNodes for deployment trials on loopback.

Nothing outlives the command: every process carrying the command's ``FLWR_HOME`` (the SuperLink,
the SuperExec it starts, ``flwr-simulation``, Ray's raylet, GCS and workers, ``flwr-clientapp``)
is stopped by PID at the end, also when the command gets SIGTERM, SIGINT or SIGHUP
(:func:`stop_on_signals`). The command knows its run folder (it fixes ``output-dir`` as an
absolute path and the default ``run-name`` before it starts Flower), so when the ServerApp dies
without recording its end, results.json is marked ``interrupted`` (a signal) or ``failed``.
Every wait is bounded: ``flwr run`` has a deadline, and a run whose essential process (the
SuperLink, or the SuperExec that runs its ServerApp) died is reported at once as a
:class:`FlowerRunError`, never left ``running``.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import queue
import re
import shlex
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path

from flwr.common import log

from mtf_grasp_app.commands import ray_cluster
from mtf_grasp_app.federation.processes import pid_alive
from mtf_grasp_app.federation.results import mark_unfinished, run_directory
from mtf_grasp_app.settings import ConfigError, load_settings

__all__ = ["APP_DIR", "FlowerProcesses", "FlowerRunError", "Interrupted", "flower_env", "flwr_run", "free_port",
           "fix_run_folder", "processes_of", "run_and_report", "run_status", "simulate", "stop_on_signals",
           "write_connection"]

#: Signals that stop a command and everything it started.
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
#: Seconds between two checks that a run's essential processes are alive.
WATCH_INTERVAL = 2.0


class Interrupted(KeyboardInterrupt):
    """The command got a stop signal (``signum``); raised once its processes are stopped."""

    def __init__(self, signum: int) -> None:
        super().__init__(f"stopped by {signal.Signals(signum).name}")
        self.signum = signum


class FlowerRunError(RuntimeError):
    """A Flower run could not end normally: an essential process died, or the deadline passed."""


# Set while the main thread stops processes: a signal then only asks to exit after the cleanup.
# A worker thread's cleanup (experiments --parallel) does not count: signals never interrupt it.
_cleanup_depth = 0
_pending_signal: list[int] = []


@contextlib.contextmanager
def _cleaning_up() -> Iterator[None]:
    global _cleanup_depth
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _cleanup_depth += 1
    try:
        yield
    finally:
        _cleanup_depth -= 1


@contextlib.contextmanager
def stop_on_signals(signals: Sequence[int] = STOP_SIGNALS) -> Iterator[None]:
    """Turn SIGTERM, SIGINT and SIGHUP into :class:`Interrupted` in the main thread.

    Python's default SIGTERM ends the process at once, leaving every child running; raising
    instead lets the ``with`` blocks that own the processes stop them. A signal that arrives while
    processes are being stopped does not cut the cleanup short: it is raised when the cleanup is
    done. Outside the main thread (signals cannot be caught there) this does nothing.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, _frame: object) -> None:
        if _cleanup_depth or _pending_signal:
            log(logging.WARNING, "Got %s while stopping Flower's processes: stopping them first",
                signal.Signals(signum).name)
            if not _pending_signal:
                _pending_signal.append(signum)
            return
        _pending_signal.append(signum)
        raise Interrupted(signum)

    previous = {sig: signal.signal(sig, handler) for sig in signals}
    try:
        yield
        if _pending_signal:  # arrived during a cleanup that then finished normally
            raise Interrupted(_pending_signal[0])
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)
        _pending_signal.clear()

APP_DIR = Path(__file__).resolve().parents[2]  # the folder holding pyproject.toml
CONNECTION = "mtf-grasp"


# Ports handed out by free_port in this process: simulations started side by side (experiments
# --parallel) must never share a SuperLink port, even if the kernel offers a just-closed port again.
_ports_handed_out: set[int] = set()
_ports_lock = threading.Lock()


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now and was not handed out before in this process."""
    with _ports_lock:
        while True:
            with socket.socket() as s:
                s.bind(("127.0.0.1", 0))
                port = int(s.getsockname()[1])
            if port not in _ports_handed_out:
                _ports_handed_out.add(port)
                return port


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
        #: names of the processes a run cannot go on without (a robot's SuperNode may die)
        self.essential: set[str] = set()
        # Flower children (``--parent-pid``) of essential processes, once seen: pid -> description
        self._essential_children: dict[int, str] = {}

    def start(self, name: str, command: Sequence[str], wait_port: int | None = None, timeout: float = 60,
              essential: bool = False) -> subprocess.Popen:
        """Start ``command`` (logging to ``log_dir/name.log``); optionally wait for its port.

        ``essential``: the run fails (:meth:`dead`) when this process, or a Flower process it
        starts with ``--parent-pid`` (the SuperLink's SuperExec), exits.
        """
        log_path = self.log_dir / f"{name}.log"
        handle = open(log_path, "w")  # noqa: SIM115 - kept open for the process's lifetime
        process = subprocess.Popen(list(command), stdout=handle, stderr=subprocess.STDOUT, env=self.env,
                                   start_new_session=True)
        self.processes.append((name, process))
        if essential:
            self.essential.add(name)
        if wait_port is not None:
            _wait_for_port(wait_port, timeout, process, log_path)
        return process

    def dead(self) -> str | None:
        """Why the run cannot go on (an essential process exited), or None while all live."""
        for name, process in self.processes:
            if name in self.essential:
                if process.poll() is not None:
                    return f"{name} (pid {process.pid}) exited with {process.returncode}; see " \
                           f"{self.log_dir / (name + '.log')}"
                for child in _children_by_parent_flag(process.pid):
                    self._essential_children.setdefault(child, f"{_command_name(child)} started by {name}")
        for pid, what in self._essential_children.items():
            if not pid_alive(pid):
                return f"{what} (pid {pid}) exited"
        return None

    def superlink(self, port: int, simulation: bool, database: str | Path | None = None,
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
        return self.start("superlink", [*command, *extra], wait_port=port, essential=True)

    def supernode(self, name: str, superlink: str, port: int, node_config: Mapping[str, object],
                  root_certificates: Path | None = None, auth_private_key: Path | None = None,
                  isolation: str = "subprocess", extra: Sequence[str] = (),
                  wait: bool = True, timeout: float = 60) -> subprocess.Popen:
        """Start ``flower-supernode`` connecting to ``superlink`` (``host:port``).

        It serves its Runtime API on 127.0.0.1:``port`` (waited for unless ``wait`` is False);
        TLS when ``root_certificates`` is given, else insecure.
        """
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
        """Stop the named processes (default all), their groups and their Flower children.

        A Flower child points back at its parent with ``--parent-pid``. Stopping all, every
        process left with this ``FLWR_HOME`` goes too (``flwr-simulation``, Ray's processes,
        ClientApps).
        """
        with _cleaning_up():
            for pname, process in list(self.processes):
                if name is not None and pname != name:
                    continue
                pids = [process.pid, *_children_by_parent_flag(process.pid)]
                for pid in pids:
                    _signal_group(pid, signal.SIGTERM)
                deadline = time.monotonic() + timeout
                while time.monotonic() < deadline and any(pid_alive(p) for p in pids):
                    process.poll()
                    time.sleep(0.2)
                for pid in pids:
                    if pid_alive(pid):
                        _signal_group(pid, signal.SIGKILL)
                try:
                    process.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    pass
                self.processes.remove((pname, process))
            if name is None and "FLWR_HOME" in self.env:
                stop_processes_of(Path(self.env["FLWR_HOME"]), timeout)

    def __enter__(self) -> FlowerProcesses:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def processes_of(home: Path) -> list[int]:
    """PIDs of live processes whose environment has ``FLWR_HOME=home``.

    That is everything started for one run, down to each ``flwr-clientapp`` and Ray worker: they
    inherit the environment.
    """
    marker = f"FLWR_HOME={home}".encode()
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            environ = (entry / "environ").read_bytes().split(b"\0")
            state = (entry / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if marker in environ and state != "Z":
            found.append(int(entry.name))
    return found


def stop_processes_of(home: Path, timeout: float = 15) -> list[int]:
    """SIGTERM every process of :func:`processes_of`, SIGKILL those left after ``timeout`` s.

    It scans again while it waits and sends SIGTERM to every process it finds for the first time
    (one started meanwhile, such as a ClientApp a SuperExec was launching), and it scans a second
    time before it trusts an empty scan: a process inside ``exec`` reads an empty environment for a
    moment, so one scan can miss it.

    Returns the PIDs that had to be killed, once they are gone (a killed process can take a moment
    to be torn down, and a caller checking right after must not find it running).
    """
    deadline = time.monotonic() + timeout
    terminated: set[int] = set()
    left = processes_of(home)
    scans_found_none = 0
    while time.monotonic() < deadline:
        for pid in set(left) - terminated:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.kill(pid, signal.SIGTERM)
            terminated.add(pid)
        scans_found_none = 0 if left else scans_found_none + 1
        if scans_found_none == 2:
            break
        time.sleep(0.05 if not left else 0.3)
        left = processes_of(home)
    for pid in left:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.kill(pid, signal.SIGKILL)
    if left:
        log(logging.WARNING, "Killed %d process(es) of %s that ignored SIGTERM for %.0fs", len(left), home, timeout)
        deadline = time.monotonic() + 5
        while any(pid_alive(pid) for pid in left) and time.monotonic() < deadline:
            time.sleep(0.05)
    return left


def _command_name(pid: int) -> str:
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return "process"
    names = [Path(a.decode(errors="replace")).name for a in argv[:2] if a]
    return next((n for n in names if n.startswith("flower-") or n.startswith("flwr")), names[0] if names else "?")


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
        command += ["--run-config", _config_arg(run_config)]
    if federation_config:
        command += ["--federation-config", _config_arg(federation_config)]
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
            _signal_group(process.pid, signal.SIGTERM)
        try:
            process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            _signal_group(process.pid, signal.SIGKILL)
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


def fix_run_folder(run_config: Mapping[str, object]) -> tuple[dict[str, object], Path]:
    """The run config with an absolute ``output-dir`` and an explicit ``run-name``, and the run folder.

    The ServerApp runs in another process (and folder), and a generated name holds the time it
    is made: fixing both here lets the command find the run folder afterwards (to record an
    interruption). The values are validated here too, so a bad one stops before Flower starts.

    Raises
    ------
    ConfigError
        A run-config key or value that the ServerApp would refuse.
    """
    values = dict(run_config)
    values["output-dir"] = str(Path(str(values.get("output-dir", "outputs"))).expanduser().resolve())
    settings = load_settings(values, check_paths=False)
    settings.check_trainable()
    if not settings.resume_from and not settings.run_name:
        values["run-name"] = run_directory(settings).name
    return values, run_directory(load_settings(values, check_paths=False))


@contextlib.contextmanager
def recording_the_end(run_dir: Path) -> Iterator[dict[str, str]]:
    """Mark the run ``interrupted`` or ``failed`` in results.json unless it ends well.

    That is when the ``with`` block ends by a signal or an error, or with a Flower status other
    than ``finished:completed`` (set ``outcome["status"]``), and the ServerApp did not record
    its end itself.
    """
    outcome: dict[str, str] = {}
    try:
        yield outcome
    except Interrupted as interrupted:
        with _cleaning_up():
            if mark_unfinished(run_dir, "interrupted", f"interrupted: the command was {interrupted}"):
                log(logging.WARNING, "Marked %s interrupted", run_dir / "results.json")
        raise
    except BaseException as error:
        with _cleaning_up():
            mark_unfinished(run_dir, "failed", f"{type(error).__name__}: {error}")
        raise
    status = outcome.get("status", "")
    if status != "finished:completed":
        mark_unfinished(run_dir, "failed", f"the run ended with Flower status {status or 'unknown'}")


def simulate(run_config: Mapping[str, object], num_robots: int = 7,
             cpus_per_robot: int = 1, work_dir: Path | None = None, gpus_per_robot: float = 0.0,
             ray_address: str | None = None, stop_requested: Callable[[], int | None] | None = None,
             echo: bool = True) -> tuple[str, Path]:
    """Run the app once in Flower's simulation engine; return the final status and the log folder.

    Parameters
    ----------
    gpus_per_robot : float
        Flower's ``client-resources-num-gpus``: the share of a GPU each ClientApp actor reserves
        (0.5 lets two robots share one GPU). With 0, Ray hides every GPU from the actors, so
        ``device = "auto"`` trains on the CPU and ``"cuda"`` is refused.
    ray_address : str, optional
        ``HOST:PORT`` of an existing Ray cluster to run the robots on (default ``RAY_ADDRESS``;
        neither: Flower starts a Ray instance of its own on this machine). It is checked, and its
        size logged, before any Flower process starts; see :mod:`.ray_cluster`.
    stop_requested : callable, optional
        Polled while the run streams; a signal number ends the run as if that signal had come
        (:class:`Interrupted`): how ``experiments --parallel`` stops runs in worker threads,
        where signals never arrive.
    echo : bool
        Copy ``flwr run``'s stream to stdout (it always goes to ``work_dir/flwr-run.log``).

    Raises
    ------
    ray_cluster.RayClusterError
        The Ray cluster is not reachable from here or has no room for one robot; nothing was
        started.
    """
    run_config, run_dir = fix_run_folder(run_config)
    address = ray_cluster.cluster_address(ray_address)
    work_dir = Path(work_dir or tempfile.mkdtemp(prefix="mtf-grasp-sim-"))
    home = work_dir / "flwr-home"
    env = flower_env(home)
    env.pop(ray_cluster.RAY_ADDRESS_ENV, None)
    if address is not None:
        cluster = ray_cluster.probe(address, env)
        cluster.check_fits(cpus_per_robot, gpus_per_robot)
        log(logging.INFO, "%s", cluster.describe(cpus_per_robot, gpus_per_robot))
        env[ray_cluster.RAY_ADDRESS_ENV] = address  # flwr-simulation's ray.init() joins it
    port = free_port()
    write_connection(home, f"127.0.0.1:{port}")
    with stop_on_signals(), recording_the_end(run_dir) as outcome:
        with FlowerProcesses(env, work_dir) as processes:
            processes.superlink(port, simulation=True)
            federation: dict[str, object] = {"num-supernodes": num_robots,
                                             "client-resources-num-cpus": cpus_per_robot}
            if gpus_per_robot:
                federation["client-resources-num-gpus"] = float(gpus_per_robot)

            def watch() -> str | None:
                signum = stop_requested() if stop_requested is not None else None
                if signum is not None:
                    raise Interrupted(signum)
                return processes.dead()

            run_id, status = flwr_run(env, run_config=run_config, federation_config=federation,
                                      log_path=work_dir / "flwr-run.log", watch=watch, echo=echo)
        outcome["status"] = status
    log(logging.INFO, "Run %d ended %s (logs in %s; results in %s)", run_id, status, work_dir, run_dir)
    return status, work_dir


def run_and_report(command: str, start: Callable[[], tuple[str, Path]]) -> int:
    """Run ``start`` (a simulation or a deployment) and turn its outcome into the command's exit status.

    0 when the run finished completed; 1 for another final status or a :class:`FlowerRunError`;
    2 for a run config or a Ray cluster refused before Flower started; 128 + the signal number
    when a signal stopped it (every process it started is stopped and results.json says
    interrupted).
    """
    try:
        status, work_dir = start()
    except Interrupted as interrupted:
        print(f"run {interrupted}: every process it started is stopped")
        return 128 + interrupted.signum
    except FlowerRunError as error:
        print(f"run failed: {error}")
        return 1
    except (ConfigError, ray_cluster.RayClusterError) as error:
        print(f"mtf-grasp {command}: {error}", file=sys.stderr)
        return 2
    print(f"run status: {status} (Flower logs: {work_dir})")
    return 0 if status == "finished:completed" else 1

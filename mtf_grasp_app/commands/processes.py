"""Flower's processes a command starts, and every one of them stopped by PID, also on a signal.

:class:`FlowerProcesses` starts ``flower-superlink``, ``flower-supernode`` and the like, each in a
session of its own with its log in a file, and stops them, their groups and their Flower children
(``--parent-pid``) on exit. Nothing outlives the command: every process carrying the command's
``FLWR_HOME`` (the SuperLink, the SuperExec it starts, ``flwr-simulation``, Ray's raylet, GCS and
workers, ``flwr-clientapp``) is found in ``/proc`` (:func:`processes_of`) and stopped too
(:func:`stop_processes_of`), also when the command gets SIGTERM, SIGINT or SIGHUP
(:func:`stop_on_signals` turns them into :class:`Interrupted`). A command killed outright
(SIGKILL) runs no cleanup: the watchdog :class:`FlowerProcesses` starts with its first process
(:mod:`.watchdog`) then stops them and marks the run ``interrupted``.
:meth:`FlowerProcesses.dead` says at once when a process a run cannot go on without has died.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path

from flwr.common import log

from mtf_grasp_app.federation.processes import pid_alive

__all__ = ["STOP_SIGNALS", "FlowerProcesses", "Interrupted", "cleaning_up", "config_arg", "free_port",
           "processes_of", "signal_group", "stop_on_signals", "stop_processes_of"]

#: Signals that stop a command and everything it started.
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
#: The watchdog's stdin (:mod:`.watchdog`): a line naming a run folder, and the line that lets it go.
WATCHDOG_RUN_DIR = "run-dir "
WATCHDOG_DONE = "done"


class Interrupted(KeyboardInterrupt):
    """The command got a stop signal (``signum``); raised once its processes are stopped."""

    def __init__(self, signum: int) -> None:
        super().__init__(f"stopped by {signal.Signals(signum).name}")
        self.signum = signum


# Set while the main thread stops processes: a signal then only asks to exit after the cleanup.
# A worker thread's cleanup (experiments --parallel) does not count: signals never interrupt it.
_cleanup_depth = 0
_pending_signal: list[int] = []


@contextlib.contextmanager
def cleaning_up() -> Iterator[None]:
    """Mark the main thread as stopping processes: :func:`stop_on_signals` then defers a signal to its end."""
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


def config_arg(values: Mapping[str, object]) -> str:
    """``KEY=VALUE`` pairs as Flower's ``--node-config`` and ``--run-config`` read them (TOML values)."""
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
        # the watchdog (:mod:`.watchdog`) and the write end of its stdin, while one watches this FLWR_HOME
        self._watchdog: tuple[subprocess.Popen, int] | None = None
        self._run_dirs: list[Path] = []

    def start(self, name: str, command: Sequence[str], wait_port: int | None = None, timeout: float = 60,
              essential: bool = False) -> subprocess.Popen:
        """Start ``command`` (logging to ``log_dir/name.log``); optionally wait for its port.

        The first start with a ``FLWR_HOME`` in the environment starts the watchdog
        (:mod:`.watchdog`) that stops every process of that home should this process die.

        ``essential``: the run fails (:meth:`dead`) when this process, or a Flower process it
        starts with ``--parent-pid`` (the SuperLink's SuperExec), exits.
        """
        self._start_watchdog()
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

    def _start_watchdog(self) -> None:
        """Start the watchdog that stops this FLWR_HOME's processes should this process die (once)."""
        if self._watchdog is not None or "FLWR_HOME" not in self.env:
            return
        read_end, write_end = os.pipe()  # both close-on-exec: no other child holds the write end open
        env = {k: v for k, v in self.env.items() if k != "FLWR_HOME"}  # not a process of the run itself
        with open(self.log_dir / "watchdog.log", "w") as log_file:
            watchdog = subprocess.Popen([sys.executable, "-m", "mtf_grasp_app.commands.watchdog",
                                         self.env["FLWR_HOME"]], stdin=read_end, stdout=log_file,
                                        stderr=subprocess.STDOUT, env=env, start_new_session=True)
        os.close(read_end)
        self._watchdog = (watchdog, write_end)
        for run_dir in self._run_dirs:
            self._tell_watchdog(f"{WATCHDOG_RUN_DIR}{run_dir}")

    def _tell_watchdog(self, line: str) -> None:
        if self._watchdog is not None:
            with contextlib.suppress(OSError):  # a watchdog that is gone cannot be told
                os.write(self._watchdog[1], f"{line}\n".encode())

    def _release_watchdog(self) -> None:
        """Tell the watchdog that everything is stopped, and let it exit."""
        if self._watchdog is None:
            return
        watchdog, write_end = self._watchdog
        self._tell_watchdog(WATCHDOG_DONE)
        os.close(write_end)
        self._watchdog = None
        try:
            watchdog.wait(timeout=10)
        except subprocess.TimeoutExpired:
            watchdog.kill()
            watchdog.wait()

    def watch_run_folder(self, run_dir: Path) -> None:
        """Have ``run_dir``'s results.json marked ``interrupted`` should this process die mid-run.

        The watchdog does it (:mod:`.watchdog`), after stopping the run's processes; it also
        drops the run folder's stale lock, so that ``resume-from`` continues the run.
        """
        self._run_dirs.append(Path(run_dir))
        self._tell_watchdog(f"{WATCHDOG_RUN_DIR}{run_dir}")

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
                   "--isolation", isolation, "--node-config", config_arg(node_config)]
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
        with cleaning_up():
            home = Path(self.env["FLWR_HOME"]) if name is None and "FLWR_HOME" in self.env else None
            # before anything is stopped: processes that exit by themselves once their parent is gone
            # (flwr-simulation after its SuperExec) are then waited for too, see stop_processes_of
            known = processes_of(home) if home is not None else []
            for pname, process in list(self.processes):
                if name is not None and pname != name:
                    continue
                pids = [process.pid, *_children_by_parent_flag(process.pid)]
                for pid in pids:
                    signal_group(pid, signal.SIGTERM)
                deadline = time.monotonic() + timeout
                while time.monotonic() < deadline and any(pid_alive(p) for p in pids):
                    process.poll()
                    time.sleep(0.2)
                for pid in pids:
                    if pid_alive(pid):
                        signal_group(pid, signal.SIGKILL)
                try:
                    process.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    pass
                self.processes.remove((pname, process))
            if home is not None:
                stop_processes_of(home, timeout, known)
            if name is None:
                self._release_watchdog()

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


def stop_processes_of(home: Path, timeout: float = 15, known: Iterable[int] = ()) -> list[int]:
    """SIGTERM every process of :func:`processes_of` (and ``known``), SIGKILL those left after ``timeout`` s.

    It scans again while it waits and sends SIGTERM to every process it finds for the first time
    (one started meanwhile, such as a ClientApp a SuperExec was launching), and it scans a second
    time before it trusts an empty scan: a process inside ``exec`` reads an empty environment for a
    moment, so one scan can miss it.

    A scan is not enough to know that a process is gone: an exiting process frees its memory, and
    with it the environment a scan reads, before it closes its files, so for a moment it holds a
    run folder's lock while no scan finds it. Every process seen once (in a scan, or in ``known``:
    those found before anything was stopped, some of which then exit by themselves) is therefore
    waited for by PID until it has exited, its start time telling it from a later process with
    the same PID.

    Returns the PIDs that had to be killed, once they are gone (a killed process can take a moment
    to be torn down, and a caller checking right after must not find it running).
    """
    deadline = time.monotonic() + timeout
    seen: dict[int, str] = {}  # pid -> start time, of every process of this home seen
    terminated: set[int] = set()

    def note(pids: Iterable[int]) -> None:
        for pid in pids:
            if pid not in seen and (started := _start_time(pid)) is not None:
                seen[pid] = started

    note(known)
    scans_found_none = 0
    while True:
        found = processes_of(home)
        note(found)
        alive = [pid for pid, started in seen.items() if _running(pid, started)]
        for pid in set(alive) - terminated:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.kill(pid, signal.SIGTERM)
            terminated.add(pid)
        scans_found_none = 0 if found or alive else scans_found_none + 1
        if scans_found_none == 2 or time.monotonic() >= deadline:
            break
        time.sleep(0.05 if not alive else 0.3)
    left = [pid for pid, started in seen.items() if _running(pid, started)]
    names = ", ".join(f"{_command_name(pid)} ({pid})" for pid in left)
    for pid in left:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.kill(pid, signal.SIGKILL)
    if left:
        log(logging.WARNING, "Killed %d process(es) of %s that ignored SIGTERM for %.0fs: %s", len(left), home,
            timeout, names)
        # SIGKILL always ends a process, but tearing down a large one on a busy machine takes a while
        deadline = time.monotonic() + 60
        while any(_running(pid, seen[pid]) for pid in left) and time.monotonic() < deadline:
            time.sleep(0.05)
    return left


def _start_time(pid: int) -> str | None:
    """When process ``pid`` started (clock ticks after boot, from ``/proc/PID/stat``), None when it is gone."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19]
    except (OSError, IndexError):
        return None


def _running(pid: int, started: str) -> bool:
    """Whether the process that was ``pid`` when it had start time ``started`` has not exited yet."""
    return _start_time(pid) == started and pid_alive(pid)


def _command_name(pid: int) -> str:
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return "process"
    names = [Path(a.decode(errors="replace")).name for a in argv[:2] if a]
    return next((n for n in names if n.startswith("flower-") or n.startswith("flwr")), names[0] if names else "?")


def signal_group(pid: int, sig: signal.Signals) -> None:
    """Send ``sig`` to ``pid``'s process group (each process here starts its own), else to ``pid`` alone."""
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

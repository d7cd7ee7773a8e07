"""A real Flower deployment on one machine: ``mtf-grasp deploy-local``.

Starts a ``flower-superlink`` (the deployment runtime, not ``--simulation``) and one
``flower-supernode`` per robot on 127.0.0.1, each SuperNode with its own Runtime API port and its
own ``--node-config`` (``partition-id``/``num-partitions`` over a shared dataset, or ``data-dir``
naming the robot's own folder), runs the app with ``flwr run . <connection>``, reads the run's
final status from ``flwr ls`` and stops every process it started by PID.

Options mirror what a real fleet needs:

* ``tls``: certificates made by ``docker/certs.sh`` (a CA and a SuperLink certificate for
  127.0.0.1); SuperNodes, SuperExecs and ``flwr`` verify the SuperLink against the CA.
* ``node_auth``: SuperNode authentication as Flower 1.42 does it: the SuperLink runs with
  ``--enable-supernode-auth`` (TLS required), every robot has an EC P-384 key pair, its public key
  is registered with ``flwr supernode register``, and the SuperNode signs its requests with
  ``--auth-supernode-private-key``.
* ``isolation``: ``subprocess`` (each SuperNode starts its own SuperExec, which starts one
  ``flwr-clientapp`` process per message) or ``process`` (SuperExecs started here as separate
  processes, the layout of ``docker/compose.yml``).

* ``database``: the SuperLink's state. Loopback trials keep it in memory (``:flwr-in-memory:``,
  Flower's own default): with a SQLite file, a SuperLink starved of CPU (load about 8 on 2
  cores) answered ``database is locked`` once Flower's 5 s SQLite busy timeout ran
  out, and its SuperExec died; in memory there is no file lock to wait for. A file
  (``--superlink-database PATH``) keeps the state across SuperLink restarts, which a trial does
  not need. Should an essential process still die, :func:`flwr_run` reports it at once.

The same class drives the deployment tests (``tests/commands/test_deploy_local.py``), which also kill
a robot's SuperNode mid-run, and the run's own ServerApp runner (a dead run fails at once).
SIGTERM, SIGINT or SIGHUP stop every process the command started (:func:`stop_on_signals`).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import subprocess
import tempfile
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from flwr.common import log

from mtf_grasp_app.commands.flwr_cli import APP_DIR, CONNECTION, flower_env, flwr_run, write_connection
from mtf_grasp_app.commands.options import add_run_config_option, read_run_config_args
from mtf_grasp_app.commands.processes import FlowerProcesses, free_port, processes_of, stop_on_signals
from mtf_grasp_app.commands.run_folders import fix_run_folder, recording_the_end, run_and_report
from mtf_grasp_app.errors import ArgumentError

__all__ = ["CERTS_SCRIPT", "ISOLATIONS", "TlsFiles", "NodeKey", "make_certificates", "make_node_keys",
           "write_new_file", "robot_node_configs", "LocalDeployment", "processes_of", "deploy_local",
           "configure_parser", "run", "IN_MEMORY_DATABASE"]

CERTS_SCRIPT = APP_DIR / "docker" / "certs.sh"
ISOLATIONS = ("subprocess", "process")
#: ``flower-superlink --database`` value of a state kept in memory (Flower's default).
IN_MEMORY_DATABASE = ":flwr-in-memory:"


@dataclass(frozen=True)
class TlsFiles:
    """The SuperLink's TLS files as ``docker/certs.sh`` writes them."""

    ca_cert: Path  # ca.crt: what every client verifies the SuperLink against
    server_cert: Path  # server.pem
    server_key: Path  # server.key


def make_certificates(out_dir: Path, san: str = "DNS:localhost,IP:127.0.0.1", key_alg: str = "ec",
                      script: Path = CERTS_SCRIPT) -> TlsFiles:
    """Make a CA and a SuperLink certificate for ``san`` with ``docker/certs.sh``.

    The script runs openssl; ``key_alg`` ``ec`` = ECDSA P-384, or ``rsa``.

    Raises
    ------
    FileNotFoundError
        When the script is missing (``deploy-local`` runs from a source checkout).
    RuntimeError
        When openssl fails; the message carries its output.
    """
    if not script.is_file():
        raise FileNotFoundError(f"certificate script {script} not found (run from a source checkout)")
    env = {**os.environ, "SUPERLINK_SAN": san, "KEY_ALG": key_alg, "FORCE": "1"}
    result = subprocess.run(["bash", str(script), str(out_dir)], check=False, capture_output=True, text=True, env=env,
                            timeout=300)
    if result.returncode != 0:
        raise RuntimeError(f"{script} failed ({result.returncode}):\n{result.stdout}{result.stderr}")
    files = TlsFiles(out_dir / "ca.crt", out_dir / "server.pem", out_dir / "server.key")
    for path in (files.ca_cert, files.server_cert, files.server_key):
        if not path.is_file():
            raise RuntimeError(f"{script} did not write {path}")
    return files


@dataclass(frozen=True)
class NodeKey:
    """A SuperNode's authentication key pair (OpenSSH format, EC P-384)."""

    private_key: Path
    public_key: Path


def write_new_file(path: Path, data: bytes, mode: int = 0o600) -> None:
    """Write ``path`` as a new file with ``mode`` from its first byte (default 0600: owner only).

    A file already at ``path`` is removed first: its mode, and whoever holds it open, are not this
    file's. ``mode`` is exact: a permissive umask (``umask 000``) widens nothing.
    """
    path.unlink(missing_ok=True)
    descriptor = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    os.fchmod(descriptor, mode)  # a strict umask narrows the mode os.open sets; this is the one asked for
    with os.fdopen(descriptor, "wb") as handle:
        handle.write(data)


def make_node_keys(out_dir: Path, names: Sequence[str]) -> list[NodeKey]:
    """One EC P-384 key pair per name, as ``ssh-keygen -t ecdsa -b 384 -N ""`` makes them.

    The private key goes to ``--auth-supernode-private-key``, the public key to
    ``flwr supernode register``. Private keys are 0600 from their first byte, in a 0700 folder.
    """
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import ec

    out_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
    out_dir.chmod(0o700)  # a folder that was there already
    keys = []
    for name in names:
        private = ec.generate_private_key(ec.SECP384R1())
        private_path, public_path = out_dir / name, out_dir / f"{name}.pub"
        write_new_file(private_path, private.private_bytes(serialization.Encoding.PEM,
                                                           serialization.PrivateFormat.OpenSSH,
                                                           serialization.NoEncryption()))
        public = private.public_key().public_bytes(serialization.Encoding.OpenSSH,
                                                   serialization.PublicFormat.OpenSSH)
        write_new_file(public_path, public + f" {name}\n".encode(), mode=0o644)  # readable, never writable
        keys.append(NodeKey(private_path, public_path))
    return keys


def robot_node_configs(num_robots: int, data_dirs: Sequence[Path | str] | None = None) -> list[dict[str, object]]:
    """Node configs of ``num_robots`` robots.

    ``partition-id``/``num-partitions`` over the run's dataset, or (``data_dirs``, one per robot)
    each robot's own folder, keyed by its index.
    """
    if data_dirs is None:
        return [{"partition-id": i, "num-partitions": num_robots} for i in range(num_robots)]
    if len(data_dirs) != num_robots:
        raise ValueError(f"{len(data_dirs)} robot data folders given for {num_robots} robots")
    configs: list[dict[str, object]] = []
    for i, folder in enumerate(data_dirs):
        if not Path(folder).is_dir():
            raise FileNotFoundError(f"robot {i}: data folder {folder} does not exist")
        # partition-id only names the robot (stable key, seeds); its data is the whole folder
        configs.append({"partition-id": i, "data-dir": str(Path(folder).resolve())})
    return configs


class LocalDeployment:
    """One SuperLink and ``num_robots`` SuperNodes on 127.0.0.1, all stopped by PID on exit.

    Parameters
    ----------
    work_dir : Path
        Folder for Flower's home (``FLWR_HOME``), certificates, keys, the SuperLink database and
        one log file per process.
    node_configs : sequence of mappings
        One ``--node-config`` per robot (see :func:`robot_node_configs`).
    tls : bool
        Serve the SuperLink over TLS with certificates made here (``docker/certs.sh``).
    node_auth : bool
        SuperNode authentication (needs ``tls``): keys made and registered here.
    isolation : {"subprocess", "process"}
        How ClientApps (and the ServerApp) are started; with ``process`` this class starts one
        ``flower-superexec`` per SuperNode and one for the SuperLink, as in ``docker/compose.yml``.
    superexec_poll_interval : float, optional
        ``FLWR_SUPEREXEC_TASK_POLL_INTERVAL``: seconds between a SuperExec's task polls
        (Flower's default 1.0).
    startup_timeout : float
        Seconds the robots have to connect (the SuperLink has 60 s to open its port).
    database : str or Path
        The SuperLink's ``--database``: :data:`IN_MEMORY_DATABASE` (default), or a SQLite file.
    """

    def __init__(self, work_dir: Path, node_configs: Sequence[Mapping[str, object]], tls: bool = False,
                 node_auth: bool = False, isolation: str = "subprocess",
                 superexec_poll_interval: float | None = None, startup_timeout: float = 120,
                 database: str | Path = IN_MEMORY_DATABASE) -> None:
        if isolation not in ISOLATIONS:
            raise ValueError(f"isolation must be one of {ISOLATIONS}, got {isolation!r}")
        if node_auth and not tls:
            raise ValueError("node authentication needs TLS (Flower refuses --enable-supernode-auth without it)")
        if not node_configs:
            raise ValueError("a deployment needs at least one robot")
        self.work_dir = Path(work_dir).resolve()
        self.node_configs = [dict(c) for c in node_configs]
        self.tls, self.node_auth, self.isolation = tls, node_auth, isolation
        self.startup_timeout = startup_timeout
        self.database = database
        self.home = self.work_dir / "flwr-home"
        self.env = flower_env(self.home)
        if superexec_poll_interval is not None:
            self.env["FLWR_SUPEREXEC_TASK_POLL_INTERVAL"] = str(superexec_poll_interval)
        self.processes = FlowerProcesses(self.env, self.work_dir / "logs")
        self.port = free_port()
        self.robot_ports: list[int] = []
        self.certificates: TlsFiles | None = None
        self.keys: list[NodeKey] = []

    @property
    def address(self) -> str:
        """The SuperLink's address (Fleet, Control and Runtime APIs share one port in 1.42)."""
        return f"127.0.0.1:{self.port}"

    @staticmethod
    def robot_name(index: int) -> str:
        """Process name (and log file stem) of robot ``index``'s SuperNode."""
        return f"supernode-{index}"

    # ------------------------------------------------------------------ start
    def start(self) -> None:
        """Start the SuperLink, register keys if asked, start every robot, wait until all are connected."""
        self.work_dir.mkdir(parents=True, exist_ok=True)
        tls_args = None
        if self.tls:
            self.certificates = make_certificates(self.work_dir / "certs")
            tls_args = (self.certificates.ca_cert, self.certificates.server_cert, self.certificates.server_key)
        write_connection(self.home, self.address,
                         root_certificates=self.certificates.ca_cert if self.certificates else None)
        extra = ["--isolation", self.isolation]
        if self.node_auth:
            extra.append("--enable-supernode-auth")
        self.processes.superlink(self.port, simulation=False, database=self.database, tls=tls_args, extra=extra)
        if self.isolation == "process":
            ca_cert = self.certificates.ca_cert if self.certificates else None
            self._superexec("superexec-serverapp", self.address, ca_cert, essential=True)
        if self.node_auth:
            names = [self.robot_name(i) for i in range(len(self.node_configs))]
            self.keys = make_node_keys(self.work_dir / "keys", names)
            for key in self.keys:
                self._flwr(["supernode", "register", str(key.public_key), CONNECTION])
        for index, node_config in enumerate(self.node_configs):
            port = free_port()
            self.robot_ports.append(port)
            self.processes.supernode(
                self.robot_name(index), self.address, port, node_config,
                root_certificates=self.certificates.ca_cert if self.certificates else None,
                auth_private_key=self.keys[index].private_key if self.keys else None,
                isolation=self.isolation, wait=False,  # all start at once; see wait_for_robots
            )
            if self.isolation == "process":
                # the Runtime API between a SuperNode and its SuperExec stays on the robot (loopback)
                self._superexec(f"superexec-{index}", f"127.0.0.1:{port}", None)
        self.wait_for_robots(len(self.node_configs))

    def _superexec(self, name: str, runtime_address: str, root_certificates: Path | None,
                   essential: bool = False) -> None:
        command = ["flower-superexec", "--runtime-api-address", runtime_address]
        command += ["--insecure"] if root_certificates is None else ["--root-certificates", str(root_certificates)]
        self.processes.start(name, command, essential=essential)

    def _flwr(self, args: Sequence[str], timeout: float = 120) -> str:
        result = subprocess.run(["flwr", *args], check=False, capture_output=True, text=True, env=self.env,
                                timeout=timeout)
        if result.returncode != 0:
            raise RuntimeError(f"flwr {' '.join(args)} failed ({result.returncode}):\n{result.stdout}{result.stderr}")
        return result.stdout

    def connected_robots(self) -> int:
        """SuperNodes the SuperLink lists as online (``flwr supernode list``)."""
        out = self._flwr(["supernode", "list", CONNECTION, "--format", "json"])
        nodes = json.loads(out).get("nodes", [])
        return sum(1 for n in nodes if str(n.get("status", "online")).lower() == "online")

    def wait_for_robots(self, count: int) -> None:
        """Wait until ``count`` SuperNodes are online, at most ``startup_timeout`` seconds."""
        deadline = time.monotonic() + self.startup_timeout
        online = 0
        while time.monotonic() < deadline:
            for name, process in self.processes.processes:
                if process.poll() is not None:
                    raise RuntimeError(f"{name} exited with {process.returncode}; see "
                                       f"{self.processes.log_dir / (name + '.log')}")
            online = self.connected_robots()
            if online >= count:
                return
            time.sleep(2.0)
        raise TimeoutError(f"only {online} of {count} SuperNodes online after {self.startup_timeout:.0f}s; "
                           f"logs in {self.processes.log_dir}")

    # ------------------------------------------------------------------ run
    def run(self, run_config: Mapping[str, object], timeout: float = 7200) -> tuple[int, str]:
        """``flwr run APP_DIR <connection>``; return the run id and its final status.

        Raises
        ------
        FlowerRunError
            The SuperLink or the SuperExec running the ServerApp died, or ``timeout`` passed.
        """
        return flwr_run(self.env, CONNECTION, APP_DIR, dict(run_config), log_path=self.work_dir / "flwr-run.log",
                        timeout=timeout, watch=self.processes.dead)

    def kill_robot(self, index: int) -> None:
        """Kill robot ``index``'s SuperNode and everything it started (SIGKILL: a crash, no goodbye)."""
        name = self.robot_name(index)
        for pname, process in self.processes.processes:
            if pname in (name, f"superexec-{index}"):
                try:
                    os.killpg(process.pid, signal.SIGKILL)  # each was started in its own session
                except ProcessLookupError:
                    pass
        log(logging.WARNING, "Killed %s (robot %d)", name, index)

    def pids(self) -> list[int]:
        """Every live process of this deployment (see :func:`processes_of`)."""
        return processes_of(self.home)

    # ------------------------------------------------------------------ stop
    def stop(self) -> None:
        """Stop every process started here, by PID, and any process left behind with our FLWR_HOME."""
        self.processes.stop()

    def __enter__(self) -> LocalDeployment:
        try:
            self.start()
        except BaseException:
            self.stop()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def deploy_local(run_config: Mapping[str, object], node_configs: Sequence[Mapping[str, object]],
                 work_dir: Path | None = None, tls: bool = False, node_auth: bool = False,
                 isolation: str = "subprocess", superexec_poll_interval: float | None = None,
                 database: str | Path = IN_MEMORY_DATABASE) -> tuple[str, Path]:
    """Start a deployment, run the app once, stop everything; return the final status and the work folder.

    The work folder holds the logs. A stop signal stops every process first, then marks the run
    ``interrupted`` (:class:`Interrupted` is raised); a run that fails without a word from its
    ServerApp is marked ``failed``.
    """
    run_config, run_dir = fix_run_folder(run_config, len(node_configs))
    work_dir = Path(work_dir or tempfile.mkdtemp(prefix="mtf-grasp-deploy-"))
    with stop_on_signals(), recording_the_end(run_dir) as outcome:
        with LocalDeployment(work_dir, node_configs, tls, node_auth, isolation, superexec_poll_interval,
                             database=database) as deployment:
            deployment.processes.watch_run_folder(run_dir)  # marked interrupted should this process be killed
            run_id, status = deployment.run(run_config)
        outcome["status"] = status
    log(logging.INFO, "Run %d ended %s (logs in %s; results in %s)", run_id, status, work_dir, run_dir)
    return status, work_dir


def configure_parser(parser: argparse.ArgumentParser) -> None:
    """``mtf-grasp deploy-local``."""
    add_run_config_option(parser)
    parser.add_argument("--num-robots", type=int, default=7, help="SuperNodes to start (default 7)")
    parser.add_argument("--robot-data-dir", action="append", default=None, type=Path, metavar="DIR",
                        help="robot i's own data folder (node config data-dir), once per robot, in order; "
                             "default: partition-id/num-partitions over the run's dataset")
    parser.add_argument("--tls", action="store_true", help="TLS with a CA and certificate made by docker/certs.sh")
    parser.add_argument("--node-auth", action="store_true",
                        help="SuperNode authentication (implies --tls): keys made and registered here")
    parser.add_argument("--isolation", choices=ISOLATIONS, default="subprocess",
                        help="subprocess: SuperNodes start their SuperExec; process: separate SuperExecs")
    parser.add_argument("--superexec-poll-interval", type=float, default=None, metavar="SECONDS",
                        help="seconds between SuperExec task polls (Flower's default 1.0)")
    parser.add_argument("--superlink-database", default=IN_MEMORY_DATABASE, metavar="PATH",
                        help="the SuperLink's state: a SQLite file, or the default :flwr-in-memory: (no file lock "
                             "for a CPU-starved SuperLink to time out on)")
    parser.add_argument("--work-dir", type=Path, default=None, help="folder for Flower's home, certificates and logs")


def run(args: argparse.Namespace) -> int:
    """Deploy, run, stop; exit status 1 unless the run finished completed."""
    num_robots = len(args.robot_data_dir) if args.robot_data_dir else args.num_robots
    if num_robots < 1:
        raise ArgumentError(f"--num-robots must be >= 1, got {num_robots}")
    configs = robot_node_configs(num_robots, args.robot_data_dir)

    def start() -> tuple[str, Path]:
        values = read_run_config_args(args.run_config)
        values.setdefault("min-robots", num_robots)
        return deploy_local(values, configs, args.work_dir, tls=args.tls or args.node_auth, node_auth=args.node_auth,
                            isolation=args.isolation, superexec_poll_interval=args.superexec_poll_interval,
                            database=args.superlink_database)

    return run_and_report(start)

"""``mtf-grasp simulate``: the app in Flower's simulation engine, every process stopped afterwards.

SIGTERM, SIGINT or SIGHUP stop every process the command started (the SuperLink, its SuperExec,
``flwr-simulation``, Ray's processes) and mark the run's results.json ``interrupted``; the exit
status is then 128 + the signal number.
A SIGKILL, which the command cannot catch, does the same through its watchdog
(:mod:`.watchdog`).

``--ray-address HOST:PORT`` (or ``RAY_ADDRESS``) runs the robots on an existing Ray cluster
instead of a Ray instance of the command's own (docs/ray-cluster.md); the cluster itself is
left running.

:func:`simulate` is the run itself, also what ``mtf-grasp experiments`` runs for each cell: it starts
a simulation SuperLink of its own, runs the app with ``flwr run`` (:mod:`.flwr_cli`), and stops the
SuperLink and every process it started by PID (:mod:`.processes`), so nothing is left running.
"""

from __future__ import annotations

import argparse
import logging
import tempfile
from collections.abc import Callable, Mapping
from pathlib import Path

from flwr.common import log

from mtf_grasp_app.commands import ray_cluster
from mtf_grasp_app.commands.flwr_cli import flower_env, flwr_run, write_connection
from mtf_grasp_app.commands.options import add_run_config_option, read_run_config_args
from mtf_grasp_app.commands.processes import FlowerProcesses, Interrupted, free_port, stop_on_signals
from mtf_grasp_app.commands.run_folders import fix_run_folder, recording_the_end, run_and_report
from mtf_grasp_app.errors import ArgumentError

__all__ = ["configure_parser", "run", "simulate"]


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
    ConfigError
        A run-config value the ServerApp would refuse, a file it reads that is not there, or
        ``num-top`` not below ``num_robots``; nothing was started.
    ray_cluster.RayClusterError
        The Ray cluster is not reachable from here or has no room for one robot; nothing was
        started.
    """
    run_config, run_dir = fix_run_folder(run_config, num_robots)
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
            processes.watch_run_folder(run_dir)  # marked interrupted should this process be killed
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


def configure_parser(parser: argparse.ArgumentParser) -> None:
    """``mtf-grasp simulate``."""
    add_run_config_option(parser)
    parser.add_argument("--num-robots", type=int, default=7, help="simulated SuperNodes (default 7)")
    parser.add_argument("--cpus-per-robot", type=int, default=1,
                        help="CPUs per ClientApp actor (default 1: two robots train at once on 2 cores)")
    parser.add_argument("--gpus-per-robot", type=float, default=0.0, metavar="SHARE",
                        help="GPU share per ClientApp actor (Flower's client-resources-num-gpus; 0.5: two robots "
                             "share a GPU; default 0: no GPU, device auto trains on the CPU)")
    parser.add_argument("--work-dir", type=Path, default=None, help="folder for Flower's home and logs")
    parser.add_argument("--ray-address", default=None, metavar="HOST:PORT",
                        help="run the robots on this existing Ray cluster (its head's GCS address, as `ray start "
                             "--head` printed it; default: RAY_ADDRESS if set, else a Ray instance of this command's "
                             "own); see docs/ray-cluster.md")


def run(args: argparse.Namespace) -> int:
    """Run and report; exit status 1 unless the run finished completed."""
    if args.gpus_per_robot < 0:
        raise ArgumentError(f"--gpus-per-robot must be >= 0, got {args.gpus_per_robot:g}")
    for flag, value in (("--num-robots", args.num_robots), ("--cpus-per-robot", args.cpus_per_robot)):
        if value < 1:
            raise ArgumentError(f"{flag} must be >= 1, got {value}")

    def start() -> tuple[str, Path]:
        values = read_run_config_args(args.run_config)
        values.setdefault("min-robots", args.num_robots)
        return simulate(values, args.num_robots, args.cpus_per_robot, args.work_dir, args.gpus_per_robot,
                        ray_address=args.ray_address)

    return run_and_report(start)

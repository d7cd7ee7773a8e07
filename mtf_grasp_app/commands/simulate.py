"""``mtf-grasp simulate``: the app in Flower's simulation engine, every process stopped afterwards.

SIGTERM, SIGINT or SIGHUP stop every process the command started (the SuperLink, its SuperExec,
``flwr-simulation``, Ray's processes) and mark the run's results.json ``interrupted``; the exit
status is then 128 + the signal number.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from mtf_grasp_app.commands.flower_processes import FlowerRunError, Interrupted, simulate
from mtf_grasp_app.commands.options import add_run_config_option, read_run_config_args
from mtf_grasp_app.settings import ConfigError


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


def run(args: argparse.Namespace) -> int:
    """Run and report; exit status 1 unless the run finished completed."""
    if args.gpus_per_robot < 0:
        raise SystemExit("--gpus-per-robot must be >= 0")
    try:
        values = read_run_config_args(args.run_config)
        values.setdefault("min-robots", args.num_robots)
        status, work_dir = simulate(values, args.num_robots, args.cpus_per_robot, args.work_dir, args.gpus_per_robot)
    except Interrupted as interrupted:  # every process is stopped and results.json says interrupted
        print(f"run {interrupted}: every process it started is stopped")
        return 128 + interrupted.signum
    except FlowerRunError as error:
        print(f"run failed: {error}")
        return 1
    except ConfigError as error:  # refused before Flower started
        print(f"mtf-grasp simulate: {error}", file=sys.stderr)
        return 2
    print(f"run status: {status} (Flower logs: {work_dir})")
    return 0 if status == "finished:completed" else 1

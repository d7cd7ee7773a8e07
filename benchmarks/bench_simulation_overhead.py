"""Wall time of one MTF-Grasp run through Flower's simulation engine vs the same training in a plain
PyTorch loop (same data, partitions, epochs, model, seeds; one process, all cores).

    python benchmarks/bench_simulation_overhead.py [--run-config FILE|K=V ...] [--num-robots 7]

Prints both wall times and their ratio (goal for the paper's schedule: <= 1.25). The Flower figure
includes everything `mtf-grasp simulate` does: starting the SuperLink, Ray and the ClientApp actors,
ranking, every message, per-round server evaluation and the final per-robot evaluation.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
from flwr.app import ArrayRecord

from mtf_grasp_app.commands.flower_processes import simulate
from mtf_grasp_app.commands.options import read_run_config_args
from mtf_grasp_app.data.dataset import GraspDataset
from mtf_grasp_app.federation.robot import evaluate_arrays, load_robot_data, new_model, train_robot
from mtf_grasp_app.grasp.threads import configure_threads
from mtf_grasp_app.settings import load_settings
from strategies.aggregation import weighted_average
from strategies.ranking import RobotReport, rank_robots


def plain_loop(config: dict, num_robots: int) -> float:
    """The same MTF-Grasp-Avg schedule as one sequential PyTorch program; returns seconds."""
    settings = load_settings({**config, "min-robots": num_robots})
    configure_threads(None)
    started = time.perf_counter()
    robots = [load_robot_data(settings, {"partition-id": i, "num-partitions": num_robots}) for i in range(num_robots)]
    reports = [RobotReport(i, str(i), r.num_examples, r.dds) for i, r in enumerate(robots)]
    ranking = rank_robots(reports, settings.num_top, settings.lambda_dds, settings.lambda_dqs)
    arrays = ArrayRecord(new_model(settings).state_dict())
    test = GraspDataset(robots[0].data.test, None, augment=False)
    for server_round in range(1, settings.num_server_rounds + 1):
        groups, sizes = [], []
        for top in ranking.top_level:
            seed = train_robot(settings, robots[top.node_id], arrays, settings.top_epochs, server_round, "top").arrays
            members = [top.node_id] + [m.node_id for m in ranking.members(top.node_id)]
            models = [train_robot(settings, robots[m], seed, settings.low_epochs, server_round, "local").arrays
                      for m in members]
            weights = [robots[m].num_examples for m in members]
            groups.append(weighted_average(models, weights))
            sizes.append(sum(weights))
        arrays = weighted_average(groups, sizes)
        evaluate_arrays(settings, arrays, test)
    return time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run-config", action="append", default=[], metavar="FILE|K=V")
    parser.add_argument("--num-robots", type=int, default=7)
    args = parser.parse_args()
    config = read_run_config_args(args.run_config)
    config.update({"strategy": "mtf-avg", "evaluate-robots": False})
    with tempfile.TemporaryDirectory() as tmp:
        config["output-dir"] = tmp
        config["run-name"] = "bench"
        config["min-robots"] = args.num_robots
        # Warm the preprocessing cache first so neither side pays for decoding images.
        load_robot_data(load_settings(config), {"partition-id": 0, "num-partitions": args.num_robots})
        started = time.perf_counter()
        status, _ = simulate(config, num_robots=args.num_robots, work_dir=Path(tmp) / "flower")
        flower = time.perf_counter() - started
        if status != "finished:completed":
            raise SystemExit(f"simulation ended {status}")
        rounds = json.loads((Path(tmp) / "bench" / "results.json").read_text())["rounds"]
        in_rounds = float(np.sum([r["seconds"] for r in rounds]))
    plain = plain_loop(config, args.num_robots)
    print(f"config: {json.dumps({k: v for k, v in config.items() if k not in ('output-dir', 'run-name')})}")
    print(f"flower simulation wall time : {flower:8.1f} s (rounds themselves {in_rounds:.1f} s)")
    print(f"plain PyTorch loop          : {plain:8.1f} s")
    print(f"ratio                       : {flower / plain:8.2f}")


if __name__ == "__main__":
    main()

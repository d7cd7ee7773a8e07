"""Flower's simulation engine against the same jobs in a plain process pool: what Flower costs.

    python benchmarks/bench_simulation_overhead.py [--run-config FILE|K=V ...] [--num-robots 7] [--workers N]
                                                   [--skip-flower | --skip-plain] [--keep DIR]

Both sides run one MTF-Grasp-Avg/-Nova run of the given run config (default: the paper's schedule)
with the same parallelism, the same jobs in the same dependency order and the same evaluations:

* **Flower**: ``mtf-grasp simulate`` (SuperLink, Ray, one single-threaded ClientApp actor per CPU,
  ranking query, every message, per-round server evaluation, each robot's own model evaluated at
  the end, the final model delivered);
* **plain**: a ``concurrent.futures`` pool of ``--workers`` processes (default: the CPUs Ray sees,
  so as many as Flower's actors), torch threads = 1 in each. Per round each top-level robot's
  ``e_t`` job goes first; as soon as it ends, its group's jobs (the members' and the top-level
  robot's own ``e_r`` job, in partition order: the order in which Flower's simulation engine takes
  a wave's messages, one per node per pass over the nodes) join the pool's queue;
  each group is aggregated once its jobs ended, then the groups, then the global model is
  evaluated on the server's test set. At the end every robot evaluates its own last local model.
  The robots' training is :func:`~mtf_grasp_app.federation.robot.train_robot` and the aggregation
  :func:`strategies.aggregation.aggregate_updates`, as in the app, so both sides reach the same
  accuracies (printed, and compared).

It prints each side's wall time, Flower / plain (goal <= 1.10), and each against the compute floor:
the jobs' own training seconds (each job timed where it ran, from its start to its trained model;
Flower's from results.json's ``timeline``) summed and divided by the workers. ``--keep DIR`` keeps
the Flower run's folder (results.json with its timeline: ``mtf-grasp report DIR --timeline``).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from flwr.app import Array, ArrayRecord

from mtf_grasp_app.commands.options import read_run_config_args
from mtf_grasp_app.commands.simulate import simulate
from mtf_grasp_app.data.dataset import GraspDataset
from mtf_grasp_app.federation.robot import Phase, evaluate_arrays, load_robot_data, new_model, train_robot
from mtf_grasp_app.grasp.threads import configure_threads
from mtf_grasp_app.settings import RunSettings, load_settings
from strategies.aggregation import aggregate_updates
from strategies.ranking import Ranking, RobotReport, natural_key, rank_robots

State = dict[str, np.ndarray]


def _state(arrays: ArrayRecord) -> State:
    return {k: v.numpy() for k, v in arrays.items()}


def _arrays(state: State) -> ArrayRecord:
    return ArrayRecord({k: Array(v) for k, v in state.items()})


# ------------------------------------------------------------------------------- pool workers

_SETTINGS: RunSettings | None = None
_NUM_ROBOTS = 0


def _init_worker(config: dict, num_robots: int) -> None:
    """One single-threaded trainer per process, as one Ray actor with one CPU is."""
    global _SETTINGS, _NUM_ROBOTS
    os.environ["OMP_NUM_THREADS"] = "1"
    configure_threads(1)
    _SETTINGS, _NUM_ROBOTS = load_settings(config), num_robots


@dataclass(frozen=True)
class JobResult:
    partition: int
    phase: str
    state: State
    num_examples: int
    normaliser: float
    worker: int
    start: float
    end: float


def _train_job(partition: int, phase: str, state: State, epochs: int, server_round: int) -> JobResult:
    """One robot's training, timed as the ClientApp times it (from the message to the trained model)."""
    start = time.time()
    assert _SETTINGS is not None
    robot = load_robot_data(_SETTINGS, {"partition-id": partition, "num-partitions": _NUM_ROBOTS})
    seed_phase = Phase.TOP if phase == "top" else Phase.LOCAL
    update = train_robot(_SETTINGS, robot, _arrays(state), epochs, server_round, seed_phase)
    return JobResult(partition, phase, _state(update.arrays), robot.num_examples, update.normaliser, os.getpid(),
                     start, time.time())


def _evaluate_job(partition: int, state: State) -> float:
    """A robot's own last local model on its test set (the final per-robot evaluation)."""
    assert _SETTINGS is not None
    robot = load_robot_data(_SETTINGS, {"partition-id": partition, "num-partitions": _NUM_ROBOTS})
    return evaluate_arrays(_SETTINGS, _arrays(state), robot.test).accuracy


# ------------------------------------------------------------------------------- the plain run

@dataclass
class PlainRun:
    wall: float
    jobs: list[JobResult]
    accuracies: list[float]
    final_accuracy: float


def _ranking(settings: RunSettings, num_robots: int) -> Ranking:
    robots = [load_robot_data(settings, {"partition-id": i, "num-partitions": num_robots}) for i in range(num_robots)]
    reports = [RobotReport(i, str(i), r.num_examples, r.dds) for i, r in enumerate(robots)]
    return rank_robots(reports, settings.num_top, settings.lambda_dds, settings.lambda_dqs)


def plain_run(config: dict, num_robots: int, workers: int) -> PlainRun:
    """The MTF-Grasp schedule in a pool of ``workers`` single-threaded processes; see the module docstring."""
    started = time.perf_counter()
    settings = load_settings(config)
    ranking = _ranking(settings, num_robots)
    test = GraspDataset(load_robot_data(settings, {"partition-id": 0, "num-partitions": num_robots}).data.test,
                        None, augment=False)
    arrays = ArrayRecord(new_model(settings).state_dict())
    aggregation, jobs, accuracies = settings.aggregation, [], []
    local: dict[int, State] = {}
    with ProcessPoolExecutor(workers, initializer=_init_worker, initargs=(config, num_robots)) as pool:
        for server_round in range(1, settings.num_server_rounds + 1):
            global_state = _state(arrays)
            pending: dict[Future, int] = {}  # future -> its group's top-level robot
            wave: dict[int, list[JobResult]] = {}
            seeds: dict[int, JobResult] = {}
            for top in ranking.top_level:
                future = pool.submit(_train_job, int(top.key), "top", global_state, settings.top_epochs, server_round)
                pending[future] = int(top.key)
            groups: dict[int, tuple[ArrayRecord, int, float]] = {}
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for future in done:
                    group, result = pending.pop(future), future.result()
                    jobs.append(result)
                    if result.phase == "top":
                        seeds[group] = result
                        # in partition order, as Flower's simulation engine runs a wave's messages
                        wave[group] = []
                        robots = sorted([group] + [int(m.key) for m in ranking.members(group)])
                        for partition in robots:
                            phase = "own" if partition == group else "member"
                            pending[pool.submit(_train_job, partition, phase, result.state, settings.low_epochs,
                                                server_round)] = group
                        continue
                    local[result.partition] = result.state
                    wave[group].append(result)
                    if len(wave[group]) == len(ranking.members(group)) + 1:
                        # the relay's order: its own model first, then the members in key order
                        ordered = sorted(wave[group], key=lambda j: (j.phase != "own", natural_key(str(j.partition))))
                        seed = seeds[group]
                        model, tau = aggregate_updates(_arrays(seed.state), [_arrays(j.state) for j in ordered],
                                                       [j.num_examples for j in ordered],
                                                       [j.normaliser for j in ordered], aggregation)
                        groups[group] = (model, sum(j.num_examples for j in ordered), seed.normaliser + tau)
            order = [int(t.key) for t in ranking.top_level]
            arrays, _ = aggregate_updates(arrays, [groups[g][0] for g in order], [groups[g][1] for g in order],
                                          [groups[g][2] for g in order], aggregation)
            accuracies.append(evaluate_arrays(settings, arrays, test).accuracy)
        final_accuracy = evaluate_arrays(settings, arrays, test).accuracy
        if settings.evaluate_robots:
            list(pool.map(_evaluate_job, list(local), list(local.values())))
    return PlainRun(time.perf_counter() - started, jobs, accuracies, final_accuracy)


# ------------------------------------------------------------------------------- the Flower run

@dataclass
class FlowerRun:
    wall: float
    job_seconds: list[float]
    workers: int
    accuracies: list[float]
    final_accuracy: float


def flower_run(config: dict, num_robots: int, keep: Path | None = None) -> FlowerRun:
    """``mtf-grasp simulate`` with ``config``, timed from the call to the last process stopped.

    ``keep``: the run folder's parent (the run is ``keep/bench``); else a temporary folder.
    """
    with tempfile.TemporaryDirectory() as tmp:
        output = keep if keep is not None else Path(tmp)
        run_config = {**config, "output-dir": str(output), "run-name": "bench"}
        started = time.perf_counter()
        status, _ = simulate(run_config, num_robots=num_robots, work_dir=Path(tmp) / "flower")
        wall = time.perf_counter() - started
        if status != "finished:completed":
            raise SystemExit(f"simulation ended {status}")
        results = json.loads((output / "bench" / "results.json").read_text())
    jobs = [j for r in results["rounds"] for j in r.get("timeline") or []]
    return FlowerRun(wall, [j["seconds"] for j in jobs], len({j["worker"] for j in jobs}),
                     [r["accuracy"] for r in results["rounds"]], results["final"]["accuracy"])


def _cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run-config", action="append", default=[], metavar="FILE|K=V")
    parser.add_argument("--num-robots", type=int, default=7)
    parser.add_argument("--workers", type=int, default=_cpus(),
                        help="plain pool size (default: the CPUs, as many as Flower's one-CPU actors)")
    parser.add_argument("--skip-flower", action="store_true", help="time the plain pool only")
    parser.add_argument("--skip-plain", action="store_true", help="time the Flower simulation only")
    parser.add_argument("--keep", type=Path, default=None, metavar="DIR",
                        help="keep the Flower run's folder as DIR/bench (results.json, timeline)")
    args = parser.parse_args()
    config = {**read_run_config_args(args.run_config), "min-robots": args.num_robots}
    settings = load_settings(config)
    if not settings.strategy.startswith("mtf"):
        raise SystemExit("the plain side runs MTF-Grasp's two tiers: strategy must be mtf-avg or mtf-nova")
    # Warm the preprocessing cache first so neither side pays for decoding images.
    load_robot_data(settings, {"partition-id": 0, "num-partitions": args.num_robots})
    print(f"config: {json.dumps(config)}; load before: {os.getloadavg()[0]:.2f}", flush=True)
    flower = None if args.skip_flower else flower_run(config, args.num_robots, args.keep)
    if flower is not None:
        floor = sum(flower.job_seconds) / flower.workers
        print(f"flower simulation : {flower.wall:8.1f} s wall; {len(flower.job_seconds)} jobs, "
              f"{sum(flower.job_seconds):.1f} s of training on {flower.workers} workers -> floor {floor:.1f} s, "
              f"wall / floor {flower.wall / floor:.3f}; final accuracy {flower.final_accuracy:.4f}", flush=True)
    plain = None if args.skip_plain else plain_run(config, args.num_robots, args.workers)
    if plain is not None:
        seconds = [j.end - j.start for j in plain.jobs]
        floor = sum(seconds) / args.workers
        print(f"plain process pool: {plain.wall:8.1f} s wall; {len(seconds)} jobs, {sum(seconds):.1f} s of training "
              f"on {args.workers} workers -> floor {floor:.1f} s, wall / floor {plain.wall / floor:.3f}; "
              f"final accuracy {plain.final_accuracy:.4f}", flush=True)
    if flower is not None and plain is not None:
        same = flower.accuracies == plain.accuracies and flower.final_accuracy == plain.final_accuracy
        print(f"flower / plain    : {flower.wall / plain.wall:8.3f}  (goal <= 1.10); per-round accuracies "
              f"{'identical' if same else 'DIFFER: ' + str(flower.accuracies) + ' vs ' + str(plain.accuracies)}")
    print(f"load after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()

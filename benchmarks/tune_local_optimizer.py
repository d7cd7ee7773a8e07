"""Vanilla FedAvg and FedNova side by side for local-optimiser settings, without Flower.

    python benchmarks/tune_local_optimizer.py --run-config conf/laptop.toml --beta 0.8 --seeds 1 \
        --optimizer sgd --momentum 0.9 --lr 0.01 0.03 0.1

Each robot trains ``local-epochs`` from the global model with the same functions the ClientApp
uses (``train_robot``), the updates are aggregated with the library's ``weighted_average`` /
``fednova_aggregate`` (what ``ScreenedFedAvg`` / ``ScreenedFedNova`` apply), and the global model is
scored on the held-out test set after every round. Per FedNova round it also prints
``S = tau_eff * sum_i p_i / a_i``, the sum of the weights FedNova gives the robots' updates (FedAvg's
sum is 1): when local training saturates -- every robot reaches about the same point whatever its
step count -- the aggregate lands at ``x + S (x* - x)``, overshooting by ``S - 1`` (docs/experiments.md,
"Why vanilla FedNova collapsed").

Two alternatives that were measured and not adopted (docs/experiments.md, "Settings measured and not adopted"):
``fednova-match`` takes FedNova's direction ``sum_i p_i (x_i - x) / a_i`` with the length of FedAvg's
step ``||sum_i p_i (x_i - x)||`` (its S is printed; it is not in the library), and
``--round-lr-schedule cosine`` trains round ``t`` of ``R`` at ``lr (1 + cos(pi (t - 1) / R)) / 2``
for every strategy (the app keeps one lr for all rounds).

``--score-on DIR`` scores the global model on every image of another synthetic set (``mtf-grasp synth
--out DIR --seed S`` with a seed other than the built-in set's 0) instead of the grid's held-out test
images, so a setting can be chosen on images the grid's test accuracy never sees; training is the same.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import time

import numpy as np
from flwr.app import Array, ArrayRecord

from mtf_grasp_app.commands.options import read_run_config_args
from mtf_grasp_app.commands.train_central import LR_SCHEDULES, epoch_learning_rate
from mtf_grasp_app.data.dataset import GraspDataset
from mtf_grasp_app.data.loading import load_data
from mtf_grasp_app.federation.robot import Phase, evaluate_arrays, load_robot_data, new_model, train_robot
from mtf_grasp_app.grasp.threads import configure_threads
from mtf_grasp_app.settings import load_settings
from strategies.aggregation import fednova_aggregate, fednova_extrapolation, weighted_average


def fedavg_length_fednova(reference: ArrayRecord, records: list[ArrayRecord], weights: list[float],
                          normalisers: list[float]) -> tuple[ArrayRecord, float]:
    """FedNova's direction scaled to FedAvg's step length; returns the model and its S.

    Summed here in float64 rather than stretched from ``fednova_aggregate(..., 1.0)``: that model is
    rounded to float32 first, and on these unstable runs the rounding alone moves the final accuracy
    by up to 19 points, so docs/experiments.md's figures need this sum.
    """
    total = float(sum(weights))
    proportions = [w / total for w in weights]
    base = {key: array.numpy().astype(np.float64) for key, array in reference.items()}
    floats = [key for key, array in reference.items() if np.issubdtype(np.dtype(array.dtype), np.floating)]
    fedavg_step = {key: np.zeros_like(base[key]) for key in floats}
    direction = {key: np.zeros_like(base[key]) for key in floats}
    for record, p, a in zip(records, proportions, normalisers, strict=True):
        for key in floats:
            delta = record[key].numpy().astype(np.float64) - base[key]
            fedavg_step[key] += p * delta
            direction[key] += (p / a) * delta
    length = np.sqrt(sum(float(np.sum(v ** 2)) for v in fedavg_step.values()))
    tau = length / max(np.sqrt(sum(float(np.sum(v ** 2)) for v in direction.values())), 1e-30)
    # FedAvg's weighted mean for the rest (BatchNorm counters), FedNova's scaled direction for the weights
    new = weighted_average(records, weights)
    arrays = {key: (base[key] + tau * direction[key]).astype(reference[key].numpy().dtype)
              if key in floats else new[key].numpy() for key in base}
    return ArrayRecord({key: Array(value) for key, value in arrays.items()}), tau * sum(
        p / a for p, a in zip(proportions, normalisers, strict=True))


def whole_set(settings, folder: str) -> list[GraspDataset]:
    """Every image of the synthetic set in ``folder``, prepared as ``settings`` prepares its data."""
    data = load_data(dataclasses.replace(settings.data, dataset="synthetic", data_dir=folder, categories="").resolved())
    return [GraspDataset(data.train), GraspDataset(data.test)]


def score(settings, arrays: ArrayRecord, parts: list[GraspDataset]) -> tuple[float, float]:
    """Accuracy and loss over ``parts`` together (each part's mean weighted by its size)."""
    stats = [evaluate_arrays(settings, arrays, part) for part in parts]
    total = sum(s.num_examples for s in stats)
    return (sum(s.accuracy * s.num_examples for s in stats) / total,
            sum(s.loss * s.num_examples for s in stats) / total)


def run_vanilla(config: dict, strategy: str, num_robots: int, round_lr_schedule: str = "constant",
                score_on: str | None = None) -> list[tuple[float, float, float]]:
    """(accuracy, loss, S) after every round of vanilla ``strategy``.

    ``strategy`` is "fedavg", "fednova" (the paper's step), "fednova-capK" (the step bounded so
    that S is at most K: ``fednova-max-extrapolation = K``; K = 1 never extrapolates) or
    "fednova-match" (:func:`fedavg_length_fednova`). ``score_on``: a synthetic set scored whole
    (:func:`whole_set`) instead of the held-out test split.
    """
    settings = load_settings({**config, "strategy": strategy.split("-")[0], "min-robots": num_robots})
    robots = [load_robot_data(settings, {"partition-id": i, "num-partitions": num_robots})
              for i in range(num_robots)]
    scoring = whole_set(settings, score_on) if score_on else [robots[0].test]
    arrays = ArrayRecord(new_model(settings).state_dict())
    history = []
    for server_round in range(1, settings.num_server_rounds + 1):
        lr = epoch_learning_rate(settings.lr, round_lr_schedule, server_round, settings.num_server_rounds)
        round_settings = dataclasses.replace(settings, lr=lr)
        updates = [train_robot(round_settings, robot, arrays, settings.local_epochs, server_round, Phase.LOCAL)
                   for robot in robots]
        weights = [robot.num_examples for robot in robots]
        if strategy == "fednova-match":
            arrays, spread = fedavg_length_fednova(arrays, [u.arrays for u in updates], weights,
                                                   [u.normaliser for u in updates])
        elif strategy.startswith("fednova"):
            # "fednova-capK": FedNova's step bounded so that its weights sum to at most K
            # (max_extrapolation, the run config's fednova-max-extrapolation); "fednova": the paper's
            bound = float(strategy.removeprefix("fednova-cap")) if strategy.startswith("fednova-cap") else None
            normalisers = [u.normaliser for u in updates]
            arrays, _ = fednova_aggregate(arrays, [u.arrays for u in updates], weights, normalisers, bound)
            spread = fednova_extrapolation(weights, normalisers)
            spread = spread if bound is None else min(spread, bound)
        else:
            arrays, spread = weighted_average([u.arrays for u in updates], weights), 1.0
        history.append((*score(settings, arrays, scoring), spread))
    return history


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run-config", action="append", default=[], metavar="FILE|K=V")
    parser.add_argument("--num-robots", type=int, default=7)
    parser.add_argument("--beta", type=float, nargs="+", default=[0.8])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1])
    parser.add_argument("--optimizer", default="sgd")
    parser.add_argument("--momentum", type=float, nargs="+", default=[0.9])
    parser.add_argument("--lr", type=float, nargs="+", default=[0.01])
    parser.add_argument("--strategies", nargs="+", default=["fedavg", "fednova"])
    parser.add_argument("--round-lr-schedule", choices=LR_SCHEDULES, default="constant",
                        help="the local lr over the global rounds (the app: constant)")
    parser.add_argument("--score-on", metavar="DIR",
                        help="score on every image of this synthetic set instead of the held-out test split")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    configure_threads(args.threads)
    base = read_run_config_args(args.run_config)
    print("strategy  beta seed optimizer momentum    lr  | final acc  best acc  final loss | S (fednova) | seconds")
    for beta, seed, momentum, lr in itertools.product(args.beta, args.seeds, args.momentum, args.lr):
        config = {**base, "partitioning": "quantity", "beta": beta, "seed": seed,
                  "optimizer": args.optimizer, "momentum": momentum, "lr": lr}
        for strategy in args.strategies:
            started = time.perf_counter()
            history = run_vanilla(config, strategy, args.num_robots, args.round_lr_schedule, args.score_on)
            accs = " ".join(f"{a * 100:.0f}" for a, _, _ in history)
            print(f"{strategy:8s} {beta:5.2f} {seed:4d} {args.optimizer:9s} {momentum:8.2f} {lr:6.3g} | "
                  f"{history[-1][0] * 100:8.1f}  {max(a for a, _, _ in history) * 100:8.1f}  "
                  f"{history[-1][1]:10.4f} | {history[-1][2]:11.2f} | {time.perf_counter() - started:6.1f}"
                  f"   per round: {accs}", flush=True)


if __name__ == "__main__":
    main()

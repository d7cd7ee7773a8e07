"""Sample efficiency of the grasp networks on the built-in synthetic dataset.

For each model (default ``ggcnn``, ``grconvnet``, ``equivariant``) this measures

* its number of trainable parameters;
* training throughput in images/s (forward + backward + Adam step on a batch of real training
  images, data loading excluded) with 1 and 2 torch threads;
* centralised test accuracy (rectangle metric, top-1 grasp) after training on the first 16, 64
  and 256 images of one fixed shuffle of the training split. Every run takes the same number of
  optimiser steps (``--steps``; the epochs are ``steps / ceil(n / batch)``), starts from the same
  seeded initialisation and is scored on the same held-out test split.

It prints a markdown table (and writes it as JSON with ``--json``). The full run takes about
10-15 minutes on an otherwise idle 2-core machine (1 training thread); ``--quick`` is a 1-2 minute
smoke run (8 steps, sizes 16 and 64, 24 test images), whose
accuracies mean nothing. Throughput is the median step time; on a machine shared with other jobs
the figures (2 threads above all) are lower than on an idle one, so the printout ends with the load
average.

Usage::

    python benchmarks/bench_sample_efficiency.py --quick
    python benchmarks/bench_sample_efficiency.py
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout, uninstalled

from flwr.common import log  # noqa: E402

from mtf_grasp_app.data.dataset import GraspDataset  # noqa: E402
from mtf_grasp_app.data.loading import load_data
from mtf_grasp_app.grasp.models import build_model, count_parameters  # noqa: E402
from mtf_grasp_app.grasp.threads import configure_threads  # noqa: E402
from mtf_grasp_app.grasp.training import evaluate, grasp_loss, train_local  # noqa: E402
from tests.helpers import data_spec  # noqa: E402

DEFAULT_MODELS = ("ggcnn", "grconvnet", "equivariant")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="1-2 minute smoke run")
    parser.add_argument("--dataset", default="synthetic", help="synthetic (default), cornell or jacquard")
    parser.add_argument("--data-dir", type=Path, default=None,
                        help="dataset folder (default: the built-in synthetic set)")
    parser.add_argument("--models", nargs="+", default=list(DEFAULT_MODELS))
    parser.add_argument("--train-sizes", nargs="+", type=int, default=None,
                        help="training-set sizes (default 16 64 256; quick: 16 64)")
    parser.add_argument("--steps", type=int, default=None,
                        help="optimiser steps per training run (default 64; quick: 8)")
    parser.add_argument("--test-size", type=int, default=None,
                        help="test images used, from the held-out split (default all; quick: 24)")
    parser.add_argument("--image-size", type=int, default=96)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate, all models")
    parser.add_argument("--no-augment", action="store_true",
                        help="train without the random 90° rotations of the training pipeline")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch threads for the training runs (default 1: the cores are shared)")
    parser.add_argument("--throughput-threads", nargs="+", type=int, default=[1, 2])
    parser.add_argument("--throughput-steps", type=int, default=None,
                        help="timed steps per throughput figure (default 4; quick: 2)")
    parser.add_argument("--parts", nargs="+", choices=["throughput", "accuracy"],
                        default=["throughput", "accuracy"],
                        help="what to measure (e.g. throughput alone, again, on an idle machine)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = parser.parse_args(argv)
    args.train_sizes = args.train_sizes or ([16, 64] if args.quick else [16, 64, 256])
    args.steps = args.steps or (8 if args.quick else 64)
    args.test_size = args.test_size or (24 if args.quick else None)
    args.throughput_steps = args.throughput_steps or (2 if args.quick else 4)
    if min(args.train_sizes) < 1 or args.steps < 1 or args.batch_size < 1:
        parser.error("train sizes, steps and batch size must be positive")
    return args


def measure_throughput(
    name: str, batch: tuple[torch.Tensor, torch.Tensor], threads: int, steps: int, seed: int
) -> float:
    """Training images per second for one model at a given thread count.

    One warm-up step, then the median of ``steps`` timed steps: the median resists the bursts of
    other processes on a shared machine better than the total.
    """
    configure_threads(threads)
    torch.manual_seed(seed)
    model = build_model(name).train()
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-3)
    x, y = batch

    def step() -> None:
        optimiser.zero_grad(set_to_none=True)
        grasp_loss(model(x), y).backward()
        optimiser.step()

    step()  # warm-up: allocations, oneDNN kernel selection
    durations = []
    for _ in range(steps):
        start = time.perf_counter()
        step()
        durations.append(time.perf_counter() - start)
    return len(x) / float(np.median(durations))


def train_and_score(
    name: str, train_set: GraspDataset, test_set: GraspDataset, steps: int, args: argparse.Namespace
) -> dict[str, float]:
    """Train a fresh model for ``steps`` optimiser steps and return its test accuracy and loss."""
    steps_per_epoch = math.ceil(len(train_set) / args.batch_size)
    epochs = max(1, round(steps / steps_per_epoch))
    torch.manual_seed(args.seed)
    model = build_model(name)
    stats = train_local(model, train_set, epochs=epochs, batch_size=args.batch_size, lr=args.lr,
                        seed=args.seed)
    scored = evaluate(model, test_set)
    return {"accuracy": scored.accuracy, "test_loss": scored.loss, "steps": stats.num_steps,
            "epochs": epochs, "train_loss": stats.loss, "seconds": stats.seconds}


def markdown_table(results: dict[str, dict], sizes: list[int], threads: list[int]) -> str:
    header = ["model", "params"] + [f"img/s ({t} thr)" for t in threads]
    header += [f"acc @ {n}" for n in sizes] + [f"test loss @ {n}" for n in sizes]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for name, result in results.items():
        row = [f"`{name}`", f"{result['params']:,}"]
        row += [f"{result['throughput'][str(t)]:.1f}" for t in threads]
        row += [f"{100 * result['runs'][str(n)]['accuracy']:.1f} %" for n in sizes]
        row += [f"{result['runs'][str(n)]['test_loss']:.4f}" for n in sizes]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    started = time.perf_counter()
    data = load_data(data_spec(args.dataset, data_dir=args.data_dir, image_size=args.image_size,
                           seed=args.seed))
    pool = len(data.train)
    sizes = sorted(set(args.train_sizes))
    if sizes[-1] > pool:
        log(logging.WARNING, f"only {pool} training images: sizes above it use all {pool}")
        sizes = sorted({min(n, pool) for n in sizes})
    # Nested subsets of one shuffle: the 16 images are among the 64, which are among the 256.
    order = np.random.default_rng(args.seed).permutation(pool)
    test_count = len(data.test) if args.test_size is None else min(args.test_size, len(data.test))
    test_set = GraspDataset(data.test, indices=np.arange(test_count), augment=False)
    augment = not args.no_augment

    results: dict[str, dict] = {}
    probe = GraspDataset(data.train, indices=order[: args.batch_size], augment=False)
    batch = (torch.stack([probe[i][0] for i in range(len(probe))]),
             torch.stack([probe[i][1] for i in range(len(probe))]))
    for name in args.models:
        result: dict = {"params": count_parameters(build_model(name)), "throughput": {}, "runs": {}}
        for threads in args.throughput_threads if "throughput" in args.parts else []:
            ips = measure_throughput(name, batch, threads, args.throughput_steps, args.seed)
            result["throughput"][str(threads)] = ips
            log(logging.INFO, f"{name}: {ips:.1f} training images/s with {threads} thread(s)")
        configure_threads(args.threads)
        for n in sizes if "accuracy" in args.parts else []:
            train_set = GraspDataset(data.train, indices=order[:n], augment=augment, seed=args.seed)
            run = train_and_score(name, train_set, test_set, args.steps, args)
            result["runs"][str(n)] = run
            log(logging.INFO, f"{name} on {n} images: {run['steps']} steps, "
                f"accuracy {100 * run['accuracy']:.1f} % ({run['seconds']:.0f} s)")
        results[name] = result

    elapsed = time.perf_counter() - started
    steps_taken = sorted({run["steps"] for r in results.values() for run in r["runs"].values()})
    table = markdown_table(
        results,
        sizes if "accuracy" in args.parts else [],
        args.throughput_threads if "throughput" in args.parts else [],
    )
    print(table)
    runs = (
        f"{'/'.join(map(str, steps_taken))} steps of batch {args.batch_size} per run (Adam lr "
        f"{args.lr:g}, augment={augment}, {args.threads} training thread(s), seed {args.seed}); "
        if steps_taken
        else f"throughput only, batch {args.batch_size}, median of {args.throughput_steps} steps; "
    )
    print(
        f"\n{args.dataset} data, {args.image_size} px, {test_count} test images, {runs}"
        f"total {elapsed:.0f} s, load average at the end {os.getloadavg()[0]:.1f} "
        f"on {os.cpu_count()} CPUs"
    )
    if args.json is not None:
        args.json.write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()},
                                         "test_images": test_count, "results": results}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Training throughput, data-loading cost and the compute of the paper's federated schedule.

Usage (from the repository root, nothing else running)::

    python benchmarks/bench_training.py                # all models, sizes 96 and 224, 1 and 2 threads
    python benchmarks/bench_training.py --models ggcnn-lite --sizes 96 --threads 2 --skip-data
    python benchmarks/bench_training.py --device cuda --threads 1 --skip-data --trainers 0   # on a GPU

Prints:

1. training throughput (images/s of forward + backward + Adam step at batch 8, random inputs and
   target maps of the real shapes) for every model in ``MODEL_NAMES``, per input size and thread
   count, the best of a few timed windows, on ``--device`` (run-config spelling: ``auto``, ``cpu``,
   ``cuda``, ``cuda:N``; on a GPU the batches live on it and every window ends with a
   synchronisation, so the rate is the GPU's, not the launch queue's);
2. the time of a first (cold cache: decode, crop, resize, write) and a second (cached) preparation
   of the synthetic set, in a temporary cache folder (the synthetic images themselves are
   generated into the normal cache once, if absent, and that time is printed too);
3. the combined throughput of ``--trainers`` processes of one thread each training the default
   model side by side -- how the simulation uses 2 cores (one robot per CPU, two at a time);
4. the estimated training compute of the paper's schedule from the measured throughput of the
   default model and size (one trainer, and the trainers side by side): n robots, R rounds; every round
   each robot trains ``e_r`` epochs on its share (together: ``e_r`` passes over the training set) and
   the top-level robots, holding a share ``beta`` of it under quantity skew with ``j`` top-level
   robots, also train ``e_t`` epochs on theirs: ``R * (e_r + beta * e_t) * N_train`` images. Evaluation is not counted.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mtf_grasp_app.grasp.devices import resolve_device  # noqa: E402
from mtf_grasp_app.grasp.models import MODEL_NAMES, build_model  # noqa: E402
from mtf_grasp_app.grasp.training import grasp_loss  # noqa: E402


def training_throughput(
    model_name: str, size: int, batch_size: int, min_seconds: float, repeats: int = 3, seed: int = 0,
    device: torch.device | None = None,
) -> tuple[float, float]:
    """Images per second of training steps (forward, backward, Adam step) at ``batch_size``.

    On ``device`` (default the CPU): model, optimiser state and batches all live there.

    Returns
    -------
    tuple of float
        Wall-clock rate: the best of ``repeats`` windows of at least ``min_seconds`` (and 3 steps)
        each, the window least disturbed by other processes. CPU-time rate: images per second of
        this process's CPU time, times the thread count -- what the threads would reach on cores of
        their own (waiting threads' spinning counts as work, so it errs low with several threads).
    """
    device = torch.device("cpu") if device is None else device
    torch.manual_seed(seed)
    model = build_model(model_name).to(device)
    model.train()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    x = torch.randn(batch_size, 4, size, size).to(device)
    y = torch.rand(batch_size, 4, size, size).to(device)
    synchronise = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)

    def step() -> None:
        optimizer.zero_grad(set_to_none=True)
        grasp_loss(model(x), y).backward()
        optimizer.step()

    for _ in range(2):  # warm-up: allocator, oneDNN primitive caches, cuDNN autotuning
        step()
    synchronise()
    best = 0.0
    total_steps = 0
    cpu_started = time.process_time()
    for _ in range(repeats):
        steps = 0
        started = time.perf_counter()
        while True:
            step()
            steps += 1
            if device.type == "cuda" and steps % 10:
                continue  # queue ten steps between synchronisations, as training does
            synchronise()
            elapsed = time.perf_counter() - started
            if elapsed >= min_seconds and steps >= 3:
                break
        best = max(best, steps * batch_size / elapsed)
        total_steps += steps
    cpu_seconds = time.process_time() - cpu_started
    return best, total_steps * batch_size / cpu_seconds * torch.get_num_threads()


def _one_thread_throughput(job: tuple[str, int, int, float, int, int]) -> float:
    name, size, batch_size, min_seconds, repeats, seed = job
    torch.set_num_threads(1)
    return training_throughput(name, size, batch_size, min_seconds, repeats, seed)[0]


def side_by_side_throughput(
    model_name: str, size: int, batch_size: int, min_seconds: float, repeats: int, trainers: int
) -> list[float]:
    """Wall-clock images/s of each of ``trainers`` one-thread processes training at the same time."""
    jobs = [(model_name, size, batch_size, min_seconds, repeats, seed) for seed in range(trainers)]
    with multiprocessing.get_context("spawn").Pool(trainers) as pool:
        return pool.map(_one_thread_throughput, jobs)


def data_load_times(image_size: int, crop_size: int) -> dict[str, float]:
    """Seconds to read and prepare the synthetic set with a cold, then a warm prepared-sample cache."""
    from mtf_grasp_app.data.cornell import read_cornell
    from mtf_grasp_app.data.preprocess import prepare
    from mtf_grasp_app.data.synthetic import ensure_synthetic

    started = time.perf_counter()
    root = ensure_synthetic(seed=0)  # generated once into the normal cache if absent
    times = {"ensure_synthetic": time.perf_counter() - started}
    started = time.perf_counter()
    records = read_cornell(root)
    times["read_records"] = time.perf_counter() - started
    previous = os.environ.get("MTF_GRASP_CACHE")
    with tempfile.TemporaryDirectory(prefix="mtf-bench-cache-") as cache:
        os.environ["MTF_GRASP_CACHE"] = cache
        try:
            started = time.perf_counter()
            prepare(records, image_size=image_size, crop_size=crop_size)
            times["prepare_cold"] = time.perf_counter() - started
            started = time.perf_counter()
            prepared = prepare(records, image_size=image_size, crop_size=crop_size)
            float(prepared.inputs[-1].sum())  # touch the memory map
            times["prepare_cached"] = time.perf_counter() - started
        finally:
            if previous is None:
                os.environ.pop("MTF_GRASP_CACHE", None)
            else:
                os.environ["MTF_GRASP_CACHE"] = previous
    times["images"] = float(len(records))
    return times


def schedule_images(
    num_images: int, test_fraction: float, rounds: int, e_r: int, e_t: int, beta: float
) -> tuple[int, float]:
    """Training-set size and images processed by the MTF-Grasp schedule (see the module docstring)."""
    num_test = min(max(int(round(num_images * test_fraction)), 1), num_images - 1)
    num_train = num_images - num_test
    return num_train, rounds * (e_r + beta * e_t) * num_train


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--models", nargs="+", default=list(MODEL_NAMES))
    parser.add_argument("--sizes", nargs="+", type=int, default=[96, 224])
    parser.add_argument("--threads", nargs="+", type=int, default=[1, 2])
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--min-seconds", type=float, default=2.0, help="duration of one timed window")
    parser.add_argument("--repeats", type=int, default=3, help="timed windows per measurement (best is kept)")
    parser.add_argument("--skip-data", action="store_true", help="skip the data-loading measurement")
    parser.add_argument("--device", default="cpu",
                        help="where the throughput is measured: auto, cpu, cuda or cuda:N (default cpu)")
    parser.add_argument("--default-model", default="ggcnn-lite")
    parser.add_argument("--default-size", type=int, default=96)
    parser.add_argument("--default-threads", type=int, default=2)
    parser.add_argument("--trainers", type=int, default=2,
                        help="one-thread trainers run side by side for the schedule estimate (0: skip)")
    parser.add_argument("--robots", type=int, default=7)
    parser.add_argument("--rounds", type=int, default=10)
    parser.add_argument("--e-r", type=int, default=15, help="local epochs of every robot per round")
    parser.add_argument("--e-t", type=int, default=5, help="extra epochs of the top-level robots per round")
    parser.add_argument("--beta", type=float, default=0.5, help="share of the data on the top-level robots")
    parser.add_argument("--num-top", type=int, default=2, help="j, the number of top-level robots")
    parser.add_argument("--images", type=int, default=885)
    parser.add_argument("--test-fraction", type=float, default=0.1)
    args = parser.parse_args(argv)
    try:
        device = resolve_device(args.device)
    except ValueError as error:
        parser.error(f"--device: {error}")

    where = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU"
    print(f"torch {torch.__version__}, {os.cpu_count()} CPUs visible, batch {args.batch_size}, "
          f"device {device} ({where})")
    print(f"{'model':<12} {'size':>4} {'threads':>7} {'images/s':>9} {'(CPU time)':>10}")
    measured: dict[tuple[str, int, int], float] = {}
    cpu_rates: dict[tuple[str, int, int], float] = {}
    for threads in args.threads:
        torch.set_num_threads(threads)
        for name in args.models:
            for size in args.sizes:
                try:
                    rate = training_throughput(name, size, args.batch_size, args.min_seconds, args.repeats,
                                               device=device)
                except (ValueError, RuntimeError, ImportError) as error:
                    print(f"{name:<12} {size:>4} {threads:>7} {'n/a':>9}  ({error})")
                    continue
                measured[(name, size, threads)], cpu_rates[(name, size, threads)] = rate
                print(f"{name:<12} {size:>4} {threads:>7} {rate[0]:>9.1f} {rate[1]:>10.1f}", flush=True)

    if not args.skip_data:
        torch.set_num_threads(max(args.threads))
        times = data_load_times(args.default_size, 224)
        print(
            f"\nsynthetic set ({times['images']:.0f} images, {args.default_size}px): ensure_synthetic "
            f"{times['ensure_synthetic']:.1f} s, read records {times['read_records']:.2f} s, "
            f"prepare cold {times['prepare_cold']:.1f} s, prepare cached {times['prepare_cached']:.2f} s"
        )

    side_by_side: list[float] = []
    if args.trainers > 0:
        side_by_side = side_by_side_throughput(args.default_model, args.default_size, args.batch_size,
                                               args.min_seconds, args.repeats, args.trainers)
        print(
            f"\n{args.trainers} one-thread trainers side by side ({args.default_model}, {args.default_size}px): "
            + " + ".join(f"{rate:.1f}" for rate in side_by_side) + f" = {sum(side_by_side):.1f} images/s"
        )

    num_train, images = schedule_images(args.images, args.test_fraction, args.rounds, args.e_r, args.e_t, args.beta)
    print(
        f"\nschedule: {args.robots} robots, {args.rounds} rounds, e_r = {args.e_r}, e_t = {args.e_t}, "
        f"beta = {args.beta} on j = {args.num_top} top-level robots, {num_train} training images "
        f"-> {images:,.0f} training images processed"
    )
    key = (args.default_model, args.default_size, args.default_threads)
    if key in measured:
        for label, rate in (("wall clock", measured[key]), ("CPU time", cpu_rates[key])):
            seconds = images / rate
            print(
                f"at {rate:.1f} images/s ({label}; {args.default_model}, {args.default_size}px, "
                f"{args.default_threads} threads): {seconds / 60:.1f} min of training compute "
                f"({'within' if seconds <= 600 else 'over'} the 10-minute goal)"
            )
    else:
        print(f"(no measurement for {key}; pass it in --models/--sizes/--threads)")
    if side_by_side:
        seconds = images / sum(side_by_side)
        print(
            f"at {sum(side_by_side):.1f} images/s ({args.trainers} one-thread trainers side by side): "
            f"{seconds / 60:.1f} min of training compute "
            f"({'within' if seconds <= 600 else 'over'} the 10-minute goal)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())

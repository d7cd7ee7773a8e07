"""Training throughput, data-loading cost and the compute of the paper's federated schedule.

Usage (from the repository root, nothing else running)::

    python benchmarks/bench_training.py                # all models, sizes 96 and 224, 1 and 2 threads
    python benchmarks/bench_training.py --models grconvnet-lite --sizes 48 --threads 1 --skip-data
    python benchmarks/bench_training.py --device cuda --threads 1 --skip-data --trainers 0   # on a GPU
    python benchmarks/bench_training.py --compare --repeats 8 --min-seconds 1.5   # CPU options, interleaved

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

``--compare [VARIANT ...]`` prints only a comparison of CPU training options for the default model
and size (:data:`COMPARE_VARIANTS`: channels-last, ``torch.compile``, 2 threads, two 1-thread
trainers side by side, batch 16 / 32, the DataLoader input path, ``no_grad`` vs ``inference_mode``
evaluation, the whole ``evaluate``) against the 1-thread batch-8 baseline, on real synthetic
samples, in interleaved windows so that load drifts hit every variant alike: img/s of wall time
(mean ± sd, min–max) and of CPU time, each as a ratio, with the load average (docs/pipeline.md).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mtf_grasp_app.grasp.devices import resolve_device  # noqa: E402
from mtf_grasp_app.grasp.models import MODEL_NAMES, build_model  # noqa: E402
from mtf_grasp_app.grasp.training import grasp_loss  # noqa: E402
from mtf_grasp_app.settings import RunSettings  # noqa: E402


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


# --------------------------------------------------------------------------------------------------
# The interleaved comparison of CPU training options: --compare
# --------------------------------------------------------------------------------------------------

#: What ``--compare`` can measure, each against ``eager`` (1 thread, batch 8, NCHW, tensors in memory).
COMPARE_VARIANTS = (
    "eager",            # the baseline: the default model, 1 intra-op thread, batch 8, prepared tensors
    "channels-last",    # model and batches in torch.channels_last
    "compile",          # torch.compile(model) (inductor); its compile time is printed apart
    "threads-2",        # 2 intra-op threads
    "side-by-side",     # two 1-thread trainers in two processes at once: their images/s summed
    "batch-16",         # batch 16 (half the optimiser steps per epoch)
    "batch-32",         # batch 32 (a quarter of them)
    "loader",           # the real train_local input path: GraspDataset (augmentation, target
                        # rendering) through a DataLoader with num_workers=0
    "eval-no-grad",     # evaluation forward passes at batch 32 under torch.no_grad (evaluate's mode)
    "eval-inference",   # the same under torch.inference_mode
    "evaluate",         # the whole of evaluate(): forward passes, top-1 decoding, rectangle metric
)


def real_samples(size: int, count: int, augment: bool = True):
    """The first ``count`` training items of the built-in synthetic set at ``size`` px.

    Returns the training :class:`GraspDataset` (augmented as in training), the test one, and
    the first ``count`` training items stacked into in-memory tensors ``(x, y)``.
    """
    from mtf_grasp_app.data.dataset import GraspDataset
    from mtf_grasp_app.data.loading import load_data
    from mtf_grasp_app.settings import load_settings

    settings = load_settings({"image-size": size}, check_paths=False)
    data = load_data(settings.data)
    train_set = GraspDataset(data.train, augment=augment, seed=settings.seed, mirror=settings.augment_mirror)
    test_set = GraspDataset(data.test, augment=False)
    items = [train_set[i] for i in range(min(count, len(train_set)))]
    return train_set, test_set, torch.stack([x for x, _ in items]), torch.stack([y for _, y in items])


def timed_window(run_once, min_seconds: float, threads: int, min_runs: int = 3) -> tuple[float, float]:
    """Call ``run_once`` (it returns the images it processed) until ``min_seconds`` of wall time and
    ``min_runs`` calls have passed, with ``threads`` intra-op threads.

    Returns images per second of wall time and per second of this process's CPU time times
    ``threads`` (what the threads would reach on cores of their own: the CPU-time rate hardly
    moves with the other jobs of a shared machine, the wall-clock rate does).
    """
    torch.set_num_threads(threads)
    images = runs = 0
    wall_started, cpu_started = time.perf_counter(), time.process_time()
    while True:
        images += run_once()
        runs += 1
        wall = time.perf_counter() - wall_started
        if wall >= min_seconds and runs >= min_runs:
            return images / wall, images / max(time.process_time() - cpu_started, 1e-9) * threads


class Trainer:
    """One variant's model, optimiser and batches, measured in windows of at least ``min_seconds``.

    ``window`` returns images per second of wall time and of CPU time (:func:`timed_window`);
    between windows the state (weights, Adam moments, the position in the data) carries on, as in
    a long training run.
    """

    def __init__(self, model_name: str, x: torch.Tensor, y: torch.Tensor, batch_size: int = 8, threads: int = 1,
                 channels_last: bool = False, compiled: bool = False, seed: int = 0) -> None:
        torch.manual_seed(seed)
        self.threads = threads
        self.batch_size = batch_size
        self.memory_format = torch.channels_last if channels_last else torch.contiguous_format
        model = build_model(model_name).to(memory_format=self.memory_format)
        model.train()
        self.optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
        self.model = torch.compile(model) if compiled else model
        self.x = x.contiguous(memory_format=self.memory_format)
        self.y = y
        self.generator = torch.Generator().manual_seed(seed)
        self._order = torch.randperm(len(x), generator=self.generator)
        self._at = 0
        torch.set_num_threads(threads)
        started = time.perf_counter()
        for _ in range(2):  # warm-up (and, compiled, the compilation): not part of any window
            self.step()
        self.setup_seconds = time.perf_counter() - started

    def batch(self) -> tuple[torch.Tensor, torch.Tensor]:
        if self._at + self.batch_size > len(self._order):
            self._order = torch.randperm(len(self.x), generator=self.generator)
            self._at = 0
        rows = self._order[self._at:self._at + self.batch_size]
        self._at += self.batch_size
        return self.x[rows].contiguous(memory_format=self.memory_format), self.y[rows]

    def step(self) -> int:
        x, y = self.batch()
        self.optimizer.zero_grad(set_to_none=True)
        grasp_loss(self.model(x), y).backward()
        self.optimizer.step()
        return len(x)

    def window(self, min_seconds: float) -> tuple[float, float]:
        return timed_window(self.step, min_seconds, self.threads)


class LoaderTrainer(Trainer):
    """:class:`Trainer` reading its batches as ``train_local`` does: the augmented
    :class:`GraspDataset` through a ``DataLoader`` (``num_workers=0``), targets rendered per read."""

    def __init__(self, model_name: str, dataset, batch_size: int = 8, seed: int = 0) -> None:
        from torch.utils.data import DataLoader

        self.loader = DataLoader(dataset, batch_size=batch_size, shuffle=True, num_workers=0,
                                 generator=torch.Generator().manual_seed(seed))
        self._batches = iter(self.loader)
        x, y = next(iter(DataLoader(dataset, batch_size=2)))
        super().__init__(model_name, x, y, batch_size=batch_size, seed=seed)

    def batch(self) -> tuple[torch.Tensor, torch.Tensor]:
        try:
            return next(self._batches)
        except StopIteration:  # the next epoch, as train_local's next pass over the loader
            self._batches = iter(self.loader)
            return next(self._batches)


class EvalForward:
    """Evaluation forward passes at ``batch_size`` in eval mode, under ``no_grad`` or ``inference_mode``."""

    def __init__(self, model_name: str, x: torch.Tensor, inference: bool, batch_size: int = 32,
                 threads: int = 1) -> None:
        torch.manual_seed(0)
        self.model = build_model(model_name).eval()
        self.x = x[:batch_size]
        self.context = torch.inference_mode if inference else torch.no_grad
        self.threads = threads
        self.setup_seconds = 0.0

    def forward(self) -> int:
        self.model(self.x)
        return len(self.x)

    def window(self, min_seconds: float) -> tuple[float, float]:
        with self.context():
            return timed_window(self.forward, min_seconds, self.threads)


class WholeEvaluation:
    """:func:`mtf_grasp_app.grasp.training.evaluate` on the test split, as the server runs it."""

    def __init__(self, model_name: str, test_set, threads: int = 1) -> None:
        torch.manual_seed(0)
        self.model = build_model(model_name)
        self.test_set = test_set
        self.threads = threads
        self.setup_seconds = 0.0

    def evaluate(self) -> int:
        from mtf_grasp_app.grasp.training import evaluate

        return evaluate(self.model, self.test_set, batch_size=32).num_examples

    def window(self, min_seconds: float) -> tuple[float, float]:
        return timed_window(self.evaluate, min_seconds, self.threads, min_runs=1)


def _side_by_side_worker(connection, model_name: str, size: int, seed: int) -> None:
    """One 1-thread trainer of its own process, timing a window each time it is sent ``min_seconds``."""
    torch.set_num_threads(1)
    _, _, x, y = real_samples(size, 256)
    trainer = Trainer(model_name, x, y, seed=seed)
    connection.send(trainer.setup_seconds)
    while (min_seconds := connection.recv()) is not None:
        connection.send(trainer.window(min_seconds))


class SideBySide:
    """Two (``trainers``) one-thread :class:`Trainer` processes timing their windows at the same time."""

    def __init__(self, model_name: str, size: int, trainers: int = 2) -> None:
        context = multiprocessing.get_context("spawn")
        self.connections = []
        self.processes = []
        for seed in range(trainers):
            parent, child = context.Pipe()
            process = context.Process(target=_side_by_side_worker, args=(child, model_name, size, seed), daemon=True)
            process.start()
            self.connections.append(parent)
            self.processes.append(process)
        self.setup_seconds = max(connection.recv() for connection in self.connections)

    def window(self, min_seconds: float) -> tuple[float, float]:
        for connection in self.connections:
            connection.send(min_seconds)
        wall, cpu = zip(*(connection.recv() for connection in self.connections), strict=True)
        return sum(wall), sum(cpu)

    def close(self) -> None:
        for connection, process in zip(self.connections, self.processes, strict=True):
            connection.send(None)
            process.join(timeout=10)


def build_variant(name: str, model_name: str, size: int, samples):
    """The measurable object of variant ``name`` (see :data:`COMPARE_VARIANTS`)."""
    train_set, test_set, x, y = samples
    if name == "eager":
        return Trainer(model_name, x, y)
    if name == "channels-last":
        return Trainer(model_name, x, y, channels_last=True)
    if name == "compile":
        return Trainer(model_name, x, y, compiled=True)
    if name == "threads-2":
        return Trainer(model_name, x, y, threads=2)
    if name.startswith("batch-"):
        return Trainer(model_name, x, y, batch_size=int(name.removeprefix("batch-")))
    if name == "loader":
        return LoaderTrainer(model_name, train_set)
    if name == "side-by-side":
        return SideBySide(model_name, size)
    if name in ("eval-no-grad", "eval-inference"):
        return EvalForward(model_name, x, inference=name == "eval-inference")
    if name == "evaluate":
        return WholeEvaluation(model_name, test_set)
    raise ValueError(f"unknown variant {name!r}; expected one of {', '.join(COMPARE_VARIANTS)}")


def compare(variants: list[str], model_name: str, size: int, repeats: int, min_seconds: float) -> dict[str, dict]:
    """Measure ``variants`` in ``repeats`` interleaved rounds (each round every variant once, the
    order rotated by one each round), so a change of the machine's load or speed hits all alike.

    Returns, per variant: the images/s of each window, the load average (1 min) around each
    window and the set-up seconds (warm-up; for ``compile`` the compilation).
    """
    samples = real_samples(size, 256)
    built = {}
    for name in variants:
        started = time.perf_counter()
        built[name] = build_variant(name, model_name, size, samples)
        print(f"  {name}: set up in {time.perf_counter() - started:.1f} s "
              f"(warm-up steps {built[name].setup_seconds:.1f} s)", flush=True)
    figures = {name: {"rates": [], "cpu-rates": [], "loads": [], "setup-seconds": built[name].setup_seconds}
               for name in variants}
    try:
        for repeat in range(repeats):
            order = variants[repeat % len(variants):] + variants[:repeat % len(variants)]
            for name in order:
                load_before = _load_average()
                wall_rate, cpu_rate = built[name].window(min_seconds)
                figures[name]["rates"].append(wall_rate)
                figures[name]["cpu-rates"].append(cpu_rate)
                figures[name]["loads"].append((load_before + _load_average()) / 2)
            print(f"  round {repeat + 1}/{repeats} done (load {_load_average():.2f})", flush=True)
    finally:
        for variant in built.values():
            if isinstance(variant, SideBySide):
                variant.close()
    return figures


def _load_average() -> float:
    return float(Path("/proc/loadavg").read_text().split()[0])


def compare_table(figures: dict[str, dict], baseline: str = "eager") -> str:
    """Markdown: per variant the wall-clock img/s (mean ± standard deviation, min–max), its ratio to
    the baseline (the evaluation variants: to ``eval-no-grad``), the CPU-time img/s and its ratio,
    the load average around its windows and the set-up seconds."""
    def mean_of(name: str, key: str) -> float:
        return statistics.fmean(figures[name][key]) if name in figures else float("nan")

    lines = ["| variant | img/s mean ± sd | min – max | × eager | CPU-time img/s | × eager (CPU) | load mean "
             "| set-up s |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for name, f in figures.items():
        rates, cpu_rates = f["rates"], f["cpu-rates"]
        mean, cpu_mean = statistics.fmean(rates), statistics.fmean(cpu_rates)
        sd = statistics.stdev(rates) if len(rates) > 1 else 0.0
        reference = "eval-no-grad" if name.startswith("eval-") else baseline
        if name == "evaluate":
            ratio = cpu_ratio = "—"
        else:
            ratio = f"{mean / mean_of(reference, 'rates'):.2f}"
            cpu_ratio = f"{cpu_mean / mean_of(reference, 'cpu-rates'):.2f}"
        lines.append(f"| {name} | {mean:.1f} ± {sd:.1f} | {min(rates):.1f} – {max(rates):.1f} | {ratio} | "
                     f"{cpu_mean:.1f} | {cpu_ratio} | {statistics.fmean(f['loads']):.2f} | {f['setup-seconds']:.1f} |")
    return "\n".join(lines)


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
    defaults = RunSettings()
    parser.add_argument("--default-model", default=defaults.model, help=f"default: the app's, {defaults.model}")
    parser.add_argument("--default-size", type=int, default=defaults.image_size,
                        help=f"default: the app's, {defaults.image_size}")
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
    parser.add_argument("--compare", nargs="*", default=None, metavar="VARIANT",
                        help="only the interleaved comparison of CPU training options for --default-model "
                             f"at --default-size (no names: all of {', '.join(COMPARE_VARIANTS)})")
    parser.add_argument("--compare-json", type=Path, default=None, help="write the comparison's raw figures here")
    args = parser.parse_args(argv)
    if args.compare is not None:
        variants = args.compare or list(COMPARE_VARIANTS)
        unknown = sorted(set(variants) - set(COMPARE_VARIANTS))
        if unknown:
            parser.error(f"--compare: unknown variants {unknown}; expected some of {', '.join(COMPARE_VARIANTS)}")
        print(f"torch {torch.__version__}, {os.cpu_count()} CPUs visible; {args.default_model} at "
              f"{args.default_size} px, {args.repeats} interleaved windows of {args.min_seconds} s per variant; "
              f"load {_load_average():.2f}", flush=True)
        figures = compare(variants, args.default_model, args.default_size, args.repeats, args.min_seconds)
        print(compare_table(figures))
        if args.compare_json:
            args.compare_json.write_text(json.dumps(figures, indent=1) + "\n")
        return 0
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

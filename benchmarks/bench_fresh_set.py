"""The grids' models scored on a fresh synthetic set, many times the size of a run's 88 test images.

For the central runs and every federated cell of one or more experiment folders it scores each
``model.pt`` twice: on the held-out test split of its own run (recomputed image by image; it must
equal the run's own final accuracy, which the script checks) and on every image of a fresh synthetic
set that no model trained on (``mtf-grasp synth --out DIR --seed S`` with S other than the built-in
set's 0: the same generator, new objects and poses). It prints

* the upper bound: per central run its two figures beside the best cell's of its seed, the cells that
  beat it, and for each such cell the paired count on the shared test split (images only the cell
  gets right, images only the central model gets right);
* vanilla FedNova against FedAvg: per β and seed the difference on the test split and on the fresh
  set, for the FedNova cells of every folder against the FedAvg cell of the same β and seed;
* per folder the grid's tables on both sets: each setting's mean over seeds per strategy, and the
  multi-tier minus vanilla gains paired by seed;

and, with ``--csv``, every model's two figures.

Usage::

    mtf-grasp synth --out /tmp/synth-fresh-s7 --seed 7 --num-images 1000
    python benchmarks/bench_fresh_set.py --central outputs/central-std100-s0 outputs/central-std100-s1 \\
        outputs/central-std100-s2 --cells outputs/exp-std outputs/exp-std-k1.5 --fresh /tmp/synth-fresh-s7

A model's run config (seed, split, image size, ...) is read from its folder: ``history.json`` of
``train-central``, ``results.json`` of a federated run.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import re
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout, uninstalled

from mtf_grasp_app.data.dataset import GraspDataset  # noqa: E402
from mtf_grasp_app.data.loading import load_data  # noqa: E402
from mtf_grasp_app.grasp.checkpoint import MODEL_FILE, load_model  # noqa: E402
from mtf_grasp_app.grasp.training import top_grasp_succeeds  # noqa: E402
from mtf_grasp_app.settings import recorded_settings  # noqa: E402

#: The run-config keys that decide which images a run trained and was tested on, and how they were prepared.
DATA_KEYS = ("dataset", "data-dir", "categories", "synthetic-images", "synthetic-version", "split",
             "test-fraction", "seed", "image-size", "crop-size")


@dataclass
class Scored:
    """One model's per-image successes on its own test split and on the fresh set."""

    name: str
    folder: str  # the experiments folder (or the central run's parent)
    seed: int
    test: np.ndarray
    fresh: np.ndarray


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--central", type=Path, nargs="*", default=[],
                        help="train-central output folders (the upper bound; none: that part is left out)")
    parser.add_argument("--cells", type=Path, nargs="+", required=True, help="experiments folders")
    parser.add_argument("--fresh", type=Path, required=True, help="a synthetic set written with another seed")
    parser.add_argument("--csv", type=Path, help="write every model's figures here")
    return parser.parse_args(argv)


def run_config(folder: Path) -> tuple[dict, float]:
    """The run config and final test accuracy a central run or a federated cell recorded."""
    if (folder / "history.json").is_file():
        history = json.loads((folder / "history.json").read_text())
        return history["config"], float(history["final_accuracy"])
    results = json.loads((folder / "results.json").read_text())
    if results.get("status") != "completed":
        raise ValueError(f"{folder / 'results.json'}: status {results.get('status')!r}, not completed")
    return results["config"], float(results["final"]["accuracy"])


def successes(model: torch.nn.Module, dataset: GraspDataset) -> np.ndarray:
    """The top-1 grasp's verdict on each image (the rectangle metric, as training's evaluation)."""
    verdicts = []
    with torch.no_grad():
        for start in range(0, len(dataset), 64):
            batch = torch.stack([dataset[i][0] for i in range(start, min(start + 64, len(dataset)))])
            for offset, maps in enumerate(model(batch).numpy()):
                verdicts.append(bool(top_grasp_succeeds(maps, dataset.ground_truth(start + offset))))
    return np.array(verdicts, dtype=bool)


def score(folder: Path, fresh: Path, cache: dict) -> Scored:
    """``folder``'s model on its run's test split (checked against the recorded figure) and on ``fresh``.

    ``cache`` keeps each prepared dataset, keyed by its data spec, across the models.
    """
    config, recorded = run_config(folder)
    settings = recorded_settings({key: config[key] for key in DATA_KEYS if key in config})
    model, _ = load_model(folder / MODEL_FILE)
    spec = settings.data
    if spec not in cache:
        cache[spec] = GraspDataset(load_data(spec).test)
    fresh_spec = dataclasses.replace(spec, dataset="synthetic", data_dir=str(fresh), categories="").resolved()
    if fresh_spec not in cache:
        data = load_data(fresh_spec)
        cache[fresh_spec] = (GraspDataset(data.train), GraspDataset(data.test))
    test = successes(model, cache[spec])
    if not math.isclose(test.mean(), recorded, abs_tol=1e-9):
        raise RuntimeError(f"{folder}: recomputed test accuracy {test.mean():.4f} != recorded {recorded:.4f}")
    fresh_verdicts = np.concatenate([successes(model, part) for part in cache[fresh_spec]])
    return Scored(folder.name, folder.parent.name, settings.seed, test, fresh_verdicts)


def paired_standard_error(a: np.ndarray, b: np.ndarray) -> float:
    """Standard error, in points, of the accuracy difference of two models scored on the same images."""
    diff = a.astype(float) - b.astype(float)
    return 100 * float(np.std(diff, ddof=1)) / math.sqrt(len(diff))


def print_upper_bound(central: list[Scored], cells: list[Scored]) -> None:
    print("upper bound\ncentral run | seed | test  fresh | cells | best cell by test: test  fresh | "
          "cells above it: on test  on fresh")
    for bound in sorted(central, key=lambda c: (c.seed, c.name)):
        mine = [c for c in cells if c.seed == bound.seed]
        best = max(mine, key=lambda c: (c.test.mean(), c.fresh.mean()))
        above_test = [c for c in mine if c.test.mean() > bound.test.mean()]
        above_fresh = [c for c in mine if c.fresh.mean() > bound.fresh.mean()]
        print(f"{bound.name} | {bound.seed:4d} | {bound.test.mean():5.1%} {bound.fresh.mean():6.1%} | {len(mine):5d} | "
              f"{best.test.mean():24.1%} {best.fresh.mean():6.1%} | {len(above_test):22d} {len(above_fresh):9d}")
        for cell in sorted(above_test + [c for c in above_fresh if c not in above_test], key=lambda c: c.name):
            only_cell = int(np.sum(cell.test & ~bound.test))
            only_central = int(np.sum(bound.test & ~cell.test))
            print(f"       {cell.folder}/{cell.name}: test {cell.test.mean():.1%} (only it {only_cell}, only central "
                  f"{only_central} of {len(cell.test)}), fresh {cell.fresh.mean():.1%} vs {bound.fresh.mean():.1%} "
                  f"(difference {100 * (cell.fresh.mean() - bound.fresh.mean()):+.1f} ± "
                  f"{paired_standard_error(cell.fresh, bound.fresh):.1f})")
    best_fresh = max(cells, key=lambda c: c.fresh.mean())
    print(f"best cell on the fresh set: {best_fresh.folder}/{best_fresh.name} {best_fresh.fresh.mean():.1%}")


#: A cell of the quantity, class or IID grid, e.g. ``quantity-b0.7-fednova-s1`` or ``class-a0.25-mtf-avg-s0``.
GRID_CELL = re.compile(r"(?P<setting>quantity-b[0-9.]+|class-a[0-9.]+|iid)"
                       r"-(?P<strategy>fedavg|fednova|mtf-avg|mtf-nova)-s(?P<seed>\d+)$")
STRATEGIES = ("fedavg", "fednova", "mtf-avg", "mtf-nova")
PAIRS = (("mtf-avg", "fedavg"), ("mtf-nova", "fednova"))


def print_fednova_gaps(cells: list[Scored]) -> None:
    fedavg, fednova = {}, []
    for cell in cells:
        match = GRID_CELL.match(cell.name)
        if not match or not match["setting"].startswith("quantity-b"):
            continue
        beta = match["setting"].removeprefix("quantity-b")
        if match["strategy"] == "fedavg":
            fedavg[beta, cell.seed] = cell
        elif match["strategy"] == "fednova":
            fednova.append((beta, cell))
    print("\nvanilla FedNova - FedAvg, points (same beta and seed; ± the paired standard error of the difference "
          "over the images)\nfolder | beta seed | test: FedAvg FedNova  diff | fresh: FedAvg FedNova  diff")
    within: dict[str, list[int]] = {}
    for beta, nova in sorted(fednova, key=lambda pair: (pair[1].folder, pair[0], pair[1].seed)):
        avg = fedavg.get((beta, nova.seed))
        if avg is None:
            continue
        test_gap, fresh_gap = 100 * (nova.test.mean() - avg.test.mean()), 100 * (nova.fresh.mean() - avg.fresh.mean())
        test_se, fresh_se = paired_standard_error(nova.test, avg.test), paired_standard_error(nova.fresh, avg.fresh)
        counts = within.setdefault(nova.folder, [0, 0, 0])
        counts[0] += test_gap >= -10
        counts[1] += fresh_gap >= -10
        counts[2] += 1
        print(f"{nova.folder} | {beta:>4s} {nova.seed:4d} | {avg.test.mean():12.1%} {nova.test.mean():7.1%} "
              f"{test_gap:+5.1f} ± {test_se:3.1f} | {avg.fresh.mean():13.1%} {nova.fresh.mean():7.1%} "
              f"{fresh_gap:+5.1f} ± {fresh_se:3.1f}")
    for folder, (on_test, on_fresh, total) in within.items():
        print(f"{folder}: within 10 points of FedAvg in {on_test} of {total} cells on the test splits, "
              f"{on_fresh} of {total} on the fresh set")


def print_tables(cells: list[Scored]) -> None:
    """Per folder, setting and strategy the mean over seeds on both sets; the paired multi-tier gains."""
    grid: dict[tuple[str, str, str], dict[int, Scored]] = {}
    for cell in cells:
        match = GRID_CELL.match(cell.name)
        if match:
            grid.setdefault((cell.folder, match["setting"], match["strategy"]), {})[cell.seed] = cell
    folders = sorted({folder for folder, _, _ in grid})
    for folder in folders:
        settings = sorted({s for f, s, _ in grid if f == folder}, key=lambda s: (s[0], s))
        print(f"\n{folder}: mean over seeds, test split / fresh set (fresh std), %")
        for setting in settings:
            parts = []
            for strategy in STRATEGIES:
                runs = list(grid.get((folder, setting, strategy), {}).values())
                if runs:
                    fresh = [100 * r.fresh.mean() for r in runs]
                    spread = np.std(fresh, ddof=1) if len(fresh) > 1 else 0.0
                    parts.append(f"{strategy} {np.mean([100 * r.test.mean() for r in runs]):.1f} / "
                                 f"{np.mean(fresh):.1f} ({spread:.1f}, n={len(runs)})")
            print(f"  {setting:14s} " + " | ".join(parts))
        print(f"{folder}: multi-tier minus vanilla, paired by seed, points: test mean / fresh mean (fresh per seed)")
        for setting in settings:
            for tiered, vanilla in PAIRS:
                a, b = grid.get((folder, setting, tiered), {}), grid.get((folder, setting, vanilla), {})
                seeds = sorted(set(a) & set(b))
                if not seeds:
                    continue
                test = [100 * (a[s].test.mean() - b[s].test.mean()) for s in seeds]
                fresh = [100 * (a[s].fresh.mean() - b[s].fresh.mean()) for s in seeds]
                print(f"  {setting:14s} {tiered} - {vanilla}: {np.mean(test):+.1f} / {np.mean(fresh):+.1f} "
                      f"({' '.join(f'{g:+.1f}' for g in fresh)}; {sum(g > 0 for g in fresh)} of {len(seeds)} positive)")


def write_csv(path: Path, models: list[Scored]) -> None:
    with path.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["folder", "cell", "seed", "test-accuracy", "test-images", "fresh-accuracy", "fresh-images"])
        for m in models:
            writer.writerow([m.folder, m.name, m.seed, f"{m.test.mean():.6f}", len(m.test), f"{m.fresh.mean():.6f}",
                             len(m.fresh)])


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(1)
    cache: dict = {}
    central = [score(folder, args.fresh, cache) for folder in args.central]
    cells = [score(folder.parent, args.fresh, cache)
             for root in args.cells for folder in sorted(root.glob(f"*/{MODEL_FILE}"))]
    if not cells:
        raise SystemExit(f"no {MODEL_FILE} under {', '.join(map(str, args.cells))}")
    print(f"fresh set {args.fresh}: {len(cells[0].fresh)} images; "
          f"each seed's test split: {len(cells[0].test)} images\n")
    if central:
        print_upper_bound(central, cells)
    print_fednova_gaps(cells)
    print_tables(cells)
    if args.csv:
        write_csv(args.csv, [*central, *cells])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

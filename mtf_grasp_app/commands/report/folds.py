"""The cross-validated real-data table of ``mtf-grasp report``: the ``real-fewshot`` grid's runs.

Every run whose run config sets ``folds`` (K-fold cross-validation, fold ``fold`` held out) is one fold of one
method: a Flower run (its ``strategy``) or an in-process ``alone`` / ``central`` run (results.json's
``method``, :mod:`mtf_grasp_app.commands.real_fewshot`). Per partitioning, start (``scratch``, or
``pretrained`` from run-config ``initial-model``) and method the table shows

* the pooled share ``k/n`` over every fold and seed, with its 95 % Wilson interval: each test image is scored
  once per seed (``alone``: once per robot that holds images, so ``n`` is robots x images);
* the mean over the fold x seed runs' accuracies with its 95 % t interval
  (:func:`~mtf_grasp_app.grasp.stats.mean_interval`);

then the differences tiered minus vanilla (MTF-Grasp-Avg − FedAvg, MTF-Grasp-Nova − FedAvg), paired by fold
and seed (the two runs share the test fold, the robots' shares and the initial weights), as mean ± t interval.
``central`` does not depend on a partitioning: it has one row per start, under "all training images".
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from mtf_grasp_app.commands.report.tables import STRATEGY_NAMES, RunResult, completed, setting_label
from mtf_grasp_app.grasp.stats import mean_interval, wilson_interval

__all__ = ["FOLD_METHODS", "FOLD_GAIN_PAIRS", "FoldRun", "fold_runs", "is_fold_run", "table_real_fewshot",
           "table_fold_gains"]

#: Methods of the table, in its order, with their names.
FOLD_METHODS = {"alone": "each robot alone", **{k: STRATEGY_NAMES[k] for k in ("fedavg", "mtf-avg", "mtf-nova")},
                "central": "central (all training images)"}
#: (tiered, vanilla) pairs of the differences table.
FOLD_GAIN_PAIRS = (("mtf-avg", "fedavg"), ("mtf-nova", "fedavg"))
#: The partitioning column of ``central``, which shares no images out.
ALL_IMAGES = "all training images"


@dataclass(frozen=True)
class FoldRun:
    """One completed fold of one method: what the table counts."""

    method: str
    partitioning: str  # "β=0.5", "α=0.5", or ALL_IMAGES for central
    start: str  # "scratch" or "pretrained"
    fold: int
    seed: int
    successes: int
    trials: int
    optimizer: str = "adam"

    @property
    def accuracy(self) -> float:
        """``successes / trials``."""
        return self.successes / self.trials


def is_fold_run(run: RunResult) -> bool:
    """Whether ``run`` is one fold of a cross-validation (run-config ``folds`` >= 2)."""
    return run.settings.folds >= 2


def _fold_run(run: RunResult) -> FoldRun | None:
    """The fold run of ``run``'s results.json, or None where it records no test-image count."""
    data = json.loads(Path(run.path).read_text())
    final = data.get("final") or {}
    method = str(data.get("method") or run.strategy)
    trials = final.get("trials", run.test_images)
    if not isinstance(trials, int) or trials < 1:
        return None
    successes = final.get("successes")
    if not isinstance(successes, int):
        successes = round(run.final_accuracy * trials)  # a Flower run's accuracy is successes / test images
    partitioning = ALL_IMAGES if method == "central" else setting_label(run.setting)
    start = "pretrained" if run.settings.initial_model else "scratch"
    return FoldRun(method, partitioning, start, run.settings.fold, run.seed, int(successes), int(trials),
                   run.settings.optimizer)


def fold_runs(runs: Sequence[RunResult]) -> list[FoldRun]:
    """The completed fold runs among ``runs`` that recorded how many test images they were scored on."""
    rows = [_fold_run(r) for r in completed(runs) if is_fold_run(r)]
    return [r for r in rows if r is not None]


def _groups(rows: Sequence[FoldRun]) -> list[tuple[str, str, str]]:
    """(partitioning, start, method) present, partitionings first, central last, methods in table order."""
    keys = {(r.partitioning, r.start, r.method) for r in rows}
    order = list(FOLD_METHODS)
    return sorted(keys, key=lambda k: (k[0] == ALL_IMAGES, k[0], k[1] != "scratch",
                                       order.index(k[2]) if k[2] in order else len(order), k[2]))


def _pooled(rows: Sequence[FoldRun]) -> str:
    """``"55.1 (27/49; 41.3–68.1)"``: the pooled share in percent and its 95 % Wilson interval."""
    successes, trials = sum(r.successes for r in rows), sum(r.trials for r in rows)
    low, high = wilson_interval(successes, trials)
    return f"{100 * successes / trials:.1f} ({successes}/{trials}; {100 * low:.1f}–{100 * high:.1f})"


def _mean(values: Sequence[float], signed: bool = False) -> str:
    """``"55.0 ± 12.1 (n=5)"`` points: mean ± 95 % t half-width (one value: no interval)."""
    mean, half, n = mean_interval(values)
    if n == 0:
        return "—"
    text = f"{100 * mean:+.1f}" if signed else f"{100 * mean:.1f}"
    return f"{text} ± {100 * half:.1f} (n={n})" if n > 1 else f"{text} (n=1)"


def table_real_fewshot(runs: Sequence[RunResult]) -> str | None:
    """Per partitioning, start and method: pooled ``k/n`` (95 % Wilson) and the mean over folds x seeds (95 % t)."""
    rows = fold_runs(runs)
    if not rows:
        return None
    header = ["partitioning", "start", "method", "optimiser", "folds×seeds", "pooled % (k/n; 95% Wilson)",
              "mean over folds % ± 95% t"]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    for partitioning, start, method in _groups(rows):
        group = [r for r in rows if (r.partitioning, r.start, r.method) == (partitioning, start, method)]
        runs_label = f"{len({r.fold for r in group})}×{len({r.seed for r in group})}"
        optimizers = "/".join(sorted({r.optimizer for r in group}))
        lines.append(f"| {partitioning} | {start} | {FOLD_METHODS.get(method, method)} | {optimizers} | {runs_label} | "
                     f"{_pooled(group)} | {_mean([r.accuracy for r in group])} |")
    return "\n".join(lines)


def paired_fold_gains(rows: Sequence[FoldRun], tiered: str, vanilla: str, partitioning: str,
                      start: str) -> list[float]:
    """``accuracy(tiered) - accuracy(vanilla)`` for every (fold, seed) both completed."""
    by_key = {method: {(r.fold, r.seed): r.accuracy for r in rows
                       if (r.method, r.partitioning, r.start) == (method, partitioning, start)}
              for method in (tiered, vanilla)}
    keys = sorted(set(by_key[tiered]) & set(by_key[vanilla]))
    return [by_key[tiered][k] - by_key[vanilla][k] for k in keys]


def table_fold_gains(runs: Sequence[RunResult]) -> str | None:
    """Tiered minus vanilla in accuracy points, paired by fold and seed: mean ± 95 % t interval."""
    rows = fold_runs(runs)
    settings = sorted({(r.partitioning, r.start) for r in rows if r.partitioning != ALL_IMAGES},
                      key=lambda k: (k[0], k[1] != "scratch"))
    lines = []
    for tiered, vanilla in FOLD_GAIN_PAIRS:
        for partitioning, start in settings:
            gains = paired_fold_gains(rows, tiered, vanilla, partitioning, start)
            if gains:
                lines.append(f"| {STRATEGY_NAMES[tiered]} − {STRATEGY_NAMES[vanilla]} | {partitioning} | {start} | "
                             f"{_mean(gains, signed=True)} |")
    if not lines:
        return None
    return "\n".join(["| difference | partitioning | start | points, mean ± 95% t over (fold, seed) pairs |",
                      "|---|---|---|---|", *lines])

"""The figures of ``mtf-grasp report``: accuracy per round, bytes per round, and the robots' shares.

The partition bars load each run's dataset with :func:`~mtf_grasp_app.data.loading.load_data` and
split it with :func:`~mtf_grasp_app.data.partitioning.shares`, the very calls a run's robots make,
so the bars show the data the robots trained on.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING

from flwr.common import log

from mtf_grasp_app.commands.report.tables import (
    DEFAULT_SETTINGS,
    STRATEGY_COLOURS,
    STRATEGY_NAMES,
    STRATEGY_ORDER,
    RunResult,
    mean_std,
    setting_label,
    to_float,
)
from mtf_grasp_app.data.loading import load_data
from mtf_grasp_app.data.partitioning import shares

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = ["PAPER_SPLITS", "plot_accuracy", "plot_bytes", "plot_partitions"]

#: Every data split of the paper's grids (partitioning, skew), for ``--all-partitions``.
PAPER_SPLITS: tuple[tuple[str, float | None], ...] = (
    ("quantity", 0.5), ("quantity", 0.6), ("quantity", 0.7), ("quantity", 0.8),
    ("iid", None), ("class", 0.5), ("class", 0.25), ("class", 0.1), ("class", 0.0),
)

_DPI = 110


def _pyplot() -> ModuleType:
    """Pyplot on the file-only Agg backend (imported here: only plotting needs matplotlib)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Figure, path: Path) -> Path:
    """Write ``fig`` to ``path`` and free it (pyplot keeps every open figure otherwise)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=_DPI)
    _pyplot().close(fig)
    return path


# ------------------------------------------------------------------------------------ accuracy

def _curves(runs: Sequence[RunResult]) -> tuple[list[int], list[float], list[float]]:
    """Mean and std accuracy per round over ``runs`` (round 0 = initial model when recorded)."""
    by_round: dict[int, list[float]] = defaultdict(list)
    for r in runs:
        if r.initial_accuracy is not None:
            by_round[0].append(r.initial_accuracy)
        for x in r.rounds:
            by_round[int(x["round"])].append(to_float(x.get("accuracy")))
    rounds = sorted(by_round)
    stats = [mean_std(by_round[k]) for k in rounds]
    return rounds, [100 * m for m, _, _ in stats], [100 * s for _, s, _ in stats]


def _by_strategy(run: RunResult) -> str:
    return run.strategy


def plot_accuracy(runs: Sequence[RunResult], settings: Sequence[tuple[object, ...]], path: Path, title: str,
                  group_key: Callable[[RunResult], str] = _by_strategy) -> Path | None:
    """Accuracy per round, one panel per setting, one line per group (mean ± std band).

    ``group_key`` names a run's line (default: its strategy); runs with the same name are averaged.
    """
    plt = _pyplot()
    settings = [s for s in settings if any(r.setting == s for r in runs)]
    if not settings:
        return None
    fig, axes = plt.subplots(1, len(settings), figsize=(3.6 * len(settings), 3.2), sharey=True, squeeze=False)
    for ax, setting in zip(axes[0], settings, strict=True):
        chosen = [r for r in runs if r.setting == setting]
        keys = sorted({group_key(r) for r in chosen}, key=str)
        for key in keys:
            group = [r for r in chosen if group_key(r) == key]
            rounds, mean, std = _curves(group)
            label = STRATEGY_NAMES.get(str(key), str(key)) + f" (n={len({r.seed for r in group})})"
            # one colour per algorithm in every panel (a panel may lack an algorithm)
            colour = STRATEGY_COLOURS.get(str(key), f"C{keys.index(key) % 10}")
            ax.plot(rounds, mean, marker="o", markersize=3, label=label, color=colour)
            ax.fill_between(rounds, [m - s for m, s in zip(mean, std, strict=True)],
                            [m + s for m, s in zip(mean, std, strict=True)], alpha=0.15, color=colour)
        ax.set_title(setting_label(setting))
        ax.set_xlabel("global round")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("grasp accuracy on the test set (%)")
    handles: dict[str, object] = {}
    for ax in axes[0]:
        for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
            handles.setdefault(label.split(" (n=")[0], handle)
    axes[0][-1].legend(list(handles.values()), list(handles), fontsize=7, loc="lower right")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


# --------------------------------------------------------------------------------------- bytes

def plot_bytes(runs: Sequence[RunResult], path: Path) -> Path | None:
    """Mean logical and physical bytes per round per algorithm (all settings pooled)."""
    plt = _pyplot()
    strategies = [s for s in STRATEGY_ORDER if any(r.strategy == s and r.rounds for r in runs)]
    if not strategies:
        return None
    logical, physical = [], []
    for s in strategies:
        rows = [x for r in runs if r.strategy == s for x in r.rounds]
        logical.append(mean_std([to_float((x.get("bytes") or {}).get("logical")) for x in rows])[0] / 2**20)
        physical.append(mean_std([to_float((x.get("bytes") or {}).get("physical")) for x in rows])[0] / 2**20)
    fig, ax = plt.subplots(figsize=(6, 3.2))
    xs = range(len(strategies))
    ax.bar([x - 0.2 for x in xs], logical, width=0.4, label="logical (model payloads)")
    ax.bar([x + 0.2 for x in xs], physical, width=0.4, label="physical (every hop)")
    ax.set_xticks(list(xs), [STRATEGY_NAMES[s] for s in strategies])
    ax.set_ylabel("MiB per global round")
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    ax.set_title("Communication per round (mean over rounds and runs)", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


# ---------------------------------------------------------------------------------- partitions

@dataclass(frozen=True)
class _PartitionPanel:
    """One panel of the partition figure: a title and the samples of each robot per class."""

    title: str
    classes: tuple[str, ...]
    class_counts: list[tuple[int, ...]]  # class_counts[robot][class]


def _as_split(run: RunResult, partitioning: str, skew: float | None) -> RunResult:
    """``run`` with its partitioning replaced and the default j (everything else, e.g. the dataset, kept)."""
    changes: dict[str, object] = {"partitioning": partitioning, "num_top": DEFAULT_SETTINGS.num_top}
    if partitioning == "quantity":
        changes["beta"] = skew
    elif partitioning == "class":
        changes["alpha"] = skew
    return dataclasses.replace(run, settings=dataclasses.replace(run.settings, **changes), rounds=[],
                               initial_accuracy=None, per_robot={}, wall_seconds=None)


def _partition_key(run: RunResult) -> tuple[str, float | None, int | None]:
    """(partitioning, skew, j): j only for quantity skew, the one partitioning it changes."""
    return (*run.setting, run.num_top if run.setting[0] == "quantity" else None)


def _sort_key(key: tuple[str, float | None, int | None]) -> tuple[int, float, int]:
    """Quantity skew (beta ascending), IID, then class non-IID (alpha descending)."""
    family = {"quantity": 0, "iid": 1, "class": 2}
    part, skew, num_top = key
    return family.get(part, 3), -(skew or 0.0) if part == "class" else (skew or 0.0), num_top or 0


def _choose_partition_runs(runs: Sequence[RunResult], all_splits: bool) -> list[RunResult]:
    """One run per distinct partition, at the lowest seed found, in the figure's order.

    ``all_splits``: every split of :data:`PAPER_SPLITS` too, on the lowest-seed run's dataset.
    """
    ordered = sorted(runs, key=lambda r: r.seed)
    if all_splits and ordered:
        ordered = [_as_split(ordered[0], part, skew) for part, skew in PAPER_SPLITS] + ordered
    chosen: dict[tuple[str, float | None, int | None], RunResult] = {}
    for run in ordered:
        chosen.setdefault(_partition_key(run), run)
    return [chosen[key] for key in sorted(chosen, key=_sort_key)]


def _partition_panel(run: RunResult) -> _PartitionPanel | None:
    """The robots' shares of ``run``'s training set, split as its robots split it (None: data not loadable)."""
    # the ranking lists every robot; a run without one ran with at least min-robots robots
    num_robots = len(run.tiers) or run.settings.min_robots
    try:
        data = load_data(run.settings.data)
        robot_shares = shares(data, run.settings.partition, num_robots)
    except (OSError, ValueError) as err:
        log(logging.WARNING, "report: partition of %s not drawn (%s)", run.name, err)
        return None
    part, skew, num_top = _partition_key(run)
    title = setting_label((part, skew)) + ("" if num_top in (None, DEFAULT_SETTINGS.num_top) else f", j={num_top}")
    return _PartitionPanel(title, tuple(data.classes), [share.class_counts for share in robot_shares])


def _draw_partitions(panels: Sequence[_PartitionPanel], path: Path) -> Path:
    """Stacked bars of samples per robot and class, up to four panels a row, one legend below."""
    plt = _pyplot()
    columns = min(4, len(panels))
    rows_n = math.ceil(len(panels) / columns)
    fig, axes = plt.subplots(rows_n, columns, figsize=(max(3.4 * columns, 8.0), 2.9 * rows_n + 0.6), squeeze=False)
    for ax in axes.flat[len(panels):]:
        ax.axis("off")
    for ax, panel in zip(axes.flat, panels, strict=False):
        bottoms = [0] * len(panel.class_counts)
        for c, name in enumerate(panel.classes):
            heights = [robot[c] for robot in panel.class_counts]
            ax.bar([f"R{i + 1}" for i in range(len(heights))], heights, bottom=bottoms, label=name)
            bottoms = [b + h for b, h in zip(bottoms, heights, strict=True)]
        ax.set_title(panel.title, fontsize=9)
        ax.tick_params(labelsize=7)
    axes.flat[0].set_ylabel("training samples")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=min(4 if columns < 3 else 7, len(labels)), fontsize=7)
    fig.suptitle("Training samples per robot and class", fontsize=10)
    fig.tight_layout(rect=(0, 0.12 if columns < 3 else 0.08, 1, 0.95))
    return _save(fig, path)


def plot_partitions(runs: Sequence[RunResult], path: Path, all_splits: bool = False) -> Path | None:
    """Robot x class counts (stacked bars) of every partitioning used, at the lowest seed found.

    ``all_splits``: of every split in :data:`PAPER_SPLITS` too, on the lowest-seed run's dataset.
    Returns None when no partition could be drawn.
    """
    panels = [panel for run in _choose_partition_runs(runs, all_splits)
              if (panel := _partition_panel(run)) is not None]
    return _draw_partitions(panels, path) if panels else None

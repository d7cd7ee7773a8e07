"""``mtf-grasp report DIR``: the paper's tables, a CSV of every cell and plots, from run results.

Reads every ``results.json`` under ``DIR`` (as written by ``mtf-grasp experiments``: one folder
per cell; any folder of runs works) and writes into ``--out`` (default ``DIR/report``):

* ``report.md`` — Table II (quantity skew beta x algorithm), Table III (accuracy of the
  low-level robots' own local models at beta = 0.5 / 0.8), Table IV (IID and class non-IID
  alpha), the top-j / lambda sweep; every entry is the final global accuracy (Table III: the
  robot's last local model) in percent, ``mean ± std`` over seeds (sample standard deviation,
  ddof = 1; a single seed shows its value and ``n=1``). The paper's figures sit beside them
  where the project has them (:data:`PAPER_NUMBERS`); where not, the table says so;
* ``cells.csv`` — one row per run;
* ``accuracy-quantity.png``, ``accuracy-class.png``, ``accuracy-topj.png`` (accuracy per round,
  mean over seeds, one line per algorithm), ``partitions.png`` (robot x class counts of every
  partitioning found, stacked bars), ``bytes.png`` (bytes per round per algorithm).

Only runs whose status is ``completed`` enter the tables and plots; the CSV lists them all.
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import math
from collections import defaultdict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from flwr.common import log

__all__ = ["PAPER_NUMBERS", "PAPER_SOURCE_NOTE", "RunResult", "load_results", "mean_std", "format_mean_std",
           "table_quantity", "table_robots", "table_class", "table_topj", "GAIN_PAIRS", "rounds_mean",
           "paired_gains", "table_gains", "write_csv", "write_report",
           "configure_parser", "run"]

#: The paper's own figures (accuracy in %), by table and cell. Only numbers read from the paper
#: belong here; a missing entry is shown as "not available". Keys: ("II", dataset, strategy,
#: beta), ("III", dataset, strategy, beta, robot), ("IV", dataset, strategy, setting).
PAPER_NUMBERS: dict[tuple[object, ...], float] = {}
#: Why the table holds no paper numbers.
PAPER_SOURCE_NOTE = (
    "The paper's per-cell figures are not available to this project: the copies of the paper "
    "(arXiv 2507.10158) reachable from here gave its abstract only, which states that MTF-Grasp "
    "outperforms conventional FL \"by up to 8%\" on the quantity-skewed Cornell and Jacquard datasets. "
    "No number of the paper's tables is reproduced here; add them to `PAPER_NUMBERS` in "
    "`mtf_grasp_app/commands/report/__init__.py` from the paper itself."
)

STRATEGY_NAMES = {"fedavg": "FedAvg", "fednova": "FedNova", "mtf-avg": "MTF-Grasp-Avg", "mtf-nova": "MTF-Grasp-Nova"}
STRATEGY_ORDER = ("fedavg", "fednova", "mtf-avg", "mtf-nova")
STRATEGY_COLOURS = {"fedavg": "C0", "fednova": "C1", "mtf-avg": "C2", "mtf-nova": "C3"}


@dataclass(frozen=True)
class RunResult:
    """One run's figures, from its ``results.json`` (and the runner's ``cell.json``)."""

    name: str
    path: Path
    config: dict[str, Any]
    status: str
    final_accuracy: float
    final_loss: float
    rounds: list[dict[str, Any]]
    initial_accuracy: float | None
    per_robot: dict[str, float | None]
    tiers: dict[str, str]
    wall_seconds: float | None

    @property
    def strategy(self) -> str:
        return str(self.config.get("strategy"))

    @property
    def seed(self) -> int:
        return int(self.config.get("seed", 0))

    @property
    def setting(self) -> tuple[object, ...]:
        """(partitioning, skew) — skew is beta, alpha or None for IID."""
        part = str(self.config.get("partitioning"))
        skew = {"quantity": self.config.get("beta"), "class": self.config.get("alpha")}.get(part)
        return part, None if skew is None else float(skew)

    @property
    def num_top(self) -> int:
        return int(self.config.get("num-top", 2))

    @property
    def lambdas(self) -> tuple[float, float]:
        return float(self.config.get("lambda-dds", 0.5)), float(self.config.get("lambda-dqs", 0.5))

    @property
    def is_default_topology(self) -> bool:
        """j = 2 and lambda 0.5 / 0.5, the paper's fixed choice."""
        return self.num_top == 2 and self.lambdas == (0.5, 0.5)


def _float(value: object) -> float:
    try:
        return float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return float("nan")


def load_results(root: Path) -> list[RunResult]:
    """Every ``results.json`` under ``root`` (sorted by folder name).

    Raises
    ------
    FileNotFoundError
        ``root`` does not exist or holds no ``results.json``.
    ValueError
        A ``results.json`` is not valid JSON or lacks ``config`` (naming the file).
    """
    root = Path(root).expanduser()
    if not root.is_dir():
        raise FileNotFoundError(f"report: no folder {root}")
    paths = sorted(p for p in root.rglob("results.json") if "flower" not in p.relative_to(root).parts[:-1])
    if not paths:
        raise FileNotFoundError(f"report: no results.json under {root}")
    runs = []
    for path in paths:
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"{path}: not valid JSON ({err})") from err
        if not isinstance(data.get("config"), dict):
            raise ValueError(f"{path}: no 'config' object; not a results.json of mtf-grasp")
        final = data.get("final") or {}
        cell_json = path.parent / "cell.json"
        wall = None
        if cell_json.is_file():
            try:
                wall = _float(json.loads(cell_json.read_text()).get("seconds"))
            except json.JSONDecodeError:
                wall = None
        tiers = {str(row.get("partition-id")): str(row.get("tier")) for row in data.get("ranking") or []}
        runs.append(RunResult(
            name=path.parent.name,
            path=path,
            config=data["config"],
            status=str(data.get("status")),
            final_accuracy=_float(final.get("accuracy")),
            final_loss=_float(final.get("loss")),
            rounds=list(data.get("rounds") or []),
            initial_accuracy=_float((data.get("initial") or {}).get("accuracy")) if data.get("initial") else None,
            per_robot={str(k): (None if v is None else float(v))
                       for k, v in (final.get("per-robot-accuracy") or {}).items()},
            tiers=tiers,
            wall_seconds=wall,
        ))
    return runs


def mean_std(values: Sequence[float]) -> tuple[float, float, int]:
    """Mean, sample standard deviation (ddof = 1; 0 for one value) and count of the finite values."""
    finite = [float(v) for v in values if v is not None and math.isfinite(v)]
    n = len(finite)
    if n == 0:
        return float("nan"), float("nan"), 0
    mean = sum(finite) / n
    std = math.sqrt(sum((v - mean) ** 2 for v in finite) / (n - 1)) if n > 1 else 0.0
    return mean, std, n


def format_mean_std(values: Sequence[float]) -> str:
    """Accuracy fractions as ``"85.0 ± 7.1"`` percent (``"85.0 (n=1)"`` for one, ``"—"`` for none)."""
    mean, std, n = mean_std(values)
    if n == 0:
        return "—"
    if n == 1:
        return f"{100 * mean:.1f} (n=1)"
    return f"{100 * mean:.1f} ± {100 * std:.1f}"


def _paper(key: tuple[object, ...]) -> str:
    value = PAPER_NUMBERS.get(key)
    return "n/a" if value is None else f"{value:.1f}"


def _completed(runs: Iterable[RunResult]) -> list[RunResult]:
    return [r for r in runs if r.status == "completed"]


def _markdown(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def _select(runs: Iterable[RunResult], strategy: str, setting: tuple[object, ...], default_topology: bool = True
            ) -> list[RunResult]:
    return [r for r in runs if r.strategy == strategy and r.setting == setting
            and (r.is_default_topology or not default_topology)]


def table_quantity(runs: Sequence[RunResult], dataset: str = "synthetic") -> str | None:
    """Table II: final global accuracy per algorithm (rows) and beta (columns), ours beside the paper's."""
    runs = [r for r in _completed(runs) if r.setting[0] == "quantity" and r.is_default_topology]
    if not runs:
        return None
    betas = sorted({r.setting[1] for r in runs})
    strategies = [s for s in STRATEGY_ORDER if any(r.strategy == s for r in runs)]
    header = ["Algorithm"] + [h for b in betas for h in (f"β={b:g} (ours)", f"β={b:g} (paper)")]
    rows = []
    for s in strategies:
        row = [STRATEGY_NAMES[s]]
        for b in betas:
            row.append(format_mean_std([r.final_accuracy for r in _select(runs, s, ("quantity", b))]))
            row.append(_paper(("II", dataset, s, b)))
        rows.append(row)
    return _markdown(header, rows)


def _low_level_robots(runs: Sequence[RunResult], beta: float) -> list[str]:
    """Robots (partition ids) that are low-level at ``beta``: from the MTF runs' tiers, else
    partition ids >= j (quantity skew gives R1..Rj the beta share)."""
    low: set[str] = set()
    for r in runs:
        if r.setting == ("quantity", beta) and r.strategy.startswith("mtf-"):
            low |= {k for k, t in r.tiers.items() if t == "low"}
    if not low:
        for r in runs:
            if r.setting == ("quantity", beta):
                low |= {k for k in r.per_robot if k.isdigit() and int(k) >= r.num_top}
    return sorted(low, key=lambda k: (not k.isdigit(), int(k) if k.isdigit() else 0, k))


def table_robots(runs: Sequence[RunResult], dataset: str = "synthetic", betas: Sequence[float] = (0.5, 0.8),
                 strategies: Sequence[str] = ("fedavg", "mtf-avg")) -> str | None:
    """Table III: each low-level robot's own last local model's accuracy, per beta and algorithm."""
    runs = [r for r in _completed(runs) if r.setting[0] == "quantity" and r.is_default_topology
            and r.strategy in strategies and r.setting[1] in betas]
    if not runs:
        return None
    present = [b for b in betas if any(r.setting[1] == b for r in runs)]
    header = ["Robot"] + [h for b in present for s in strategies
                          for h in (f"β={b:g} {STRATEGY_NAMES[s]} (ours)", f"β={b:g} {STRATEGY_NAMES[s]} (paper)")]
    robots = sorted({k for b in present for k in _low_level_robots(runs, b)}, key=lambda k: int(k) if k.isdigit() else 0)
    rows = []
    for robot in robots:
        row = [f"R{int(robot) + 1}" if robot.isdigit() else robot]
        for b in present:
            low = set(_low_level_robots(runs, b))
            for s in strategies:
                values = [r.per_robot.get(robot) for r in _select(runs, s, ("quantity", b))] if robot in low else []
                row.append(format_mean_std([v for v in values if v is not None]))
                row.append(_paper(("III", dataset, s, b, robot)))
        rows.append(row)
    return _markdown(header, rows)


def _setting_label(setting: tuple[object, ...]) -> str:
    part, skew = setting
    if part == "iid":
        return "IID"
    return f"α={skew:g}" if part == "class" else f"β={skew:g}"


def table_class(runs: Sequence[RunResult], dataset: str = "synthetic") -> str | None:
    """Table IV: final global accuracy for IID and each alpha (rows) per algorithm (columns)."""
    runs = [r for r in _completed(runs) if r.setting[0] in ("iid", "class") and r.is_default_topology]
    if not runs:
        return None
    settings = sorted({r.setting for r in runs}, key=lambda s: (s[0] != "iid", -(s[1] or 0.0)))
    strategies = [s for s in STRATEGY_ORDER if any(r.strategy == s for r in runs)]
    header = ["Distribution"] + [h for s in strategies for h in (f"{STRATEGY_NAMES[s]} (ours)",
                                                                 f"{STRATEGY_NAMES[s]} (paper)")]
    rows = []
    for setting in settings:
        row = [_setting_label(setting)]
        for s in strategies:
            row.append(format_mean_std([r.final_accuracy for r in _select(runs, s, setting)]))
            row.append(_paper(("IV", dataset, s, _setting_label(setting))))
        rows.append(row)
    return _markdown(header, rows)


def table_topj(runs: Sequence[RunResult]) -> str | None:
    """The j x (lambda_DDS, lambda_DQS) sweep of MTF-Grasp-Avg (final accuracy), per quantity skew."""
    runs = [r for r in _completed(runs) if r.strategy == "mtf-avg" and r.setting[0] == "quantity"]
    swept = {r.setting for r in runs if not r.is_default_topology}
    if not swept:
        return None
    parts = []
    for setting in sorted(swept):
        chosen = [r for r in runs if r.setting == setting]
        lambdas = sorted({r.lambdas for r in chosen}, reverse=True)
        header = [f"{_setting_label(setting)}: j"] + [f"λ_DDS={a:g}, λ_DQS={b:g}" for a, b in lambdas]
        rows = []
        for j in sorted({r.num_top for r in chosen}):
            rows.append([str(j)] + [format_mean_std([r.final_accuracy for r in chosen
                                                     if r.num_top == j and r.lambdas == lam]) for lam in lambdas])
        parts.append(_markdown(header, rows))
    return "\n\n".join(parts)


CSV_FIELDS = ("cell", "status", "strategy", "partitioning", "beta", "alpha", "num-top", "lambda-dds", "lambda-dqs",
              "seed", "num-server-rounds", "top-epochs", "low-epochs", "local-epochs", "image-size",
              "initial-accuracy", "final-accuracy", "final-loss", "best-accuracy", "rounds",
              "logical-bytes-per-round", "physical-bytes-per-round", "seconds-per-round", "wall-seconds",
              "per-robot-accuracy", "tiers")


def _row(r: RunResult) -> dict[str, object]:
    accuracies = [_float(x.get("accuracy")) for x in r.rounds]
    finite = [a for a in accuracies if math.isfinite(a)]
    logical = [_float((x.get("bytes") or {}).get("logical")) for x in r.rounds]
    physical = [_float((x.get("bytes") or {}).get("physical")) for x in r.rounds]
    seconds = [_float(x.get("seconds")) for x in r.rounds]
    row: dict[str, object] = {"cell": r.name, "status": r.status}
    for key in CSV_FIELDS[2:15]:
        row[key] = r.config.get(key, "")
    if r.setting[0] != "quantity":
        row["beta"] = ""
    if r.setting[0] != "class":
        row["alpha"] = ""
    row.update({
        "initial-accuracy": "" if r.initial_accuracy is None else r.initial_accuracy,
        "final-accuracy": r.final_accuracy,
        "final-loss": r.final_loss,
        "best-accuracy": max(finite) if finite else "",
        "rounds": len(r.rounds),
        "logical-bytes-per-round": mean_std(logical)[0] if r.rounds else "",
        "physical-bytes-per-round": mean_std(physical)[0] if r.rounds else "",
        "seconds-per-round": round(mean_std(seconds)[0], 2) if r.rounds else "",
        "wall-seconds": "" if r.wall_seconds is None else r.wall_seconds,
        "per-robot-accuracy": json.dumps(r.per_robot, sort_keys=True),
        "tiers": json.dumps(r.tiers, sort_keys=True),
    })
    return row


def write_csv(runs: Sequence[RunResult], path: Path) -> Path:
    """``cells.csv``: one row per run (every status)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=CSV_FIELDS, lineterminator="\n")
        writer.writeheader()
        for r in runs:
            writer.writerow(_row(r))
    return path


# ---------------------------------------------------------------------------------------- plots

def _curves(runs: Sequence[RunResult]) -> tuple[list[int], list[float], list[float]]:
    """Mean and std accuracy per round over ``runs`` (round 0 = initial model when recorded)."""
    by_round: dict[int, list[float]] = defaultdict(list)
    for r in runs:
        if r.initial_accuracy is not None:
            by_round[0].append(r.initial_accuracy)
        for x in r.rounds:
            by_round[int(x["round"])].append(_float(x.get("accuracy")))
    rounds = sorted(by_round)
    stats = [mean_std(by_round[k]) for k in rounds]
    return rounds, [100 * m for m, _, _ in stats], [100 * s for _, s, _ in stats]


def plot_accuracy(runs: Sequence[RunResult], settings: Sequence[tuple[object, ...]], path: Path, title: str,
                  group_key=None) -> Path | None:
    """Accuracy per round, one panel per setting, one line per algorithm (mean ± std band)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    settings = [s for s in settings if any(r.setting == s for r in runs)]
    if not settings:
        return None
    fig, axes = plt.subplots(1, len(settings), figsize=(3.6 * len(settings), 3.2), sharey=True, squeeze=False)
    for ax, setting in zip(axes[0], settings, strict=True):
        chosen = [r for r in runs if r.setting == setting]
        keys = sorted({(group_key or (lambda r: r.strategy))(r) for r in chosen}, key=str)
        for key in keys:
            group = [r for r in chosen if (group_key or (lambda r: r.strategy))(r) == key]
            rounds, mean, std = _curves(group)
            label = STRATEGY_NAMES.get(str(key), str(key)) + f" (n={len({r.seed for r in group})})"
            # one colour per algorithm in every panel (a panel may lack an algorithm)
            colour = STRATEGY_COLOURS.get(str(key), f"C{keys.index(key) % 10}")
            ax.plot(rounds, mean, marker="o", markersize=3, label=label, color=colour)
            ax.fill_between(rounds, [m - s for m, s in zip(mean, std, strict=True)],
                            [m + s for m, s in zip(mean, std, strict=True)], alpha=0.15, color=colour)
        ax.set_title(_setting_label(setting))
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
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_bytes(runs: Sequence[RunResult], path: Path) -> Path | None:
    """Mean logical and physical bytes per round per algorithm (all settings pooled)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    strategies = [s for s in STRATEGY_ORDER if any(r.strategy == s and r.rounds for r in runs)]
    if not strategies:
        return None
    logical, physical = [], []
    for s in strategies:
        rows = [x for r in runs if r.strategy == s for x in r.rounds]
        logical.append(mean_std([_float((x.get("bytes") or {}).get("logical")) for x in rows])[0] / 2**20)
        physical.append(mean_std([_float((x.get("bytes") or {}).get("physical")) for x in rows])[0] / 2**20)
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
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


#: Every data split of the paper's grids (partitioning, skew), for ``--all-partitions``.
PAPER_SPLITS: tuple[tuple[str, float | None], ...] = (
    ("quantity", 0.5), ("quantity", 0.6), ("quantity", 0.7), ("quantity", 0.8),
    ("iid", None), ("class", 0.5), ("class", 0.25), ("class", 0.1), ("class", 0.0),
)


def _as_split(run: RunResult, partitioning: str, skew: float | None) -> RunResult:
    """``run`` with its partitioning replaced (everything else, e.g. the dataset, kept)."""
    config = {**run.config, "partitioning": partitioning, "num-top": 2}
    if partitioning == "quantity":
        config["beta"] = skew
    elif partitioning == "class":
        config["alpha"] = skew
    return RunResult(run.name, run.path, config, run.status, run.final_accuracy, run.final_loss, [], None, {},
                     run.tiers, None)


def plot_partitions(runs: Sequence[RunResult], path: Path, all_splits: bool = False) -> Path | None:
    """Robot x class counts (stacked bars) of every partitioning used, at the lowest seed found
    (``all_splits``: of every split in :data:`PAPER_SPLITS`, on the first run's dataset)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mtf_grasp_app.commands.partition import compute_partition

    chosen: dict[tuple[object, ...], RunResult] = {}
    ordered = sorted(runs, key=lambda r: r.seed)
    if all_splits and ordered:
        ordered = [_as_split(ordered[0], part, skew) for part, skew in PAPER_SPLITS] + ordered
    for r in ordered:
        key = (*r.setting, r.num_top if r.setting[0] == "quantity" else None)
        chosen.setdefault(key, r)
    if not chosen:
        return None
    family = {"quantity": 0, "iid": 1, "class": 2}
    keys = sorted(chosen, key=lambda k: (family.get(str(k[0]), 3), -(k[1] or 0.0) if k[0] == "class" else (k[1] or 0.0),
                                         k[2] or 0))
    views = []
    for key in keys:
        c = chosen[key].config
        try:
            view = compute_partition(str(c.get("partitioning")), len(chosen[key].tiers) or 7,
                                     beta=float(c.get("beta", 0.5)), alpha=float(c.get("alpha", 0.5)),
                                     num_top=int(c.get("num-top", 2)), seed=int(c.get("seed", 0)),
                                     dataset=str(c.get("dataset", "synthetic")), data_dir=c.get("data-dir") or None,
                                     categories=c.get("categories") or None, image_size=int(c.get("image-size", 96)),
                                     crop_size=int(c.get("crop-size", 224)), split=str(c.get("split", "image-wise")),
                                     test_fraction=float(c.get("test-fraction", 0.1)))
        except (OSError, ValueError) as err:
            log(logging.WARNING, "report: partition of %s not drawn (%s)", chosen[key].name, err)
            continue
        label = _setting_label(key[:2]) + (f", j={key[2]}" if key[2] not in (None, 2) else "")
        views.append((label, view))
    if not views:
        return None
    columns = min(4, len(views))
    rows_n = math.ceil(len(views) / columns)
    fig, axes = plt.subplots(rows_n, columns, figsize=(max(3.4 * columns, 8.0), 2.9 * rows_n + 0.6), squeeze=False)
    for ax in axes.flat[len(views):]:
        ax.axis("off")
    for ax, (label, view) in zip(axes.flat, views, strict=False):
        counts = view.counts()
        bottoms = [0] * len(counts)
        for c, name in enumerate(view.classes):
            heights = [row[c] for row in counts]
            ax.bar([f"R{i + 1}" for i in range(len(counts))], heights, bottom=bottoms, label=name)
            bottoms = [b + h for b, h in zip(bottoms, heights, strict=True)]
        ax.set_title(label, fontsize=9)
        ax.tick_params(labelsize=7)
    axes.flat[0].set_ylabel("training samples")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=min(4 if columns < 3 else 7, len(labels)), fontsize=7)
    fig.suptitle("Training samples per robot and class", fontsize=10)
    fig.tight_layout(rect=(0, 0.12 if columns < 3 else 0.08, 1, 0.95))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# --------------------------------------------------------------------------------------- report

#: (multi-tier, vanilla) pairs compared by :func:`table_gains`
GAIN_PAIRS = (("mtf-avg", "fedavg"), ("mtf-nova", "fednova"))


def rounds_mean(run: RunResult, first: int, last: int) -> float:
    """Mean global accuracy over rounds ``first`` .. ``last`` (inclusive) of one run (nan if none)."""
    values = [_float(r.get("accuracy")) for r in run.rounds if first <= int(r.get("round", 0)) <= last]
    values = [v for v in values if math.isfinite(v)]
    return sum(values) / len(values) if values else float("nan")


def paired_gains(runs: Sequence[RunResult], tiered: str, vanilla: str, setting: tuple[object, ...],
                 measure: Callable[[RunResult], float]) -> list[float]:
    """``measure(tiered run) - measure(vanilla run)`` for every seed both completed in ``setting``.

    Runs of one seed share the test split and the robots' data, so the difference per seed removes
    the variation between splits that the two algorithms' own standard deviations include.
    """
    by_seed = {strategy: {r.seed: r for r in _select(_completed(runs), strategy, setting)}
               for strategy in (tiered, vanilla)}
    seeds = sorted(set(by_seed[tiered]) & set(by_seed[vanilla]))
    return [measure(by_seed[tiered][seed]) - measure(by_seed[vanilla][seed]) for seed in seeds]


def _format_gain(values: Sequence[float]) -> str:
    mean, std, n = mean_std(values)
    if n == 0:
        return "—"
    spread = f" ± {100 * std:.1f}" if n > 1 else ""
    return f"{100 * mean:+.1f}{spread} (n={n})"


def table_gains(runs: Sequence[RunResult], early_rounds: tuple[int, int] = (1, 5)) -> str | None:
    """Multi-tier minus vanilla, paired by seed: final accuracy and mean accuracy of the early rounds."""
    done = [r for r in _completed(runs) if r.is_default_topology]
    # Table II's order (beta ascending), then Table IV's (IID, alpha descending)
    settings = sorted({r.setting for r in done},
                      key=lambda s: (s[0] != "quantity", s[0] != "iid", (s[1] or 0.0) * (1 if s[0] == "quantity" else -1)))
    first, last = early_rounds
    header = ["Setting"]
    pairs = [(t, v) for t, v in GAIN_PAIRS if any(r.strategy == t for r in done) and any(r.strategy == v for r in done)]
    for tiered, vanilla in pairs:
        name = f"{STRATEGY_NAMES[tiered]} − {STRATEGY_NAMES[vanilla]}"
        header += [f"{name}: final", f"{name}: rounds {first}–{last}"]
    rows = []
    for setting in settings:
        cells = []
        for tiered, vanilla in pairs:
            cells.append(_format_gain(paired_gains(done, tiered, vanilla, setting, lambda r: r.final_accuracy)))
            cells.append(_format_gain(paired_gains(done, tiered, vanilla, setting,
                                                   lambda r: rounds_mean(r, first, last))))
        if any(c != "—" for c in cells):
            rows.append([_setting_label(setting)] + cells)
    return _markdown(header, rows) if rows else None


def _run_summary(runs: Sequence[RunResult]) -> str:
    done = _completed(runs)
    profiles = {tuple((k, r.config.get(k)) for k in ("num-server-rounds", "top-epochs", "low-epochs",
                                                     "local-epochs", "image-size", "batch-size", "model"))
                for r in done}
    walls = [r.wall_seconds for r in done if r.wall_seconds is not None]
    lines = [f"{len(runs)} runs found, {len(done)} completed; seeds {sorted({r.seed for r in done})}."]
    for p in sorted(profiles, key=str):
        lines.append("Schedule: " + ", ".join(f"{k} = {v}" for k, v in p) + ".")
    if walls:
        lines.append(f"Wall time per run: mean {sum(walls) / len(walls):.0f} s, total {sum(walls) / 3600:.2f} h.")
    return "\n".join(lines)


def write_report(root: Path, out: Path, plots: bool = True, partition_plot: bool = True,
                 all_partitions: bool = False) -> dict[str, Path]:
    """Write ``report.md``, ``cells.csv`` and the plots for the runs under ``root`` into ``out``."""
    runs = load_results(root)
    out.mkdir(parents=True, exist_ok=True)
    written = {"csv": write_csv(runs, out / "cells.csv")}
    done = _completed(runs)
    figures: dict[str, Path | None] = {}
    if plots and done:
        default = [r for r in done if r.is_default_topology]
        quantity = sorted({r.setting for r in default if r.setting[0] == "quantity"}, key=str)
        classes = sorted({r.setting for r in default if r.setting[0] in ("iid", "class")},
                         key=lambda s: (s[0] != "iid", -(s[1] or 0.0)))
        figures["accuracy-quantity"] = plot_accuracy(default, quantity, out / "accuracy-quantity.png",
                                                     "Quantity skew: global accuracy per round")
        figures["accuracy-class"] = plot_accuracy(default, classes, out / "accuracy-class.png",
                                                  "IID and class non-IID: global accuracy per round")
        swept = [r for r in done if r.strategy == "mtf-avg" and not r.is_default_topology]
        if swept:
            topj_runs = [r for r in done if r.strategy == "mtf-avg" and r.setting in {s.setting for s in swept}]
            figures["accuracy-topj"] = plot_accuracy(
                topj_runs, sorted({r.setting for r in swept}, key=str), out / "accuracy-topj.png",
                "MTF-Grasp-Avg: j and λ sweep", group_key=lambda r: f"j={r.num_top}, λ={r.lambdas[0]:g}/{r.lambdas[1]:g}")
        figures["bytes"] = plot_bytes(done, out / "bytes.png")
        if partition_plot:
            figures["partitions"] = plot_partitions(done, out / "partitions.png", all_splits=all_partitions)
    sections = ["# MTF-Grasp experiments: report", "", f"Source: `{root}`", "", _run_summary(runs), "",
                "Entries: final grasp accuracy (%) of the global model on the held-out test set, mean ± sample "
                "std over seeds (n = number of seeds); Table III: each robot's own last local model.", "",
                "**Paper numbers.** " + PAPER_SOURCE_NOTE, ""]
    for title, table in (("Table II — quantity skew β", table_quantity(runs)),
                         ("Table III — low-level robots' local models", table_robots(runs)),
                         ("Table IV — IID and class non-IID α", table_class(runs)),
                         ("Top-level robots j and λ_DDS / λ_DQS (MTF-Grasp-Avg)", table_topj(runs)),
                         ("Multi-tier minus vanilla, paired by seed (accuracy points)", table_gains(runs))):
        if table:
            sections += [f"## {title}", "", table, ""]
    for name, figure in figures.items():
        if figure is not None:
            sections += [f"![{name}]({figure.name})", ""]
            written[name] = figure
    (out / "report.md").write_text("\n".join(sections))
    written["report"] = out / "report.md"
    return written


def configure_parser(parser: argparse.ArgumentParser) -> None:
    """``mtf-grasp report``."""
    parser.add_argument("dir", type=Path, metavar="DIR", help="folder of runs (e.g. an experiments --out)")
    parser.add_argument("--out", type=Path, default=None, help="where to write (default DIR/report)")
    parser.add_argument("--no-plots", action="store_true", help="tables and CSV only")
    parser.add_argument("--no-partition-plot", action="store_true",
                        help="skip the partition bars (they load the dataset)")
    parser.add_argument("--all-partitions", action="store_true",
                        help="draw every split of the paper's grids, not only those of the runs found")


def run(args: argparse.Namespace) -> int:
    """Write the report and print where."""
    out = args.out or Path(args.dir) / "report"
    written = write_report(Path(args.dir), Path(out), plots=not args.no_plots,
                           partition_plot=not args.no_partition_plot, all_partitions=args.all_partitions)
    print((written["report"]).read_text())
    for name, path in written.items():
        print(f"{name}: {path}")
    return 0

"""The numbers of ``mtf-grasp report``: runs, the paper's tables in markdown, paired gains, ``cells.csv``.

Every run's settings are rebuilt from its ``results.json`` config by
:func:`mtf_grasp_app.settings.load_settings`, so a key the config lacks takes the one default of
:class:`~mtf_grasp_app.settings.RunSettings`, the same one the run itself used.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mtf_grasp_app.errors import DataError
from mtf_grasp_app.grasp.stats import mean_interval
from mtf_grasp_app.settings import ConfigError, RunSettings, load_settings

__all__ = ["PAPER_NUMBERS", "PAPER_DATASET", "PAPER_SOURCE_NOTE", "STRATEGY_NAMES", "STRATEGY_ORDER",
           "STRATEGY_COLOURS", "DEFAULT_SETTINGS", "RunResult", "settings_from_config", "load_results", "completed",
           "to_float", "mean_std", "format_mean_std", "format_mean_interval", "OURS", "setting_label",
           "table_quantity", "table_robots", "table_class",
           "table_topj", "GAIN_PAIRS", "paper_gain", "rounds_mean", "paired_gains", "table_gains", "run_summary",
           "CSV_FIELDS", "write_csv"]

#: The paper's Tables II-IV (accuracy in %), quoted from its text (``../shared/paper``): real Cornell
#: and Jacquard-4k, the SE(2)-equivariant network of Zhu et al. 2022, 7 robots, 10 rounds, e_t = 5,
#: e_r = 15. Keys: ("II", dataset, strategy, beta), ("III", dataset, strategy, beta, robot partition id;
#: R3 is "2"), ("IV", dataset, strategy, setting label).
PAPER_NUMBERS: dict[tuple[object, ...], float] = {
    **{("II", "cornell", s, b): v for s, row in (
        ("fedavg", (77.14, 77.14, 77.03, 74.20)), ("fednova", (82.85, 84.60, 80.00, 80.00)),
        ("mtf-avg", (85.72, 84.64, 81.45, 81.40)), ("mtf-nova", (85.70, 85.70, 83.60, 82.80)))
       for b, v in zip((0.5, 0.6, 0.7, 0.8), row, strict=True)},
    **{("II", "jacquard", s, b): v for s, row in (
        ("fedavg", (87.16, 86.33, 86.50, 83.33)), ("fednova", (91.58, 90.24, 88.54, 84.66)),
        ("mtf-avg", (91.28, 91.75, 90.12, 87.10)), ("mtf-nova", (91.28, 91.89, 90.70, 87.40)))
       for b, v in zip((0.5, 0.6, 0.7, 0.8), row, strict=True)},
    **{("III", "cornell", s, b, str(robot)): v for s, b, row in (
        ("fedavg", 0.5, (82.80, 78.10, 84.28, 76.80, 77.10)), ("mtf-avg", 0.5, (92.80, 84.60, 82.80, 84.76, 82.80)),
        ("fedavg", 0.8, (80.00, 78.10, 78.40, 77.64, 79.45)), ("mtf-avg", 0.8, (82.80, 78.40, 84.60, 84.60, 80.76)))
       for robot, v in enumerate(row, start=2)},
    **{("IV", "cornell", s, label): v for s, row in (
        ("fedavg", (87.14, 82.8, 79.3, 77.14, 72.13)), ("mtf-avg", (87.14, 84.8, 83.6, 78.2, 76.7)))
       for label, v in zip(("IID", "α=0.5", "α=0.25", "α=0.1", "α=0"), row, strict=True)},
}
#: Which of the paper's datasets a run's numbers sit beside: the built-in synthetic set is made in
#: Cornell's size (885 images) and its 7 class counts, so its runs sit beside the paper's Cornell.
PAPER_DATASET = {"synthetic": "cornell", "cornell": "cornell", "jacquard": "jacquard"}
#: What the paper columns are, said next to every table that shows them.
PAPER_SOURCE_NOTE = (
    "The \"paper\" columns quote the paper's Tables II-IV (real Cornell and Jacquard-4k, the "
    "SE(2)-equivariant network of Zhu et al. 2022, 10 rounds of e_t = 5 / e_r = 15 epochs). Beside runs "
    "on the built-in synthetic dataset they are the paper's Cornell figures: the same protocol "
    "(7 robots, j = 2, the same beta / alpha splits of 7 classes in Cornell's proportions), not the same "
    "experiment (synthetic images, another network, resolution and schedule): compare directions and "
    "gains, not levels."
)

STRATEGY_NAMES = {"fedavg": "FedAvg", "fednova": "FedNova", "mtf-avg": "MTF-Grasp-Avg", "mtf-nova": "MTF-Grasp-Nova"}
STRATEGY_ORDER = ("fedavg", "fednova", "mtf-avg", "mtf-nova")
STRATEGY_COLOURS = {"fedavg": "C0", "fednova": "C1", "mtf-avg": "C2", "mtf-nova": "C3"}

#: The settings of a run config that sets nothing: the paper's j and lambdas among them.
DEFAULT_SETTINGS = RunSettings()
# Run-config keys RunSettings knows; a results.json written before a key was retired may hold others.
_KNOWN_KEYS = frozenset(DEFAULT_SETTINGS.to_run_config())


@dataclass(frozen=True)
class RunResult:
    """One run's figures, from its ``results.json`` (and the runner's ``cell.json``).

    ``settings`` are the run's own, rebuilt once from the config its ``results.json`` records;
    every property below reads them.
    """

    name: str
    path: Path
    settings: RunSettings
    status: str
    final_accuracy: float
    final_loss: float
    rounds: list[dict[str, Any]]
    initial_accuracy: float | None
    per_robot: dict[str, float | None]
    tiers: dict[str, str]
    wall_seconds: float | None
    test_images: int | None = None  # images the final accuracy rests on (results.json's final "test-images")

    @property
    def strategy(self) -> str:
        """Run-config ``strategy``."""
        return self.settings.strategy

    @property
    def seed(self) -> int:
        """Run seed: the test split and the robots' shares depend on it."""
        return self.settings.seed

    @property
    def setting(self) -> tuple[str, float | None]:
        """(partitioning, skew) — skew is beta, alpha or None for IID."""
        part = self.settings.partitioning
        return part, {"quantity": self.settings.beta, "class": self.settings.alpha}.get(part)

    @property
    def num_top(self) -> int:
        """``j``, the number of top-level robots."""
        return self.settings.num_top

    @property
    def lambdas(self) -> tuple[float, float]:
        """(lambda_DDS, lambda_DQS) of the ranking."""
        return self.settings.lambda_dds, self.settings.lambda_dqs

    @property
    def is_default_topology(self) -> bool:
        """Whether j and lambda_DDS / lambda_DQS are RunSettings' defaults, the paper's fixed choice."""
        return (self.num_top == DEFAULT_SETTINGS.num_top
                and self.lambdas == (DEFAULT_SETTINGS.lambda_dds, DEFAULT_SETTINGS.lambda_dqs))


def to_float(value: object) -> float:
    """``float(value)``, or nan for a missing or non-numeric entry of a results file."""
    try:
        return float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return float("nan")


def _count(value: object) -> int | None:
    """A positive integer count of a results file, or None (missing, or not a count)."""
    return value if isinstance(value, int) and not isinstance(value, bool) and value > 0 else None


def settings_from_config(config: Mapping[str, object]) -> RunSettings:
    """The settings a run used, from the config its ``results.json`` records.

    Keys RunSettings does not know are dropped; paths are not checked, since the report may run
    where the run's data is not.

    Raises
    ------
    ConfigError
        A known key holds an invalid value.
    """
    return load_settings({k: v for k, v in config.items() if k in _KNOWN_KEYS}, check_paths=False)


def _wall_seconds(cell_json: Path) -> float | None:
    """The runner's wall time of a cell from its ``cell.json`` (None without a readable one)."""
    if not cell_json.is_file():
        return None
    try:
        return to_float(json.loads(cell_json.read_text()).get("seconds"))
    except json.JSONDecodeError:
        return None


def _run_result(path: Path, data: dict[str, Any]) -> RunResult:
    """One parsed ``results.json`` as a RunResult (``path`` names it in errors)."""
    if not isinstance(data.get("config"), dict):
        raise DataError(f"{path}: no 'config' object; not a results.json of mtf-grasp")
    try:
        settings = settings_from_config(data["config"])
    except ConfigError as err:
        raise DataError(f"{path}: {err}") from err
    final = data.get("final") or {}
    initial = data.get("initial")
    return RunResult(
        name=path.parent.name,
        path=path,
        settings=settings,
        status=str(data.get("status")),
        final_accuracy=to_float(final.get("accuracy")),
        final_loss=to_float(final.get("loss")),
        rounds=list(data.get("rounds") or []),
        initial_accuracy=to_float(initial.get("accuracy")) if initial else None,
        per_robot={str(k): (None if v is None else float(v))
                   for k, v in (final.get("per-robot-accuracy") or {}).items()},
        tiers={str(row.get("partition-id")): str(row.get("tier")) for row in data.get("ranking") or []},
        wall_seconds=_wall_seconds(path.parent / "cell.json"),
        test_images=_count(final.get("test-images")),
    )


def load_results(root: Path) -> list[RunResult]:
    """Every ``results.json`` under ``root`` (sorted by folder name).

    Raises
    ------
    FileNotFoundError
        ``root`` does not exist or holds no ``results.json``.
    ValueError
        A ``results.json`` is not valid JSON, lacks ``config`` or holds an invalid setting
        (naming the file).
    """
    root = Path(root).expanduser()
    if not root.is_dir():
        raise FileNotFoundError(f"no folder {root}: give the folder of an experiments grid or of one run")
    paths = sorted(p for p in root.rglob("results.json") if "flower" not in p.relative_to(root).parts[:-1])
    if not paths:
        raise FileNotFoundError(f"no results.json under {root}: give the folder of an experiments grid or of one "
                                "run (mtf-grasp experiments --out, or a run's output-dir/run-name)")
    runs = []
    for path in paths:
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise DataError(f"{path}: not valid JSON ({err})") from err
        runs.append(_run_result(path, data))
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


#: What the entries of "ours" are, said in the header of every grid that shows them.
OURS = "ours, ±95% CI"


def format_mean_interval(values: Sequence[float], images: Iterable[int | None] = ()) -> str:
    """Accuracy fractions as ``"85.0 ± 12.7 (2×88)"`` percent: mean ± 95 % t interval over seeds.

    The half-width is Student's t interval of the mean of the finite values
    (:func:`~mtf_grasp_app.grasp.stats.mean_interval`: ``t(n-1) · s / sqrt(n)``, 12.7 × s / sqrt(2) for two
    seeds). The bracket is seeds × test images per run (``images``: what each run recorded;
    ``85–88`` where they differ), ``n=2`` where no run recorded its count; one value shows no interval.
    """
    mean, half, n = mean_interval(values)
    if n == 0:
        return "—"
    counts = sorted({count for count in images if count is not None})
    size = f"{n}×{counts[0]}" if len(counts) == 1 else f"{n}×{counts[0]}–{counts[-1]}" if counts else f"n={n}"
    if n == 1:
        return f"{100 * mean:.1f} ({size})"
    return f"{100 * mean:.1f} ± {100 * half:.1f} ({size})"


def _accuracy_cell(runs: Sequence[RunResult]) -> str:
    """The final global accuracy of ``runs`` (one per seed) as :func:`format_mean_interval`."""
    return format_mean_interval([r.final_accuracy for r in runs], [r.test_images for r in runs])


def _paper(key: tuple[object, ...]) -> str:
    """The paper's number for ``key`` (its dataset mapped by :data:`PAPER_DATASET`), or "n/a"."""
    table, dataset, *rest = key
    value = PAPER_NUMBERS.get((table, PAPER_DATASET.get(str(dataset), dataset), *rest))
    return "n/a" if value is None else f"{value:.2f}"


def completed(runs: Iterable[RunResult]) -> list[RunResult]:
    """The runs whose status is ``completed``: the only ones the tables and plots use."""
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
    runs = [r for r in completed(runs) if r.setting[0] == "quantity" and r.is_default_topology]
    if not runs:
        return None
    betas = sorted({r.setting[1] for r in runs})
    strategies = [s for s in STRATEGY_ORDER if any(r.strategy == s for r in runs)]
    header = ["Algorithm"] + [h for b in betas for h in (f"β={b:g} ({OURS})", f"β={b:g} (paper)")]
    rows = []
    for s in strategies:
        row = [STRATEGY_NAMES[s]]
        for b in betas:
            row.append(_accuracy_cell(_select(runs, s, ("quantity", b))))
            row.append(_paper(("II", dataset, s, b)))
        rows.append(row)
    return _markdown(header, rows)


def _low_level_robots(runs: Sequence[RunResult], beta: float) -> list[str]:
    """Robots (partition ids) that are low-level at ``beta``.

    From the MTF runs' tiers, else partition ids >= j (quantity skew gives R1..Rj the beta share).
    """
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
    runs = [r for r in completed(runs) if r.setting[0] == "quantity" and r.is_default_topology
            and r.strategy in strategies and r.setting[1] in betas]
    if not runs:
        return None
    present = [b for b in betas if any(r.setting[1] == b for r in runs)]
    header = ["Robot"] + [h for b in present for s in strategies
                          for h in (f"β={b:g} {STRATEGY_NAMES[s]} ({OURS})", f"β={b:g} {STRATEGY_NAMES[s]} (paper)")]
    robots = sorted({k for b in present for k in _low_level_robots(runs, b)},
                    key=lambda k: int(k) if k.isdigit() else 0)
    rows = []
    for robot in robots:
        row = [f"R{int(robot) + 1}" if robot.isdigit() else robot]
        for b in present:
            low = set(_low_level_robots(runs, b))
            for s in strategies:
                values = [r.per_robot.get(robot) for r in _select(runs, s, ("quantity", b))] if robot in low else []
                row.append(format_mean_interval([v for v in values if v is not None]))
                row.append(_paper(("III", dataset, s, b, robot)))
        rows.append(row)
    return _markdown(header, rows)


def setting_label(setting: tuple[object, ...]) -> str:
    """``"IID"``, ``"α=0.5"`` or ``"β=0.8"`` for a :attr:`RunResult.setting`."""
    part, skew = setting
    if part == "iid":
        return "IID"
    return f"α={skew:g}" if part == "class" else f"β={skew:g}"


def table_class(runs: Sequence[RunResult], dataset: str = "synthetic") -> str | None:
    """Table IV: final global accuracy for IID and each alpha (rows) per algorithm (columns)."""
    runs = [r for r in completed(runs) if r.setting[0] in ("iid", "class") and r.is_default_topology]
    if not runs:
        return None
    settings = sorted({r.setting for r in runs}, key=lambda s: (s[0] != "iid", -(s[1] or 0.0)))
    strategies = [s for s in STRATEGY_ORDER if any(r.strategy == s for r in runs)]
    header = ["Distribution"] + [h for s in strategies for h in (f"{STRATEGY_NAMES[s]} ({OURS})",
                                                                 f"{STRATEGY_NAMES[s]} (paper)")]
    rows = []
    for setting in settings:
        row = [setting_label(setting)]
        for s in strategies:
            row.append(_accuracy_cell(_select(runs, s, setting)))
            row.append(_paper(("IV", dataset, s, setting_label(setting))))
        rows.append(row)
    return _markdown(header, rows)


def table_topj(runs: Sequence[RunResult]) -> str | None:
    """The j x (lambda_DDS, lambda_DQS) sweep of MTF-Grasp-Avg (final accuracy), per quantity skew."""
    runs = [r for r in completed(runs) if r.strategy == "mtf-avg" and r.setting[0] == "quantity"]
    swept = {r.setting for r in runs if not r.is_default_topology}
    if not swept:
        return None
    parts = []
    for setting in sorted(swept):
        chosen = [r for r in runs if r.setting == setting]
        lambdas = sorted({r.lambdas for r in chosen}, reverse=True)
        header = [f"{setting_label(setting)}: j ({OURS})"] + [f"λ_DDS={a:g}, λ_DQS={b:g}" for a, b in lambdas]
        rows = []
        for j in sorted({r.num_top for r in chosen}):
            rows.append([str(j)] + [_accuracy_cell([r for r in chosen if r.num_top == j and r.lambdas == lam])
                                    for lam in lambdas])
        parts.append(_markdown(header, rows))
    return "\n\n".join(parts)


# The run-config keys a row of cells.csv shows, read from the run's settings.
_CSV_SETTING_KEYS = ("strategy", "partitioning", "beta", "alpha", "num-top", "lambda-dds", "lambda-dqs", "seed",
                     "num-server-rounds", "top-epochs", "low-epochs", "local-epochs", "image-size")
CSV_FIELDS = ("cell", "status", *_CSV_SETTING_KEYS,
              "initial-accuracy", "final-accuracy", "final-loss", "test-images", "best-accuracy", "rounds",
              "logical-bytes-per-round", "physical-bytes-per-round", "seconds-per-round", "wall-seconds",
              "per-robot-accuracy", "tiers")


def _row(r: RunResult) -> dict[str, object]:
    accuracies = [to_float(x.get("accuracy")) for x in r.rounds]
    finite = [a for a in accuracies if math.isfinite(a)]
    logical = [to_float((x.get("bytes") or {}).get("logical")) for x in r.rounds]
    physical = [to_float((x.get("bytes") or {}).get("physical")) for x in r.rounds]
    seconds = [to_float(x.get("seconds")) for x in r.rounds]
    config = r.settings.to_run_config()
    row: dict[str, object] = {"cell": r.name, "status": r.status, **{key: config[key] for key in _CSV_SETTING_KEYS}}
    if r.setting[0] != "quantity":
        row["beta"] = ""
    if r.setting[0] != "class":
        row["alpha"] = ""
    row.update({
        "initial-accuracy": "" if r.initial_accuracy is None else r.initial_accuracy,
        "final-accuracy": r.final_accuracy,
        "final-loss": r.final_loss,
        "test-images": "" if r.test_images is None else r.test_images,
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


#: (multi-tier, vanilla) pairs compared by :func:`table_gains`
GAIN_PAIRS = (("mtf-avg", "fedavg"), ("mtf-nova", "fednova"))


def rounds_mean(run: RunResult, first: int, last: int) -> float:
    """Mean global accuracy over rounds ``first`` .. ``last`` (inclusive) of one run (nan if none)."""
    values = [to_float(r.get("accuracy")) for r in run.rounds if first <= int(r.get("round", 0)) <= last]
    values = [v for v in values if math.isfinite(v)]
    return sum(values) / len(values) if values else float("nan")


def paired_gains(runs: Sequence[RunResult], tiered: str, vanilla: str, setting: tuple[object, ...],
                 measure: Callable[[RunResult], float]) -> list[float]:
    """``measure(tiered run) - measure(vanilla run)`` for every seed both completed in ``setting``.

    Runs of one seed share the test split and the robots' data, so the difference per seed removes
    the variation between splits that the two algorithms' own standard deviations include.
    """
    by_seed = {strategy: {r.seed: r for r in _select(completed(runs), strategy, setting)}
               for strategy in (tiered, vanilla)}
    seeds = sorted(set(by_seed[tiered]) & set(by_seed[vanilla]))
    return [measure(by_seed[tiered][seed]) - measure(by_seed[vanilla][seed]) for seed in seeds]


def _format_gain(values: Sequence[float]) -> str:
    """Paired differences as ``"+4.0 ± 12.7 (n=2)"`` points: mean ± 95 % t interval over seeds."""
    mean, half, n = mean_interval(values)
    if n == 0:
        return "—"
    spread = f" ± {100 * half:.1f}" if n > 1 else ""
    return f"{100 * mean:+.1f}{spread} (n={n})"


def paper_gain(tiered: str, vanilla: str, setting: tuple[object, ...], dataset: str = "synthetic") -> str:
    """The paper's own ``tiered - vanilla`` difference in ``setting`` (its Table II or IV), or "n/a"."""
    part, skew = setting
    table, label = ("II", skew) if part == "quantity" else ("IV", setting_label(setting))
    paper_dataset = PAPER_DATASET.get(dataset, dataset)
    a, b = (PAPER_NUMBERS.get((table, paper_dataset, s, label)) for s in (tiered, vanilla))
    return "n/a" if a is None or b is None else f"{a - b:+.2f}"


def table_gains(runs: Sequence[RunResult], early_rounds: tuple[int, int] = (1, 5),
                dataset: str = "synthetic") -> str | None:
    """Multi-tier minus vanilla, paired by seed: final accuracy, the paper's final gain, early rounds."""
    done = [r for r in completed(runs) if r.is_default_topology]
    # Table II's order (beta ascending), then Table IV's (IID, alpha descending)
    settings = sorted({r.setting for r in done}, key=lambda s: (s[0] != "quantity", s[0] != "iid",
                                                                (s[1] or 0.0) * (1 if s[0] == "quantity" else -1)))
    first, last = early_rounds
    header = ["Setting"]
    pairs = [(t, v) for t, v in GAIN_PAIRS if any(r.strategy == t for r in done) and any(r.strategy == v for r in done)]
    for tiered, vanilla in pairs:
        name = f"{STRATEGY_NAMES[tiered]} − {STRATEGY_NAMES[vanilla]}"
        header += [f"{name}: final ({OURS})", f"{name}: final (paper)", f"{name}: rounds {first}–{last} ({OURS})"]
    rows = []
    for setting in settings:
        cells, measured = [], False
        for tiered, vanilla in pairs:
            final = _format_gain(paired_gains(done, tiered, vanilla, setting, lambda r: r.final_accuracy))
            early = _format_gain(paired_gains(done, tiered, vanilla, setting, lambda r: rounds_mean(r, first, last)))
            cells += [final, paper_gain(tiered, vanilla, setting, dataset), early]
            measured = measured or final != "—" or early != "—"
        if measured:
            rows.append([setting_label(setting)] + cells)
    return _markdown(header, rows) if rows else None


# The run-config keys of a training schedule, listed once per distinct schedule in the report.
_SCHEDULE_KEYS = ("num-server-rounds", "top-epochs", "low-epochs", "local-epochs", "image-size", "batch-size", "model")


def run_summary(runs: Sequence[RunResult]) -> str:
    """Counts of runs, seeds, the distinct schedules and wall time, for the head of ``report.md``."""
    done = completed(runs)
    profiles = set()
    for r in done:
        config = r.settings.to_run_config()
        profiles.add(tuple((k, config[k]) for k in _SCHEDULE_KEYS))
    walls = [r.wall_seconds for r in done if r.wall_seconds is not None]
    lines = [f"{len(runs)} runs found, {len(done)} completed; seeds {sorted({r.seed for r in done})}."]
    for p in sorted(profiles, key=str):
        lines.append("Schedule: " + ", ".join(f"{k} = {v}" for k, v in p) + ".")
    if walls:
        lines.append(f"Wall time per run: mean {sum(walls) / len(walls):.0f} s, total {sum(walls) / 3600:.2f} h.")
    return "\n".join(lines)


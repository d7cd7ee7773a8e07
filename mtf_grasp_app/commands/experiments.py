"""``mtf-grasp experiments``: the paper's experiment grids, one real Flower simulation per cell.

Grids (every cell is one run of the app; ``--seeds K`` repeats each with seeds 0 .. K-1):

* ``quantity`` (paper Table II): quantity skew beta in {0.5, 0.6, 0.7, 0.8} x {fedavg, fednova,
  mtf-avg, mtf-nova};
* ``class`` (paper Table IV): IID and class non-IID alpha in {0.5, 0.25, 0.1, 0} x {fedavg,
  mtf-avg};
* ``robots`` (paper Table III): beta in {0.5, 0.8} x {fedavg, mtf-avg}; the table is read from each
  run's ``final.per-robot-accuracy`` (every robot's own last local model) and ``ranking[].tier``.
  These cells have the same names as the matching ``quantity`` cells, so a folder holding the
  ``quantity`` grid already holds them;
* ``topj``: mtf-avg at beta = 0.8 with j in {1, 2, 3} x (lambda_DDS, lambda_DQS) in {(1, 0),
  (0.5, 0.5), (0, 1)}; its j = 2, (0.5, 0.5) cell is the ``quantity`` grid's beta = 0.8 mtf-avg
  cell (same name, run once). Under quantity skew ``num-top`` is also the number of robots R1..Rj that
  receive the beta share, so j changes the split as well as the tiers;
* ``real-fewshot``: a few real images cross-validated by fold (``--folds K``, run-config ``folds`` / ``fold``):
  {alone, fedavg, mtf-avg, mtf-nova, central} x {beta = 0.5, alpha = 0.5} x {scratch, pretrained with
  ``--initial-model``} x fold; ``alone`` and ``central`` train in this process without Flower, with the
  schedules :mod:`mtf_grasp_app.commands.real_fewshot` states. The data come from ``--data-dir``,
  ``--categories`` and ``--objects`` (Cornell's layout; folds by object unless ``--fold-by image``).

Every cell writes ``DIR/<cell>/results.json`` (the ServerApp's, run-config ``output-dir`` = DIR,
``run-name`` = the cell) and ``DIR/<cell>/cell.json`` (run config, Flower's final status, wall
time). The runner is resumable: a cell whose ``results.json`` says ``"status": "completed"`` is
skipped; any other cell folder (interrupted, failed) is removed and the cell runs again from
scratch. ``DIR/experiments-<grid>.json`` lists every cell of the last invocation and its outcome.

Compute profile: ``--profile FILE`` (default ``conf/laptop.toml``) is a TOML file of run-config
values applied under the cell's own keys; ``--profile none`` keeps the pyproject defaults, the
paper's schedule.

On a Ray cluster (``--ray-address HOST:PORT`` or ``RAY_ADDRESS``, docs/ray-cluster.md) every cell's
robots run on the cluster, and ``--parallel K`` runs up to K cells at once, each its own
simulation (its own SuperLink on a port of its own, its own Ray job). Flower sizes each
simulation's actor pool to the whole cluster, so at ``--parallel K`` each robot reserves
``K x --cpus-per-robot`` CPUs: the K cells together fill the cluster once instead of asking for
K times its CPUs (an actor left waiting for a CPU would hold its robot's messages until they time
out). Without ``--parallel`` the cells run one after the other, as always.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import fnmatch
import json
import logging
import os
import shutil
import time
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from flwr.common import log

from mtf_grasp_app.commands import ray_cluster, real_fewshot
from mtf_grasp_app.commands import simulate as simulate_command
from mtf_grasp_app.commands.options import read_run_config_args
from mtf_grasp_app.commands.processes import Interrupted, stop_on_signals
from mtf_grasp_app.data.loading import load_data
from mtf_grasp_app.errors import ArgumentError, ConfigError, UserError
from mtf_grasp_app.settings import RunSettings, load_settings

__all__ = ["GRIDS", "DEFAULT_PROFILE", "PAPER_NUM_TOP", "PAPER_LAMBDAS", "Cell", "grid_cells", "cell_state",
           "load_profile", "prepare_data", "robot_cpus", "select_cells", "run_grid", "configure_parser", "run"]

GRIDS = ("quantity", "class", "robots", "topj", "real-fewshot")
DEFAULT_PROFILE = Path(__file__).resolve().parents[2] / "conf" / "laptop.toml"

QUANTITY_BETAS = (0.5, 0.6, 0.7, 0.8)
QUANTITY_STRATEGIES = ("fedavg", "fednova", "mtf-avg", "mtf-nova")
CLASS_ALPHAS = (0.5, 0.25, 0.1, 0.0)
CLASS_STRATEGIES = ("fedavg", "mtf-avg")
ROBOTS_BETAS = (0.5, 0.8)
ROBOTS_STRATEGIES = ("fedavg", "mtf-avg")
TOPJ_BETA = 0.8
TOPJ_NUM_TOP = (1, 2, 3)
TOPJ_LAMBDAS = ((1.0, 0.0), (0.5, 0.5), (0.0, 1.0))
_DEFAULTS = RunSettings()  # the pyproject defaults: the paper's fixed j and lambdas
PAPER_NUM_TOP, PAPER_LAMBDAS = _DEFAULTS.num_top, (_DEFAULTS.lambda_dds, _DEFAULTS.lambda_dqs)


@dataclass(frozen=True)
class Cell:
    """One run of a grid.

    Attributes
    ----------
    name : str
        Folder name under the grid's output folder; tells the run config (never the grid), so
        grids that share a run share its folder.
    overrides : dict
        The run-config keys that make this cell (strategy, partitioning, skew, j, lambdas, seed; fold).
    trainer : str
        ``"flower"``: a Flower simulation; ``"alone"`` or ``"central"``: trained in this process
        (:func:`mtf_grasp_app.commands.real_fewshot.run_in_process`).
    """

    name: str
    overrides: dict[str, object] = field(hash=False)
    trainer: str = "flower"


def _fmt(value: float) -> str:
    return f"{value:g}"


def _cell(strategy: str, seed: int, partitioning: str, beta: float | None = None, alpha: float | None = None,
          num_top: int | None = None, lambdas: tuple[float, float] | None = None) -> Cell:
    overrides: dict[str, object] = {"strategy": strategy, "partitioning": partitioning, "seed": seed}
    if partitioning == "quantity":
        assert beta is not None
        overrides["beta"] = float(beta)
        setting = f"quantity-b{_fmt(beta)}"
    elif partitioning == "class":
        assert alpha is not None
        overrides["alpha"] = float(alpha)
        setting = f"class-a{_fmt(alpha)}"
    else:
        setting = "iid"
    if num_top is not None:
        overrides["num-top"] = int(num_top)
        setting += f"-j{num_top}"
    if lambdas is not None:
        overrides["lambda-dds"], overrides["lambda-dqs"] = float(lambdas[0]), float(lambdas[1])
        setting += f"-l{_fmt(lambdas[0])}_{_fmt(lambdas[1])}"
    return Cell(f"{setting}-{strategy}-s{seed}", overrides)


def _fewshot_cells(seed: int, folds: int, initial_model: str) -> list[Cell]:
    """One seed's ``real-fewshot`` cells: fold-major, then start, partitioning and method."""
    starts = [("scratch", {})] + ([("pretrained", {"initial-model": initial_model})] if initial_model else [])
    cells: list[Cell] = []
    for fold in range(folds):
        for start, start_keys in starts:
            common = {"folds": folds, "fold": fold, "seed": seed, **start_keys}
            for partitioning, skew in real_fewshot.REAL_FEWSHOT_SETTINGS:
                skew_key, label = ("beta", "b") if partitioning == "quantity" else ("alpha", "a")
                keys = {**common, "partitioning": partitioning, skew_key: skew}
                setting = f"{partitioning}-{label}{_fmt(skew)}-{start}-f{fold}"
                cells.append(Cell(f"{setting}-alone-s{seed}", keys, trainer="alone"))
                cells += [Cell(f"{setting}-{m}-s{seed}", {**keys, "strategy": m,
                                                          **(real_fewshot.NOVA_OPTIMIZER if m == "mtf-nova" else {})})
                          for m in real_fewshot.FLOWER_METHODS]
            cells.append(Cell(f"all-{start}-f{fold}-central-s{seed}", common, trainer="central"))
    return cells


def grid_cells(grid: str, seeds: int | Sequence[int], folds: int = 0, initial_model: str = "") -> list[Cell]:
    """The cells of ``grid`` for ``seeds`` (a count K meaning seeds 0 .. K-1, or explicit seeds).

    Cells are ordered seed-major, so an interrupted grid has whole seeds done first. ``folds`` and
    ``initial_model`` (the ``pretrained`` start) shape the ``real-fewshot`` grid only, which needs
    ``folds`` >= 2.
    """
    if grid not in GRIDS:
        raise ValueError(f"unknown grid {grid!r}; expected one of {', '.join(GRIDS)}")
    seed_list = list(range(seeds)) if isinstance(seeds, int) else [int(s) for s in seeds]
    if not seed_list:
        raise ArgumentError("at least one seed is needed (--seeds K with K >= 1)")
    if grid == "real-fewshot" and folds < 2:
        raise ArgumentError(f"grid real-fewshot cross-validates: --folds K with K >= 2, got {folds}")
    cells: list[Cell] = []
    for seed in seed_list:
        if grid == "real-fewshot":
            cells += _fewshot_cells(seed, folds, initial_model)
        elif grid == "quantity":
            cells += [_cell(s, seed, "quantity", beta=b) for b in QUANTITY_BETAS for s in QUANTITY_STRATEGIES]
        elif grid == "class":
            cells += [_cell(s, seed, "iid") for s in CLASS_STRATEGIES]
            cells += [_cell(s, seed, "class", alpha=a) for a in CLASS_ALPHAS for s in CLASS_STRATEGIES]
        elif grid == "robots":
            cells += [_cell(s, seed, "quantity", beta=b) for b in ROBOTS_BETAS for s in ROBOTS_STRATEGIES]
        else:
            # the paper's own choice (j = 2, lambda 0.5 / 0.5) is the quantity grid's cell, not a rerun
            cells += [_cell("mtf-avg", seed, "quantity", beta=TOPJ_BETA)
                      if (j, lam) == (PAPER_NUM_TOP, PAPER_LAMBDAS)
                      else _cell("mtf-avg", seed, "quantity", beta=TOPJ_BETA, num_top=j, lambdas=lam)
                      for j in TOPJ_NUM_TOP for lam in TOPJ_LAMBDAS]
    return cells


def select_cells(cells: Sequence[Cell], patterns: Sequence[str]) -> list[Cell]:
    """The cells whose name matches any of ``patterns`` (fnmatch), in grid order; all without patterns.

    Raises
    ------
    ArgumentError
        No cell matches.
    """
    if not patterns:
        return list(cells)
    chosen = [c for c in cells if any(fnmatch.fnmatchcase(c.name, p) for p in patterns)]
    if not chosen:
        raise ArgumentError(f"--cells {list(patterns)} match none of the grid's cells, e.g. {cells[0].name}")
    return chosen


def load_profile(profile: str | Path | None) -> dict[str, object]:
    """Run-config values of a compute profile (``None`` or ``"none"``: no overrides)."""
    if profile is None or str(profile).lower() == "none":
        return {}
    path = Path(profile).expanduser()
    if not path.is_file():
        raise FileNotFoundError(f"--profile: no file {path} (use 'none' for the pyproject defaults)")
    try:
        return dict(tomllib.loads(path.read_text()))
    except tomllib.TOMLDecodeError as err:
        raise ArgumentError(f"--profile {path}: not valid TOML ({err})") from err


def cell_state(out: Path, cell: Cell) -> str:
    """``completed`` (results.json says so), ``interrupted`` (a folder without that) or ``pending``."""
    folder = out / cell.name
    results = folder / "results.json"
    if results.is_file():
        try:
            status = json.loads(results.read_text()).get("status")
        except (json.JSONDecodeError, OSError):
            status = None
        if status == "completed":
            return "completed"
    return "interrupted" if folder.exists() else "pending"


SimulateFn = Callable[..., tuple[str, Path]]


def cell_run_config(cell: Cell, out: Path, profile: Mapping[str, object] | None = None,
                    extra: Mapping[str, object] | None = None, num_robots: int = 7) -> dict[str, object]:
    """The run config of ``cell``: the profile, then ``extra``, then the cell's own keys and its folder."""
    return {**dict(profile or {}), **dict(extra or {}), **cell.overrides,
            "output-dir": str(out), "run-name": cell.name, "min-robots": num_robots}


def check_cells(cells: Sequence[Cell], out: Path, profile: Mapping[str, object] | None = None,
                extra: Mapping[str, object] | None = None, num_robots: int = 7) -> None:
    """Refuse the grid before its first cell starts if a cell's run config would be refused in Flower.

    Each unfinished cell's run config is checked as ``simulate`` checks it before Flower starts (its
    values, the files the server reads, ``num-top`` against ``num_robots``), so a typo in
    ``--run-config`` or a missing ``data-dir`` stops the grid in a second instead of failing every
    cell. Whether a strategy may train with the optimiser is left to each cell: a grid may hold
    cells that the profile's optimiser cannot run, and the others still run.

    Raises
    ------
    UserError
        Naming the first refused cell and the key.
    """
    for cell in cells:
        if cell_state(out, cell) == "completed":
            continue
        try:
            load_settings(cell_run_config(cell, out, profile, extra, num_robots)).check_num_robots(num_robots)
        except ConfigError as error:
            raise UserError(f"cell {cell.name}: {error}") from error


def prepare_data(run_config: Mapping[str, object]) -> None:
    """Preprocess the dataset once, here, before the first cell.

    Otherwise every simulated robot's process preprocesses it at the same time on the first run
    (two minutes on 2 cores for the built-in set at 32 px), long enough for the ServerApp's query
    to time out (``node-timeout``). The preprocessing cache does not depend on the seed.
    """
    keys = ("dataset", "data-dir", "categories", "image-size", "crop-size", "split", "test-fraction")
    s = load_settings({k: v for k, v in run_config.items() if k in keys})
    log(logging.INFO, "Preparing the %s dataset at %d px (cached for every cell)", s.dataset, s.image_size)
    load_data(s.data)


def robot_cpus(cpus_per_robot: int, parallel: int) -> int:
    """CPUs each robot reserves when ``parallel`` cells share a Ray cluster (see the module's docstring)."""
    return cpus_per_robot * parallel


def run_grid(cells: Sequence[Cell], out: Path, profile: Mapping[str, object] | None = None,
             extra: Mapping[str, object] | None = None, num_robots: int = 7, cpus_per_robot: int = 1,
             simulate_fn: SimulateFn | None = None, dry_run: bool = False, parallel: int = 1,
             ray_address: str | None = None) -> list[dict[str, Any]]:
    """Run every unfinished cell, one Flower simulation each, and return one row per cell.

    Parameters
    ----------
    cells : sequence of Cell
        From :func:`grid_cells`.
    out : Path
        Grid folder; cell ``c`` writes ``out/c.name/``.
    profile, extra : mapping, optional
        Run-config values under the cell's keys: the compute profile, then ``extra`` (e.g.
        ``data-dir``). The cell's own keys, ``output-dir``, ``run-name`` and ``min-robots`` win.
    num_robots, cpus_per_robot : int
        Simulated SuperNodes and CPUs per ClientApp actor (times ``parallel``: :func:`robot_cpus`).
    simulate_fn : callable, optional
        ``simulate(run_config, num_robots=, cpus_per_robot=, work_dir=, ray_address=, **options) ->
        (status, work_dir)``; default :func:`mtf_grasp_app.commands.simulate.simulate`
        (tests inject a fake one). With ``parallel`` > 1 it also gets ``echo=False`` and
        ``stop_requested``.
    dry_run : bool
        Only report what would run.
    parallel : int
        Cells run at once, each in a thread of its own (1: one after the other). A signal stops
        every running cell (each marked ``interrupted``, rerun next time) and is raised again as
        :class:`~mtf_grasp_app.commands.processes.Interrupted` once all have stopped.
    ray_address : str, optional
        The Ray cluster every cell runs on (None: each cell starts Flower's own local Ray).

    Returns
    -------
    list of dict
        ``cell``, ``state`` before the call, ``outcome`` (``skipped``, ``completed``, ``failed``,
        ``would-run``), ``seconds`` and ``flower-status`` where it ran; in grid order.
    """
    if parallel < 1:
        raise ValueError(f"--parallel must be >= 1, got {parallel}")
    if simulate_fn is None:
        simulate_fn = simulate_command.simulate
    out = Path(out).expanduser().resolve()
    if not dry_run and any(cell_state(out, c) != "completed" for c in cells):
        prepare_data({**dict(profile or {}), **dict(extra or {})})
    options: dict[str, Any] = {"num_robots": num_robots, "cpus_per_robot": robot_cpus(cpus_per_robot, parallel),
                               "ray_address": ray_address}

    def run_config_of(cell: Cell) -> dict[str, object]:
        return cell_run_config(cell, out, profile, extra, num_robots)

    rows: list[dict[str, Any]] = []
    waiting: list[tuple[str, Cell, str, dict[str, Any]]] = []
    for index, cell in enumerate(cells, start=1):
        label = f"[{index}/{len(cells)}] {cell.name}"
        state = cell_state(out, cell)
        row: dict[str, Any] = {"cell": cell.name, "state": state}
        rows.append(row)
        if state == "completed":
            row["outcome"] = "skipped"
            log(logging.INFO, "%s: finished before, skipped", label)
        elif dry_run:
            row["outcome"] = "would-run"
        elif parallel == 1:
            _run_cell(label, cell, state, row, out, run_config_of(cell), simulate_fn, options, parallel)
        else:
            waiting.append((label, cell, state, row))
    if waiting:
        _run_cells_at_once(waiting, parallel, lambda job, stop: _run_cell(
            *job, out, run_config_of(job[1]), simulate_fn,
            {**options, "echo": False, "stop_requested": stop}, parallel))
    return rows


def _run_cell(label: str, cell: Cell, state: str, row: dict[str, Any], out: Path, run_config: dict[str, object],
              simulate_fn: SimulateFn, options: Mapping[str, Any], parallel: int) -> None:
    """Run one cell from scratch and record it in ``row`` and ``out/<cell>/cell.json``."""
    folder = out / cell.name
    if state == "interrupted":
        log(logging.WARNING, "%s: interrupted before, restarting from scratch", label)
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    if parallel == 1:
        log(logging.INFO, "%s: running", label)
    else:
        log(logging.INFO, "%s: running (Flower's stream: %s)", label, folder / "flower" / "flwr-run.log")
    started = time.monotonic()
    try:
        if cell.trainer == "flower":
            status, _ = simulate_fn(run_config, work_dir=folder / "flower", **options)
        else:
            status = real_fewshot.run_in_process(cell.trainer, run_config, folder, options["num_robots"])
    except Exception as err:  # one broken cell must not stop the grid
        status = f"error: {type(err).__name__}: {err}"
    seconds = time.monotonic() - started
    completed = cell_state(out, cell) == "completed" and status in ("finished:completed", real_fewshot.COMPLETED)
    row.update({"outcome": "completed" if completed else "failed", "seconds": round(seconds, 1),
                "flower-status": status})
    record = {"cell": cell.name, "run-config": run_config, "flower-status": status,
              "seconds": round(seconds, 1), "num-robots": options["num_robots"],
              "cpus-per-robot": options["cpus_per_robot"], "finished-at": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    if options.get("ray_address"):
        record["ray-address"] = options["ray_address"]
    if parallel > 1:
        record["parallel"] = parallel
    (folder / "cell.json").write_text(json.dumps(record, indent=2) + "\n")
    log(logging.INFO if completed else logging.ERROR, "%s: %s in %.0f s (%s)", label, row["outcome"], seconds,
        status)


def _run_cells_at_once(jobs: Sequence[Any], parallel: int,
                       run_one: Callable[[Any, Callable[[], int | None]], None]) -> None:
    """Run ``run_one(job, stop_requested)`` for every job, ``parallel`` at a time, in threads.

    Signals reach the main thread only: here they become a stop request that every running
    cell polls (its processes are stopped, its results.json marked ``interrupted``); cells not
    started yet never start. The signal is raised again once every thread has ended.
    """
    stopped: list[int] = []

    def stop_requested() -> int | None:
        return stopped[0] if stopped else None

    def guarded(job: Any) -> None:
        if not stopped:
            run_one(job, stop_requested)

    with concurrent.futures.ThreadPoolExecutor(max_workers=parallel, thread_name_prefix="cell") as pool, \
            stop_on_signals():
        futures = [pool.submit(guarded, job) for job in jobs]
        try:
            while concurrent.futures.wait(futures, timeout=1.0).not_done:
                pass
        except Interrupted as interrupted:
            stopped.append(interrupted.signum)
            for future in futures:
                future.cancel()
            running = [f for f in futures if not f.done()]
            log(logging.WARNING, "Stopping %d running cell(s) (%s)", len(running), interrupted)
            concurrent.futures.wait(futures)
            raise
        for future in futures:
            future.result()  # a cell's BaseException (not its run's failure) is not swallowed


def configure_parser(parser: argparse.ArgumentParser) -> None:
    """``mtf-grasp experiments``."""
    parser.add_argument("--grid", required=True, choices=GRIDS, help="which experiment grid")
    parser.add_argument("--seeds", type=int, default=1, metavar="K", help="seeds 0 .. K-1 (default 1)")
    parser.add_argument("--first-seed", type=int, default=0, help="start the seeds here (default 0)")
    parser.add_argument("--out", type=Path, required=True, metavar="DIR", help="grid folder (one folder per cell)")
    parser.add_argument("--profile", default=str(DEFAULT_PROFILE), metavar="FILE|none",
                        help="compute profile, a TOML of run-config values (default conf/laptop.toml; "
                             "'none' = the paper's schedule from pyproject.toml)")
    parser.add_argument("--run-config", action="append", default=[], metavar="FILE|K=V",
                        help="more run-config values for every cell (TOML file or KEY=VALUE), e.g. data-dir")
    parser.add_argument("--num-robots", type=int, default=7, help="simulated robots (default 7)")
    parser.add_argument("--cpus-per-robot", type=int, default=1, help="CPUs per ClientApp actor (default 1)")
    parser.add_argument("--cells", action="append", default=[], metavar="GLOB",
                        help="run only the cells whose name matches (fnmatch, repeatable), e.g. 'iid-*'")
    parser.add_argument("--dry-run", action="store_true", help="list the cells and their state, run nothing")
    parser.add_argument("--ray-address", default=None, metavar="HOST:PORT",
                        help="run every cell's robots on this existing Ray cluster (default: RAY_ADDRESS if set, "
                             "else each cell starts its own local Ray); see docs/ray-cluster.md")
    parser.add_argument("--parallel", type=int, default=1, metavar="K",
                        help="run up to K cells at once on the Ray cluster, each its own simulation; each robot "
                             "then reserves K x --cpus-per-robot CPUs (default 1: one cell after the other)")
    fewshot = parser.add_argument_group("real-fewshot grid", "a few real images in Cornell's layout, cross-validated")
    fewshot.add_argument("--data-dir", type=Path, default=None, metavar="DIR", help="the images (dataset cornell)")
    fewshot.add_argument("--categories", type=Path, default=None, metavar="CSV",
                         help="each image's class (sample_id,category), e.g. the paper's 7 classes")
    fewshot.add_argument("--objects", type=Path, default=None, metavar="Z_TXT",
                         help="Cornell's z.txt of each image's object (default: DIR/z.txt)")
    fewshot.add_argument("--folds", type=int, default=0, metavar="K", help="K-fold cross-validation (K >= 2)")
    fewshot.add_argument("--fold-by", choices=("object", "image"), default="object",
                         help="what one fold keeps together: every view of an object (default) or nothing")
    fewshot.add_argument("--initial-model", type=Path, default=None, metavar="PATH",
                         help="also run every cell from this pre-trained model (the 'pretrained' start)")


def _fewshot_run_config(args: argparse.Namespace) -> dict[str, object]:
    """The run-config keys of the ``real-fewshot`` flags (refused with any other grid)."""
    flags = {"--data-dir": args.data_dir, "--categories": args.categories, "--objects": args.objects,
             "--folds": args.folds or None, "--initial-model": args.initial_model}
    if args.grid != "real-fewshot":
        given = [flag for flag, value in flags.items() if value is not None]
        if given:
            raise ArgumentError(f"{', '.join(given)} only apply to --grid real-fewshot")
        return {}
    if args.data_dir is None:
        raise ArgumentError("--grid real-fewshot needs --data-dir (the images, in Cornell's layout)")
    config: dict[str, object] = {"dataset": "cornell", "data-dir": str(args.data_dir.expanduser().resolve()),
                                 "split": "object-wise" if args.fold_by == "object" else "image-wise"}
    for key, path in (("categories", args.categories), ("objects", args.objects)):
        if path is not None:
            config[key] = str(path.expanduser().resolve())
    return config


def run(args: argparse.Namespace) -> int:
    """Run the grid; exit status 1 if any cell failed."""
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    fewshot = _fewshot_run_config(args)
    initial_model = str(args.initial_model.expanduser().resolve()) if args.initial_model else ""
    cells = select_cells(grid_cells(args.grid, seeds, args.folds, initial_model), args.cells)
    profile = load_profile(args.profile)
    extra = {**read_run_config_args(args.run_config), **fewshot}
    out = Path(args.out).expanduser().resolve()
    for flag, value in (("--num-robots", args.num_robots), ("--cpus-per-robot", args.cpus_per_robot)):
        if value < 1:
            raise ArgumentError(f"{flag} must be >= 1, got {value}")
    if not args.dry_run:
        check_cells(cells, out, profile, extra, args.num_robots)
        out.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("OMP_NUM_THREADS", "1")  # the robots' actors share the cores
    address = _cluster_for(args.parallel, args.ray_address, args.cpus_per_robot, args.dry_run)
    started = time.monotonic()
    try:
        rows = run_grid(cells, out, profile, extra, args.num_robots, args.cpus_per_robot, dry_run=args.dry_run,
                        parallel=args.parallel, ray_address=address)
    except Interrupted as interrupted:
        print(f"experiments {interrupted}: the running cells are stopped and rerun next time")
        return 128 + interrupted.signum
    for row in rows:
        extra_info = f" {row['seconds']:.0f} s" if "seconds" in row else ""
        print(f"{row['cell']:<40} {row['state']:<12} {row['outcome']}{extra_info}")
    if args.dry_run:
        print(f"{sum(r['outcome'] == 'would-run' for r in rows)} of {len(rows)} cells would run; "
              f"profile {args.profile}: {profile}")
        return 0
    summary = {"grid": args.grid, "seeds": seeds, "profile": args.profile, "profile-values": profile,
               "extra": extra, "seconds": round(time.monotonic() - started, 1), "cells": rows}
    if address is not None:
        summary.update({"ray-address": address, "parallel": args.parallel})
    (out / f"experiments-{args.grid}.json").write_text(json.dumps(summary, indent=2) + "\n")
    failed = [r["cell"] for r in rows if r["outcome"] == "failed"]
    print(f"{len(rows) - len(failed)} of {len(rows)} cells completed" + (f"; failed: {failed}" if failed else ""))
    return 1 if failed else 0


def _cluster_for(parallel: int, ray_address: str | None, cpus_per_robot: int, dry_run: bool) -> str | None:
    """The Ray cluster the cells run on (checked, and its size logged), or None for local Ray.

    Raises
    ------
    ArgumentError
        ``--parallel`` below 1, or above 1 without a cluster.
    ray_cluster.RayClusterError
        A cluster that does not answer, or one on which no robot of K cells at once fits.
    """
    if parallel < 1:
        raise ArgumentError(f"--parallel must be >= 1, got {parallel}")
    address = ray_cluster.cluster_address(ray_address)
    if address is None:
        if parallel > 1:
            raise ArgumentError("--parallel needs a Ray cluster (--ray-address HOST:PORT or RAY_ADDRESS): Flower's "
                                "own local Ray gives every simulation all of this machine's cores; on one machine "
                                "`ray start --head --num-cpus N` makes a one-node cluster (docs/ray-cluster.md)")
        return None
    if dry_run:
        return address
    cluster = ray_cluster.probe(address)
    per_robot = robot_cpus(cpus_per_robot, parallel)
    cluster.check_fits(per_robot, remedy=f"each robot reserves --parallel {parallel} x --cpus-per-robot "
                                         f"{cpus_per_robot} CPU(s): lower --parallel or add bigger nodes")
    log(logging.INFO, "%s", cluster.describe(per_robot))
    if parallel > 1:
        log(logging.INFO, "Up to %d cells at once; each robot reserves %d CPU(s) = --parallel %d x "
            "--cpus-per-robot %d, as Flower sizes every simulation's actor pool to the whole cluster",
            parallel, per_robot, parallel, cpus_per_robot)
    return address

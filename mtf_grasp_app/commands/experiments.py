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
  receive the beta share, so j changes the split as well as the tiers.

Every cell writes ``DIR/<cell>/results.json`` (the ServerApp's, run-config ``output-dir`` = DIR,
``run-name`` = the cell) and ``DIR/<cell>/cell.json`` (run config, Flower's final status, wall
time). The runner is resumable: a cell whose ``results.json`` says ``"status": "completed"`` is
skipped; any other cell folder (interrupted, failed) is removed and the cell runs again from
scratch. ``DIR/experiments-<grid>.json`` lists every cell of the last invocation and its outcome.

Compute profile: ``--profile FILE`` (default ``conf/laptop.toml``) is a TOML file of run-config
values applied under the cell's own keys; ``--profile none`` keeps the pyproject defaults, the
paper's schedule.
"""

from __future__ import annotations

import argparse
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

from mtf_grasp_app.commands import flower_processes
from mtf_grasp_app.commands.options import read_run_config_args
from mtf_grasp_app.data.loading import load_data
from mtf_grasp_app.settings import RunSettings, load_settings

__all__ = ["GRIDS", "DEFAULT_PROFILE", "PAPER_NUM_TOP", "PAPER_LAMBDAS", "Cell", "grid_cells", "cell_state",
           "load_profile", "prepare_data", "select_cells", "run_grid", "configure_parser", "run"]

GRIDS = ("quantity", "class", "robots", "topj")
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
        The run-config keys that make this cell (strategy, partitioning, skew, j, lambdas, seed).
    """

    name: str
    overrides: dict[str, object] = field(hash=False)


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


def grid_cells(grid: str, seeds: int | Sequence[int]) -> list[Cell]:
    """The cells of ``grid`` for ``seeds`` (a count K meaning seeds 0 .. K-1, or explicit seeds).

    Cells are ordered seed-major, so an interrupted grid has whole seeds done first.
    """
    if grid not in GRIDS:
        raise ValueError(f"unknown grid {grid!r}; expected one of {', '.join(GRIDS)}")
    seed_list = list(range(seeds)) if isinstance(seeds, int) else [int(s) for s in seeds]
    if not seed_list:
        raise ValueError("at least one seed is needed (--seeds K with K >= 1)")
    cells: list[Cell] = []
    for seed in seed_list:
        if grid == "quantity":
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
    ValueError
        No cell matches.
    """
    if not patterns:
        return list(cells)
    chosen = [c for c in cells if any(fnmatch.fnmatchcase(c.name, p) for p in patterns)]
    if not chosen:
        raise ValueError(f"--cells {list(patterns)} match none of the grid's cells, e.g. {cells[0].name}")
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
        raise ValueError(f"--profile {path}: not valid TOML ({err})") from err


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


def run_grid(cells: Sequence[Cell], out: Path, profile: Mapping[str, object] | None = None,
             extra: Mapping[str, object] | None = None, num_robots: int = 7, cpus_per_robot: int = 1,
             simulate_fn: SimulateFn | None = None, dry_run: bool = False) -> list[dict[str, Any]]:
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
        Simulated SuperNodes and CPUs per ClientApp actor.
    simulate_fn : callable, optional
        ``simulate(run_config, num_robots, cpus_per_robot, work_dir) -> (status, work_dir)``;
        default :func:`mtf_grasp_app.commands.flower_processes.simulate` (tests inject a fake one).
    dry_run : bool
        Only report what would run.

    Returns
    -------
    list of dict
        ``cell``, ``state`` before the call, ``outcome`` (``skipped``, ``completed``, ``failed``,
        ``would-run``), ``seconds`` and ``flower-status`` where it ran.
    """
    if simulate_fn is None:
        simulate_fn = flower_processes.simulate
    out = Path(out).expanduser().resolve()
    if not dry_run and any(cell_state(out, c) != "completed" for c in cells):
        prepare_data({**dict(profile or {}), **dict(extra or {})})
    rows: list[dict[str, Any]] = []
    for index, cell in enumerate(cells, start=1):
        state = cell_state(out, cell)
        row: dict[str, Any] = {"cell": cell.name, "state": state}
        rows.append(row)
        if state == "completed":
            row["outcome"] = "skipped"
            log(logging.INFO, "[%d/%d] %s: finished before, skipped", index, len(cells), cell.name)
            continue
        if dry_run:
            row["outcome"] = "would-run"
            continue
        folder = out / cell.name
        if state == "interrupted":
            log(logging.WARNING, "[%d/%d] %s: interrupted before, restarting from scratch", index, len(cells),
                cell.name)
            shutil.rmtree(folder)
        folder.mkdir(parents=True)
        run_config = {**dict(profile or {}), **dict(extra or {}), **cell.overrides,
                      "output-dir": str(out), "run-name": cell.name, "min-robots": num_robots}
        log(logging.INFO, "[%d/%d] %s: running", index, len(cells), cell.name)
        started = time.monotonic()
        try:
            status, _ = simulate_fn(run_config, num_robots=num_robots, cpus_per_robot=cpus_per_robot,
                                    work_dir=folder / "flower")
        except Exception as err:  # one broken cell must not stop the grid
            status = f"error: {type(err).__name__}: {err}"
        seconds = time.monotonic() - started
        completed = cell_state(out, cell) == "completed" and status == "finished:completed"
        row.update({"outcome": "completed" if completed else "failed", "seconds": round(seconds, 1),
                    "flower-status": status})
        record = {"cell": cell.name, "run-config": run_config, "flower-status": status,
                  "seconds": round(seconds, 1), "num-robots": num_robots, "cpus-per-robot": cpus_per_robot,
                  "finished-at": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        (folder / "cell.json").write_text(json.dumps(record, indent=2) + "\n")
        log(logging.INFO if completed else logging.ERROR, "[%d/%d] %s: %s in %.0f s (%s)", index, len(cells),
            cell.name, row["outcome"], seconds, status)
    return rows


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


def run(args: argparse.Namespace) -> int:
    """Run the grid; exit status 1 if any cell failed."""
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    cells = select_cells(grid_cells(args.grid, seeds), args.cells)
    profile = load_profile(args.profile)
    extra = read_run_config_args(args.run_config)
    out = Path(args.out).expanduser().resolve()
    if not args.dry_run:
        out.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("OMP_NUM_THREADS", "1")  # the robots' actors share the cores
    started = time.monotonic()
    rows = run_grid(cells, out, profile, extra, args.num_robots, args.cpus_per_robot, dry_run=args.dry_run)
    for row in rows:
        extra_info = f" {row['seconds']:.0f} s" if "seconds" in row else ""
        print(f"{row['cell']:<40} {row['state']:<12} {row['outcome']}{extra_info}")
    if args.dry_run:
        print(f"{sum(r['outcome'] == 'would-run' for r in rows)} of {len(rows)} cells would run; "
              f"profile {args.profile}: {profile}")
        return 0
    summary = {"grid": args.grid, "seeds": seeds, "profile": args.profile, "profile-values": profile,
               "extra": extra, "seconds": round(time.monotonic() - started, 1), "cells": rows}
    (out / f"experiments-{args.grid}.json").write_text(json.dumps(summary, indent=2) + "\n")
    failed = [r["cell"] for r in rows if r["outcome"] == "failed"]
    print(f"{len(rows) - len(failed)} of {len(rows)} cells completed" + (f"; failed: {failed}" if failed else ""))
    return 1 if failed else 0

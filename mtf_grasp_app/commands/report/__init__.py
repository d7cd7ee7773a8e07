"""``mtf-grasp report DIR``: the paper's tables, a CSV of every cell and plots, from run results.

Reads every ``results.json`` under ``DIR`` (as written by ``mtf-grasp experiments``: one folder
per cell; any folder of runs works) and writes into ``--out`` (default ``DIR/report``):

* ``report.md`` — Table II (quantity skew beta x algorithm), Table III (accuracy of the
  low-level robots' own local models at beta = 0.5 / 0.8), Table IV (IID and class non-IID
  alpha), the top-j / lambda sweep; every entry is the final global accuracy (Table III: the
  robot's last local model) in percent, ``mean ± 95 % CI`` over seeds (the half-width of Student's t
  interval of the mean, :func:`~mtf_grasp_app.grasp.stats.mean_interval`; the headers say "±95% CI"),
  with seeds × test images per run (``2×88``; ``n=2`` where the runs did not record their test images,
  and for Table III; a single seed has no interval). The paper's figures sit beside them
  where the project has them (:data:`~mtf_grasp_app.commands.report.tables.PAPER_NUMBERS`);
  where not, the table says so;
* ``cells.csv`` — one row per run;
* ``accuracy-quantity.png``, ``accuracy-class.png``, ``accuracy-topj.png`` (accuracy per round,
  mean over seeds, one line per algorithm), ``partitions.png`` (robot x class counts of every
  partitioning found, stacked bars), ``bytes.png`` (bytes per round per algorithm);
* with ``--timeline``: per run that recorded one, ``timeline-<run>.png`` (which robot trained when
  on which worker, from results.json's per-round ``timeline``) and a table of each round's busy and
  idle worker seconds and its tail. ``DIR`` may be a single run's folder;
* with ``--html``: ``report.html``, one self-contained page to look at (figures inline, no other
  file or URL needed, no script) of a single run's folder or of a grid: a summary line, for a grid
  the tables above and the per-round figures with a link to each run's section, and per run its
  ranking and tiers (DDS, DQS, IS, group), accuracy per round, each robot's accuracy, its timeline,
  bytes per round, its ``--worst`` worst held-out images (``mtf-grasp evaluate`` on the run's
  ``model.pt`` and test split; a line says why when the model or the data are not there) and its run
  config. Every string of a results file is escaped (:mod:`.html`).

Runs of a cross-validation (run-config ``folds``, the ``real-fewshot`` grid) enter their own table instead
(:mod:`.folds`): per partitioning, start and method the pooled ``k/n`` over folds and seeds with its Wilson
interval, the mean over folds with its t interval, and MTF-Grasp minus FedAvg paired by fold and seed.

Only runs whose status is ``completed`` enter the tables and plots; the CSV lists them all.
The figures are computed in :mod:`.tables` and drawn in :mod:`.plots`; this module is the command.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from mtf_grasp_app.commands.report.folds import is_fold_run, table_fold_gains, table_real_fewshot
from mtf_grasp_app.commands.report.html import HTML_FILE, write_html
from mtf_grasp_app.commands.report.plots import PAPER_SPLITS, plot_accuracy, plot_bytes, plot_partitions
from mtf_grasp_app.commands.report.tables import (
    GAIN_PAIRS,
    PAPER_DATASET,
    PAPER_NUMBERS,
    PAPER_SOURCE_NOTE,
    RunResult,
    completed,
    format_mean_std,
    load_results,
    mean_std,
    paired_gains,
    paper_gain,
    rounds_mean,
    run_summary,
    table_class,
    table_gains,
    table_quantity,
    table_robots,
    table_topj,
    write_csv,
)
from mtf_grasp_app.commands.report.timeline import plot_timeline, table_timeline
from mtf_grasp_app.errors import ArgumentError

__all__ = ["PAPER_NUMBERS", "PAPER_DATASET", "PAPER_SOURCE_NOTE", "paper_gain", "PAPER_SPLITS", "RunResult",
           "load_results", "mean_std", "format_mean_std", "table_quantity", "table_robots", "table_class",
           "table_topj", "GAIN_PAIRS", "rounds_mean", "paired_gains", "table_gains", "write_csv", "plot_accuracy",
           "plot_bytes", "plot_partitions", "write_html", "write_report", "configure_parser", "run"]


def _write_figures(runs: list[RunResult], out: Path, partition_plot: bool, all_partitions: bool
                   ) -> dict[str, Path | None]:
    """The accuracy, j / lambda sweep, bytes and (optionally) partition figures of completed ``runs``."""
    default = [r for r in runs if r.is_default_topology]
    quantity = sorted({r.setting for r in default if r.setting[0] == "quantity"}, key=str)
    classes = sorted({r.setting for r in default if r.setting[0] in ("iid", "class")},
                     key=lambda s: (s[0] != "iid", -(s[1] or 0.0)))
    figures = {
        "accuracy-quantity": plot_accuracy(default, quantity, out / "accuracy-quantity.png",
                                           "Quantity skew: global accuracy per round"),
        "accuracy-class": plot_accuracy(default, classes, out / "accuracy-class.png",
                                        "IID and class non-IID: global accuracy per round"),
    }
    swept = [r for r in runs if r.strategy == "mtf-avg" and not r.is_default_topology]
    if swept:
        swept_settings = {r.setting for r in swept}
        topj_runs = [r for r in runs if r.strategy == "mtf-avg" and r.setting in swept_settings]
        figures["accuracy-topj"] = plot_accuracy(
            topj_runs, sorted(swept_settings, key=str), out / "accuracy-topj.png", "MTF-Grasp-Avg: j and λ sweep",
            group_key=lambda r: f"j={r.num_top}, λ={r.lambdas[0]:g}/{r.lambdas[1]:g}")
    figures["bytes"] = plot_bytes(runs, out / "bytes.png")
    if partition_plot:
        figures["partitions"] = plot_partitions(runs, out / "partitions.png", all_splits=all_partitions)
    return figures


def _timeline_sections(runs: list[RunResult], out: Path, plots: bool, written: dict[str, Path]) -> list[str]:
    """The ``--timeline`` part of ``report.md``: per run with a timeline, its table and figure."""
    sections = []
    for run in runs:
        table = table_timeline(run)
        if table is None:
            continue
        sections += [f"## Timeline — {run.name}", "", table, ""]
        figure = plot_timeline(run, out / f"timeline-{run.name}.png") if plots else None
        if figure is not None:
            written[f"timeline-{run.name}"] = figure
            sections += [f"![timeline {run.name}]({figure.name})", ""]
    return sections


def write_report(root: Path, out: Path, plots: bool = True, partition_plot: bool = True,
                 all_partitions: bool = False, timeline: bool = False, html: bool = False,
                 worst: int = 6) -> dict[str, Path]:
    """Write ``report.md``, ``cells.csv`` and the plots for the runs under ``root`` into ``out``.

    ``timeline`` adds each run's timeline table and figure (:func:`_timeline_sections`); ``html``
    writes ``report.html`` too (:func:`~mtf_grasp_app.commands.report.html.write_html`), with the
    ``worst`` worst held-out images of each run that has a ``model.pt``.
    """
    all_runs = load_results(root)
    out.mkdir(parents=True, exist_ok=True)
    written = {"csv": write_csv(all_runs, out / "cells.csv")}
    folds = [r for r in all_runs if is_fold_run(r)]  # cross-validated runs: their own tables below
    runs = [r for r in all_runs if not is_fold_run(r)]
    done = completed(runs)
    figures = _write_figures(done, out, partition_plot, all_partitions) if plots and done else {}
    sections = ["# MTF-Grasp experiments: report", "", f"Source: `{root}`", "", run_summary(all_runs), "",
                "Entries: final grasp accuracy (%) of the global model on the held-out test set, mean ± the "
                "half-width of the 95% t interval over seeds (t(n-1)·s/√n, s the sample std; one seed: no "
                "interval), then (seeds×test images per run), or (n=seeds) where the runs did not record their "
                "test images; Table III: each robot's own last local model. A few seeds give wide intervals: "
                "with two, t(1) = 12.7.", "",
                "**The paper's numbers.** " + PAPER_SOURCE_NOTE, ""]
    for title, table in (("Table II — quantity skew β", table_quantity(runs)),
                         ("Table III — low-level robots' local models", table_robots(runs)),
                         ("Table IV — IID and class non-IID α", table_class(runs)),
                         ("Top-level robots j and λ_DDS / λ_DQS (MTF-Grasp-Avg)", table_topj(runs)),
                         ("Multi-tier minus vanilla, paired by seed (accuracy points)", table_gains(runs)),
                         ("Real images, cross-validated by fold: accuracy per method", table_real_fewshot(folds)),
                         ("Multi-tier minus vanilla, paired by fold and seed", table_fold_gains(folds))):
        if table:
            sections += [f"## {title}", "", table, ""]
    for name, figure in figures.items():
        if figure is not None:
            sections += [f"![{name}]({figure.name})", ""]
            written[name] = figure
    if timeline:
        sections += _timeline_sections(runs, out, plots, written)
    (out / "report.md").write_text("\n".join(sections))
    written["report"] = out / "report.md"
    if html:
        written["html"] = write_html(root, runs, out / HTML_FILE, figures=written, plots=plots, worst=worst)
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
    parser.add_argument("--timeline", action="store_true",
                        help="per run, which robot trained when on which worker: idle-time table and figure")
    parser.add_argument("--html", action="store_true",
                        help=f"also write {HTML_FILE}: one self-contained page of the tables, every run's figures, "
                             "worst cases and config")
    parser.add_argument("--worst", type=int, default=6, metavar="N",
                        help="worst held-out images drawn per run in the page (default 6; 0: none)")


def run(args: argparse.Namespace) -> int:
    """Write the report and print where."""
    if args.worst < 0:
        raise ArgumentError(f"--worst must be >= 0, got {args.worst}")
    out = args.out or Path(args.dir) / "report"
    written = write_report(Path(args.dir), Path(out), plots=not args.no_plots,
                           partition_plot=not args.no_partition_plot, all_partitions=args.all_partitions,
                           timeline=args.timeline, html=args.html, worst=args.worst)
    print((written["report"]).read_text())
    for name, path in written.items():
        print(f"{name}: {path}")
    return 0

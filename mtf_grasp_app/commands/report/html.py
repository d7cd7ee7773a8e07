"""``mtf-grasp report DIR --html``: one self-contained page of a run or of a grid of runs.

:func:`write_html` writes ``report.html``: a summary line, then for a grid the Markdown report's
tables (:mod:`.tables`) and per-round figures, then one section per run, each with its own anchor:
the ranking and tiers (DDS, DQS, IS, group), accuracy per round, each robot's accuracy, the
timeline of its training jobs (:mod:`.timeline`), bytes per round, its worst held-out images and its
run config. The worst images are those of ``mtf-grasp evaluate`` (:mod:`mtf_grasp_app.commands.evaluate`)
run on the run folder's ``model.pt`` and the run's own held-out test split, drawn as it draws them
(ground truth green, prediction red); without the model or the data the section says why in one line.

The page needs nothing else: figures are inline base64 PNG, there is no script, and a
Content-Security-Policy forbids fetching anything. Every string that comes from a results file
(run names, robot ids, config values, statuses) is escaped, since results come from robots.
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import csv
import html
import io
import json
import re
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mtf_grasp_app.commands.report.plots import _pyplot, _save
from mtf_grasp_app.commands.report.tables import (
    PAPER_SOURCE_NOTE,
    STRATEGY_COLOURS,
    STRATEGY_NAMES,
    RunResult,
    completed,
    run_summary,
    setting_label,
    table_class,
    table_gains,
    table_quantity,
    table_robots,
    table_topj,
    to_float,
)
from mtf_grasp_app.commands.report.timeline import plot_timeline, round_timelines
from mtf_grasp_app.grasp.checkpoint import MODEL_FILE

__all__ = ["HTML_FILE", "WorstCases", "markdown_to_html", "render_page", "run_line", "worst_cases", "write_html"]

HTML_FILE = "report.html"
#: The run-config keys that fix a run's dataset and its held-out test split, passed to ``mtf-grasp evaluate``.
_HELD_OUT_KEYS = ("dataset", "data-dir", "categories", "synthetic-images", "synthetic-version", "split",
                  "test-fraction", "seed")
# Titles of the grid figures that write_report draws, in the page's order.
_GRID_FIGURES = {"accuracy-quantity": "Quantity skew: global accuracy per round",
                 "accuracy-class": "IID and class non-IID: global accuracy per round",
                 "accuracy-topj": "Top-level robots j and λ: global accuracy per round",
                 "bytes": "Communication per round", "partitions": "Training samples per robot and class"}
_TIER_COLOURS = {"top": "C3", "low": "C0"}

_STYLE = """
body { font: 15px/1.45 system-ui, -apple-system, "Segoe UI", Roboto, sans-serif; color: #1d232b; margin: 0;
       background: #f4f6f8; }
main { max-width: 1180px; margin: 0 auto; padding: 24px 32px 64px; background: #fff; }
h1 { font-size: 26px; margin: 8px 0 4px; }
h2 { font-size: 21px; margin: 40px 0 8px; padding-top: 12px; border-top: 2px solid #d8dee6; }
h3 { font-size: 16px; margin: 24px 0 6px; color: #33404f; }
p.summary { font-size: 17px; background: #eef4fb; border-left: 4px solid #2f6db5; padding: 10px 14px; margin: 10px 0; }
p.note, p.missing { color: #59636f; font-size: 13px; }
p.missing { font-style: italic; }
.status-bad { color: #b3261e; font-weight: 600; }
nav { font-size: 13px; column-width: 260px; margin: 8px 0 0; }
nav a { display: block; }
a { color: #2f6db5; text-decoration: none; }
table { border-collapse: collapse; margin: 6px 0 12px; font-size: 13px; font-variant-numeric: tabular-nums; }
th, td { border: 1px solid #d8dee6; padding: 3px 9px; text-align: right; }
th { background: #eef1f5; }
td:first-child, th:first-child { text-align: left; }
tr:nth-child(even) td { background: #f8fafb; }
tr.top td:first-child { border-left: 4px solid #d62728; }
figure { margin: 8px 0 16px; }
figure img { max-width: 100%; height: auto; }
figcaption { font-size: 12px; color: #59636f; }
.worst { display: flex; flex-wrap: wrap; gap: 12px; }
.worst figure { width: 180px; margin: 0; }
.worst img { width: 180px; height: 180px; image-rendering: pixelated; border: 1px solid #d8dee6; }
details { margin: 6px 0 12px; }
summary { cursor: pointer; color: #2f6db5; }
"""
# No script, no fetch: images only as data: URLs, styles only inline.
_CSP = "default-src 'none'; img-src data:; style-src 'unsafe-inline'"


def _text(value: object) -> str:
    """``value`` as HTML text: every string of a results file goes through here."""
    return html.escape(str(value), quote=True)


def _percent(value: object) -> str:
    """An accuracy fraction as ``"76.1 %"``, ``"—"`` when missing or not a number."""
    number = to_float(value)
    return "—" if number != number else f"{100 * number:.1f} %"


def _number(value: object, digits: int = 3) -> str:
    """A number with ``digits`` decimals, ``"—"`` when missing or not a number."""
    number = to_float(value)
    return "—" if number != number else f"{number:.{digits}f}"


def _robot(partition_id: object) -> str:
    """A robot's name as the ranking gives it: R1 is partition 0; any other id as it is (unescaped)."""
    text = str(partition_id)
    return f"R{int(text) + 1}" if text.isdigit() else text


def _table(header: Sequence[str], rows: Sequence[Sequence[str]], row_classes: Sequence[str] = ()) -> str:
    """An HTML table; the cells must already be HTML (escaped)."""
    head = "".join(f"<th>{cell}</th>" for cell in header)
    body = []
    for index, row in enumerate(rows):
        css = row_classes[index] if index < len(row_classes) and row_classes[index] else ""
        attribute = f' class="{css}"' if css else ""
        body.append(f"<tr{attribute}>" + "".join(f"<td>{cell}</td>" for cell in row) + "</tr>")
    return f"<table><thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table>"


def markdown_to_html(text: str) -> str:
    """The Markdown of :mod:`.tables` (pipe tables and plain paragraphs) as escaped HTML."""
    parts = []
    for block in re.split(r"\n\s*\n", text.strip()):
        lines = block.splitlines()
        if len(lines) >= 2 and all(line.startswith("|") for line in lines):
            cells = [[_text(cell.strip()) for cell in line.strip().strip("|").split("|")] for line in lines]
            parts.append(_table(cells[0], cells[2:]))
        else:
            parts.append("<p>" + "<br>".join(_text(line) for line in lines) + "</p>")
    return "\n".join(parts)


def _png(path: Path, alt: str, caption: str = "") -> str:
    """A PNG file as an inline ``<figure>``."""
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    figcaption = f"<figcaption>{caption}</figcaption>" if caption else ""
    return f'<figure><img alt="{_text(alt)}" src="data:image/png;base64,{data}">{figcaption}</figure>'


def _anchor(index: int, name: str) -> str:
    """A run section's id: its position and its name cut to safe characters."""
    return f"run-{index + 1}-" + re.sub(r"[^A-Za-z0-9_-]+", "-", name)[:60]


# ------------------------------------------------------------------------------ run figures

def _plot_run_accuracy(run: RunResult, path: Path) -> Path | None:
    """The global model's accuracy after each round (round 0: the initial model, when recorded)."""
    points = [(0, run.initial_accuracy)] if run.initial_accuracy is not None else []
    points += [(int(to_float(r.get("round"))), to_float(r.get("accuracy"))) for r in run.rounds
               if to_float(r.get("round")) == to_float(r.get("round"))]
    if not points:
        return None
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(max(4.5, 0.45 * len(points) + 3.0), 2.8))
    rounds = [r for r, _ in points]
    ax.plot(rounds, [100 * a for _, a in points], marker="o", markersize=4,
            color=STRATEGY_COLOURS.get(run.strategy, "C0"))
    ax.set_xticks(rounds)
    ax.set_ylim(0, 100)
    ax.set_xlabel("global round")
    ax.set_ylabel("grasp accuracy (%)")
    ax.grid(alpha=0.3)
    ax.set_title("Global model on the held-out test set", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def _plot_robot_accuracy(run: RunResult, path: Path) -> Path | None:
    """One bar per robot: its own last local model's accuracy, coloured by tier."""
    robots = sorted(run.per_robot, key=lambda k: (not k.isdigit(), int(k) if k.isdigit() else 0, k))
    if not robots:
        return None
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(max(4.0, 0.6 * len(robots) + 2.0), 2.8))
    values = [100 * (run.per_robot[k] if run.per_robot[k] is not None else float("nan")) for k in robots]
    colours = [_TIER_COLOURS.get(run.tiers.get(k, ""), "C7") for k in robots]
    ax.bar([_robot(k) for k in robots], values, color=colours)
    final = to_float(run.final_accuracy)
    if final == final:
        ax.axhline(100 * final, color="0.3", linestyle="--", linewidth=1)
    ax.set_ylim(0, 100)
    ax.set_ylabel("accuracy (%)")
    ax.grid(axis="y", alpha=0.3)
    ax.set_title("Each robot's own last local model (red: top-level robot; dashed: global model)", fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def _plot_bytes_per_round(run: RunResult, path: Path) -> Path | None:
    """Logical and physical bytes of each round (MiB)."""
    rounds = [r for r in run.rounds if isinstance(r.get("bytes"), dict)]
    if not rounds:
        return None
    plt = _pyplot()
    labels = [str(r.get("round", "?")) for r in rounds]
    logical = [to_float(r["bytes"].get("logical")) / 2**20 for r in rounds]
    physical = [to_float(r["bytes"].get("physical")) / 2**20 for r in rounds]
    fig, ax = plt.subplots(figsize=(max(4.0, 0.5 * len(rounds) + 2.5), 2.8))
    xs = range(len(rounds))
    ax.bar([x - 0.2 for x in xs], logical, width=0.4, label="logical (model payloads)")
    ax.bar([x + 0.2 for x in xs], physical, width=0.4, label="physical (every hop)")
    ax.set_xticks(list(xs), labels)
    ax.set_xlabel("global round")
    ax.set_ylabel("MiB")
    top = max([v for v in logical + physical if v == v] or [1.0])
    ax.set_ylim(0, 1.35 * top)  # room for the legend above the bars
    ax.legend(fontsize=7, ncol=2, loc="upper center")
    ax.grid(axis="y", alpha=0.3)
    ax.set_title("Bytes per round", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


# ------------------------------------------------------------------------------ worst cases

@dataclass(frozen=True)
class WorstCases:
    """The worst held-out images of a run's model, or why there are none.

    ``images`` holds (overlay PNG, its caption as HTML) from the worst; ``summary`` is
    ``mtf-grasp evaluate``'s ``summary.json``; ``reason`` says why nothing was drawn.
    """

    images: tuple[tuple[Path, str], ...] = ()
    summary: Mapping[str, Any] | None = None
    reason: str = ""


def _caption(rank: int, row: Mapping[str, str]) -> str:
    """An overlay's caption from its ``per-image.csv`` row."""
    head = f"#{rank} {_text(row.get('sample_id', ''))}"
    if row.get("category"):
        head += f" ({_text(row['category'])})"
    if row.get("iou", "") == "":
        return f"{head}: no grasp found"
    verdict = "success" if row.get("success") == "1" else "failure"
    return (f"{head}: {verdict}, IoU {_number(row.get('iou'), 2)}, angle error "
            f"{_number(row.get('angle_error_deg'), 0)}°")


def worst_cases(run: RunResult, folder: Path, count: int) -> WorstCases:
    """Run ``mtf-grasp evaluate`` on ``run``'s ``model.pt`` and held-out split, overlays into ``folder``.

    The dataset and the held-out split are the run's own (:data:`_HELD_OUT_KEYS` of its config);
    the model's input and crop size are the model file's, as evaluate takes them.
    """
    from mtf_grasp_app.commands import evaluate  # loads torch: only when a page draws worst cases

    model = run.path.parent / MODEL_FILE
    if not model.is_file():
        return WorstCases(reason=f"No {MODEL_FILE} in the run folder, so no worst cases are drawn.")
    config = run.settings.to_run_config()
    overrides = [f"{key}={json.dumps(config[key])}" for key in _HELD_OUT_KEYS]
    parser = argparse.ArgumentParser(prog="mtf-grasp evaluate")
    evaluate.configure_parser(parser)
    args = parser.parse_args(["--checkpoint", str(model), "--out", str(folder), "--worst", str(count),
                              *(item for pair in overrides for item in ("--run-config", pair))])
    try:
        with contextlib.redirect_stdout(io.StringIO()):  # the report prints its own summary
            evaluate.run(args)
    except (OSError, ValueError) as error:  # ConfigError is a ValueError: e.g. the run's data-dir is not here
        return WorstCases(reason=f"The worst cases are not drawn: {error}")
    summary = json.loads((folder / evaluate.SUMMARY_FILE).read_text())
    with (folder / summary["files"]["per-image"]).open(newline="") as handle:
        rows = {row["sample_id"]: row for row in csv.DictReader(handle)}
    images = []
    for rank, name in enumerate(summary["files"]["overlays"], start=1):
        sample_id = re.sub(r"^worst-\d+-", "", name)[: -len(".png")]
        images.append((folder / name, _caption(rank, rows.get(sample_id, {"sample_id": sample_id}))))
    return WorstCases(tuple(images), summary)


def _worst_section(cases: WorstCases) -> str:
    if cases.reason:
        return f'<p class="missing">{_text(cases.reason)}</p>'
    summary = cases.summary or {}
    data = summary.get("data") or {}
    held_out = data.get("held-out") or {}
    line = (f"<p>{MODEL_FILE} re-evaluated on the run's held-out test split ({_text(data.get('dataset', ''))}, "
            f"{_text(held_out.get('split', ''))}, test fraction {_text(held_out.get('test-fraction', ''))}, "
            f"seed {_text(held_out.get('seed', ''))}): grasp accuracy <b>{_percent(summary.get('accuracy'))}</b> "
            f"({_text(summary.get('successes', ''))} of {_text(summary.get('count', ''))} images). "
            "Ground truth green, prediction red (jaws thick).</p>")
    if not cases.images:
        return line + '<p class="missing">No image to draw (--worst 0).</p>'
    figures = "".join(_png(path, f"worst case {rank}", caption)
                      for rank, (path, caption) in enumerate(cases.images, start=1))
    return f'{line}<div class="worst">{figures}</div>'


# ------------------------------------------------------------------------------ run sections

def run_line(run: RunResult) -> str:
    """One sentence on a run: algorithm, data, split, seed, final accuracy, rounds and robots (HTML)."""
    strategy = STRATEGY_NAMES.get(run.strategy, run.strategy)
    top = sum(1 for tier in run.tiers.values() if tier == "top")
    robots = f"{len(run.tiers)} robots" + (f", {top} top-level" if top else "")
    status = ("" if run.status == "completed"
              else f' — <span class="status-bad">status {_text(run.status)}</span>')
    return (f"{_text(strategy)} on {_text(run.settings.dataset)} data, {_text(setting_label(run.setting))}, "
            f"seed {run.seed}: final grasp accuracy <b>{_percent(run.final_accuracy)}</b> after "
            f"{len(run.rounds)} of {run.settings.num_server_rounds} rounds; {robots}{status}.")


def _importance_order(row: Mapping[str, Any]) -> float:
    """Sort key of a ranking row: most important first, rows without a numeric IS last."""
    importance = to_float(row.get("importance"))
    return -importance if importance == importance else float("inf")


def _ranking_table(run: RunResult, ranking: Sequence[Mapping[str, Any]]) -> str:
    if not ranking:
        return '<p class="missing">No ranking recorded.</p>'
    rows, classes = [], []
    for row in sorted(ranking, key=_importance_order):
        pid = row.get("partition-id")
        group = row.get("group")
        rows.append([_text(_robot(pid)), _text(pid), _text(row.get("num-examples", "—")), _number(row.get("dds")),
                     _number(row.get("dqs")), _number(row.get("importance")), _text(row.get("tier", "—")),
                     "—" if group is None else _text(_robot(group))])
        classes.append("top" if row.get("tier") == "top" else "")
    header = ["robot", "partition", "samples", "DDS", "DQS", "IS", "tier", "group (top-level robot)"]
    return _table(header, rows, classes)


def _robots_table(run: RunResult) -> str:
    """Each robot's own last local model's accuracy, one column per robot."""
    robots = sorted(run.per_robot, key=lambda k: (not k.isdigit(), int(k) if k.isdigit() else 0, k))
    return _table(["robot", *(_text(_robot(k)) for k in robots)],
                  [["tier", *(_text(run.tiers.get(k, "—")) for k in robots)],
                   ["accuracy", *(_percent(run.per_robot[k]) for k in robots)]])


def _rounds_table(run: RunResult) -> str:
    rows = []
    if run.initial_accuracy is not None:
        rows.append(["0 (initial)", _percent(run.initial_accuracy), "—", "—", "—", "—"])
    for r in run.rounds:
        traffic = r.get("bytes") if isinstance(r.get("bytes"), dict) else {}
        rows.append([_text(r.get("round", "—")), _percent(r.get("accuracy")), _number(r.get("loss"), 4),
                     _number(r.get("seconds"), 1), _number(to_float(traffic.get("logical")) / 2**20, 2),
                     _number(to_float(traffic.get("physical")) / 2**20, 2)])
    return _table(["round", "accuracy", "loss", "seconds", "logical MiB", "physical MiB"], rows)


def _timeline_table(run: RunResult) -> str:
    rounds = round_timelines(run)
    rows = [[str(t.round), _number(t.seconds, 1), str(t.jobs), _number(t.span, 1), _number(t.busy, 1),
             _number(t.idle, 1), f"{100 * t.idle_share:.0f} %", _number(t.tail, 1)] for t in rounds]
    header = ["round", "round s", "jobs", "span s", "busy worker s", "idle worker s", "idle", "tail s"]
    return f"<p>{rounds[0].workers} workers.</p>" + _table(header, rows)


def _config_table(config: Mapping[str, Any]) -> str:
    rows = [[_text(key), _text(value if isinstance(value, str) else json.dumps(value))]
            for key, value in config.items()]
    return (f"<details><summary>Run config ({len(rows)} keys, as results.json records it)</summary>"
            + _table(["key", "value"], rows) + "</details>")


def _run_section(run: RunResult, anchor: str, scratch: Path, plots: bool, worst: int, headline: bool) -> str:
    """One run's section; its figures are drawn into ``scratch`` and inlined.

    ``headline``: open with the run's name and summary line (a page of one run has them on top).
    """
    data = json.loads(run.path.read_text())
    ranking = [row for row in data.get("ranking") or [] if isinstance(row, dict)]
    config = data.get("config") if isinstance(data.get("config"), dict) else {}
    parts = [f'<section id="{anchor}">']
    if headline:
        parts += [f"<h2>{_text(run.name)}</h2>", f'<p class="summary">{run_line(run)}</p>']
    final = data.get("final") if isinstance(data.get("final"), dict) else {}
    if final.get("error"):
        parts.append(f'<p class="status-bad">{_text(final["error"])}</p>')
    parts += ["<h3>Ranking and tiers</h3>", _ranking_table(run, ranking),
              "<h3>Accuracy per round</h3>"]
    accuracy_figure = _plot_run_accuracy(run, scratch / f"{anchor}-accuracy.png") if plots else None
    if accuracy_figure is not None:
        parts.append(_png(accuracy_figure, "accuracy per round"))
    parts += [_rounds_table(run), "<h3>Per-robot accuracy</h3>"]
    robot_figure = _plot_robot_accuracy(run, scratch / f"{anchor}-robots.png") if plots else None
    if robot_figure is not None:
        parts.append(_png(robot_figure, "per-robot accuracy"))
    parts.append(_robots_table(run) if run.per_robot else '<p class="missing">No per-robot accuracy recorded.</p>')
    parts.append("<h3>Timeline</h3>")
    if round_timelines(run):
        timeline_figure = plot_timeline(run, scratch / f"{anchor}-timeline.png") if plots else None
        if timeline_figure is not None:
            parts.append(_png(timeline_figure, "timeline"))
        parts.append(_timeline_table(run))
    else:
        parts.append('<p class="missing">No timeline recorded.</p>')
    parts.append("<h3>Bytes per round</h3>")
    bytes_figure = _plot_bytes_per_round(run, scratch / f"{anchor}-bytes.png") if plots else None
    if bytes_figure is not None:
        parts.append(_png(bytes_figure, "bytes per round"))
    elif not any(isinstance(r.get("bytes"), dict) for r in run.rounds):
        parts.append('<p class="missing">No bytes recorded.</p>')
    parts.append("<h3>Worst cases</h3>")
    if worst > 0:
        cases_folder = scratch / f"{anchor}-evaluate"
        parts.append(_worst_section(worst_cases(run, cases_folder, worst)))
    else:
        parts.append('<p class="missing">Not drawn (--worst 0).</p>')
    parts += ["<h3>Run config</h3>", _config_table(config), "</section>"]
    return "\n".join(parts)


# ------------------------------------------------------------------------------ the page

def _grid_section(runs: Sequence[RunResult], figures: Mapping[str, Path]) -> str:
    """The Markdown report's tables and the grid figures."""
    parts = ["<h2 id=\"tables\">Tables</h2>",
             '<p class="note">Entries: final grasp accuracy (%) of the global model on the held-out test set, '
             "mean ± sample std over seeds (n = number of seeds); Table III: each robot's own last local model. "
             f"{_text(PAPER_SOURCE_NOTE)}</p>"]
    for title, table in (("Table II — quantity skew β", table_quantity(runs)),
                         ("Table III — low-level robots' local models", table_robots(runs)),
                         ("Table IV — IID and class non-IID α", table_class(runs)),
                         ("Top-level robots j and λ_DDS / λ_DQS (MTF-Grasp-Avg)", table_topj(runs)),
                         ("Multi-tier minus vanilla, paired by seed (accuracy points)", table_gains(runs))):
        if table:
            parts += [f"<h3>{_text(title)}</h3>", markdown_to_html(table)]
    drawn = [(name, path) for name, path in figures.items() if name in _GRID_FIGURES and path is not None]
    if drawn:
        parts.append('<h2 id="figures">Figures</h2>')
        parts += [_png(path, _GRID_FIGURES[name]) for name, path in drawn]
    return "\n".join(parts)


def _page_summary(runs: Sequence[RunResult]) -> str:
    if len(runs) == 1:
        return run_line(runs[0])
    done = completed(runs)
    finished = [r for r in done if to_float(r.final_accuracy) == to_float(r.final_accuracy)]
    line = f"{len(runs)} runs, {len(done)} completed"
    if finished:
        best = max(finished, key=lambda r: r.final_accuracy)
        line += (f"; best final grasp accuracy <b>{_percent(best.final_accuracy)}</b> "
                 f"({_text(STRATEGY_NAMES.get(best.strategy, best.strategy))}, {_text(best.name)})")
    return line + "."


def render_page(root: Path, runs: Sequence[RunResult], scratch: Path, figures: Mapping[str, Path] | None = None,
                plots: bool = True, worst: int = 6) -> str:
    """The HTML of the page of ``runs`` (those under ``root``); per-run figures are drawn into ``scratch``.

    ``figures`` are the grid figures ``write_report`` drew (name -> PNG), shown when there are
    several runs; ``worst`` is the number of worst held-out images drawn per run (0: none).
    """
    anchors = [_anchor(index, run.name) for index, run in enumerate(runs)]
    title = runs[0].name if len(runs) == 1 else str(root)
    head = (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
            f'<meta http-equiv="Content-Security-Policy" content="{_CSP}">'
            f'<meta name="viewport" content="width=device-width, initial-scale=1">'
            f"<title>MTF-Grasp report: {_text(title)}</title><style>{_STYLE}</style></head>")
    parts = [head, "<body><main>", f"<h1>MTF-Grasp report: {_text(title)}</h1>",
             f'<p class="summary">{_page_summary(runs)}</p>']
    if len(runs) > 1:
        parts.append('<p class="note">' + "<br>".join(_text(line) for line in run_summary(runs).splitlines())
                     + "</p>")
        links = "".join(f'<a href="#{anchor}">{_text(run.name)}: '
                        f"{_percent(run.final_accuracy) if run.status == 'completed' else _text(run.status)}</a>"
                        for anchor, run in zip(anchors, runs, strict=True))
        figures_link = '<a href="#figures"><b>Figures</b></a>' if set(figures or {}) & set(_GRID_FIGURES) else ""
        parts += [f'<p class="note">Source: {_text(root)}</p>',
                  f'<nav><a href="#tables"><b>Tables</b></a>{figures_link}', links, "</nav>",
                  _grid_section(runs, figures or {}), '<h2 id="runs">Runs</h2>']
    else:
        parts.append(f'<p class="note">Source: {_text(root)}</p>')
    for anchor, run in zip(anchors, runs, strict=True):
        parts.append(_run_section(run, anchor, scratch, plots, worst, headline=len(runs) > 1))
    parts.append("</main></body></html>\n")
    return "\n".join(parts)


def write_html(root: Path, runs: Sequence[RunResult], path: Path, figures: Mapping[str, Path] | None = None,
               plots: bool = True, worst: int = 6) -> Path:
    """Write the page of ``runs`` to ``path`` (see :func:`render_page`); its scratch files are removed."""
    with tempfile.TemporaryDirectory(prefix="mtf-grasp-report-") as scratch:
        page = render_page(root, runs, Path(scratch), figures, plots, worst)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(page, encoding="utf-8")
    return path

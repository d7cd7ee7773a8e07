"""``mtf-grasp partition``: the robots' data split, their ranking, and per-robot data folders.

Prints the robot x class table (the paper's Fig. 3) of a partitioning of the training set, exactly
as the simulated robots compute it (same dataset, test split, partitioner and seed), and the
DDS / DQS / IS ranking MTF-Grasp would compute from it: each robot's DDS from its class counts
(:func:`strategies.ranking.data_distribution_score`) and its sample count, ranked by
:func:`strategies.ranking.rank_robots`.

``--out DIR`` writes, for deployment where each robot's data lives on its own machine::

    DIR/robot-1/ .. robot-N/   one robot's training images in Cornell's layout (symlinks, or
                               copies with --copy) + categories.csv + its lines of z.txt
    DIR/test/                  the held-out test set, the same way (for the server)
    DIR/partition.json         the parameters, sample ids per robot, the ranking

A SuperNode uses a robot folder as ``--node-config 'data-dir="DIR/robot-3"'``. Note that a robot
given a ``data-dir`` holds out ``test-fraction`` of that folder as its own test set (see
:mod:`mtf_grasp_app.federation.robot`).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from mtf_grasp_app.commands.options import add_run_config_option, add_setting_options, settings_from_args
from mtf_grasp_app.data.categories import read_categories_csv, write_categories_csv
from mtf_grasp_app.data.cornell import read_cornell
from mtf_grasp_app.data.loading import load_data
from mtf_grasp_app.data.partitioning import format_partition_table, shares
from mtf_grasp_app.errors import ArgumentError
from mtf_grasp_app.settings import RunSettings
from strategies.ranking import RobotReport, data_distribution_score, rank_robots

__all__ = ["PartitionView", "compute_partition", "ranking_rows", "format_ranking", "write_robot_folders",
           "configure_parser", "run"]

# The run-config keys that change the split, offered as flags too (`--beta 0.7`).
_SETTING_FLAGS = ("partitioning", "beta", "alpha", "num-top", "lambda-dds", "lambda-dqs", "dataset", "data-dir",
                  "categories", "split", "test-fraction", "image-size", "seed")

# Files of one Cornell sample, by suffix after the sample id; r.png and cpos.txt are required.
_SAMPLE_SUFFIXES = ("r.png", "d.tiff", "cpos.txt", "cneg.txt", ".txt")


@dataclass(frozen=True)
class PartitionView:
    """A partitioning of a dataset's training set, as the robots see it.

    Attributes
    ----------
    classes : tuple of str
        Class order.
    labels : list of str
        Class of each training sample.
    train_ids, test_ids : list of str
        Sample ids of the training and held-out test sets.
    parts : list of list of int
        Training-set rows of each robot.
    source : Path
        Dataset folder.
    class_counts : list of list of int
        ``class_counts[r][c]``: samples of class ``c`` on robot ``r``.
    """

    classes: tuple[str, ...]
    labels: list[str]
    train_ids: list[str]
    test_ids: list[str]
    test_labels: list[str]
    parts: list[list[int]]
    source: Path

    class_counts: list[list[int]]


def compute_partition(settings: RunSettings, num_robots: int) -> PartitionView:
    """Load the dataset and split its training set exactly as the robots of a run with ``settings`` do.

    ``num_robots`` is the run's number of robots (the simulation's SuperNodes).
    """
    data = load_data(settings.data)
    robot_shares = shares(data, settings.partition, num_robots)
    return PartitionView(tuple(data.classes), list(data.train_categories), list(data.train.sample_ids),
                         list(data.test.sample_ids), list(data.test.categories or []),
                         [list(share.rows) for share in robot_shares], Path(data.source),
                         [list(share.class_counts) for share in robot_shares])


def ranking_rows(counts: Sequence[Sequence[int]], num_top: int = 2, lambda_dds: float = 0.5,
                 lambda_dqs: float = 0.5) -> list[dict[str, object]]:
    """The ranking MTF-Grasp computes from robots with these class counts (robot ``r`` = R{r+1}).

    Returns one row per robot, in robot order: ``robot``, ``samples``, ``dds``, ``dqs``,
    ``importance``, ``rank`` (1 = most important), ``tier`` and ``group`` (its top-level robot).
    """
    reports = [RobotReport(node_id=r + 1, key=str(r), num_examples=int(sum(c)), dds=data_distribution_score(c))
               for r, c in enumerate(counts)]
    ranking = rank_robots(reports, num_top=num_top, lambda_dds=lambda_dds, lambda_dqs=lambda_dqs)
    rows = []
    for r in sorted(ranking.robots, key=lambda x: x.node_id):
        rows.append({"robot": f"R{r.node_id}", "samples": r.num_examples, "dds": r.dds, "dqs": r.dqs,
                     "importance": r.importance, "rank": r.rank + 1, "tier": r.tier, "group": f"R{r.group}"})
    return rows


def format_ranking(rows: Sequence[dict[str, object]]) -> str:
    """The ranking as an aligned text table."""
    lines = [f"{'robot':<7}{'samples':>8}{'DDS':>8}{'DQS':>8}{'IS':>8}{'rank':>6}  {'tier':<5} group"]
    for row in rows:
        lines.append(f"{row['robot']:<7}{row['samples']:>8}{row['dds']:>8.3f}{row['dqs']:>8.3f}"
                     f"{row['importance']:>8.3f}{row['rank']:>6}  {row['tier']:<5} {row['group']}")
    return "\n".join(lines)


def _sample_files(source: Path) -> dict[str, list[Path]]:
    """Every sample's files in a Cornell-layout folder, by sample id."""
    files: dict[str, list[Path]] = {}
    for rgb in sorted(source.rglob("pcd*r.png")):
        if "backgrounds" in rgb.relative_to(source).parts[:-1]:
            continue
        sample_id = rgb.name[: -len("r.png")]
        files[sample_id] = [rgb.parent / f"{sample_id}{s}" for s in _SAMPLE_SUFFIXES
                            if (rgb.parent / f"{sample_id}{s}").is_file()]
    return files


def _z_lines(source: Path) -> dict[str, list[str]]:
    """Lines of ``source/z.txt`` by sample id (``pcdXXXX``), to keep object ids in each folder."""
    path = source / "z.txt"
    lines: dict[str, list[str]] = {}
    if path.is_file():
        for line in path.read_text().splitlines():
            fields = line.split()
            if fields:
                lines.setdefault(f"pcd{fields[0]}", []).append(line)
    return lines


def _write_folder(folder: Path, sample_ids: Sequence[str], labels: Sequence[str], source: Path,
                  files: dict[str, list[Path]], z_lines: dict[str, list[str]], copy: bool) -> None:
    folder.mkdir(parents=True)
    for sample_id in sample_ids:
        if sample_id not in files:
            raise FileNotFoundError(f"sample {sample_id}: no {sample_id}r.png under {source}")
        for path in files[sample_id]:
            target = folder / path.relative_to(source)
            target.parent.mkdir(parents=True, exist_ok=True)
            if copy:
                shutil.copy2(path, target)
            else:
                os.symlink(path.resolve(), target)
    write_categories_csv(folder / "categories.csv", dict(zip(sample_ids, labels, strict=True)))
    kept = [line for s in sample_ids for line in z_lines.get(s, [])]
    if kept:
        (folder / "z.txt").write_text("\n".join(kept) + "\n")


def write_robot_folders(view: PartitionView, out: Path, copy: bool = False,
                        parameters: dict[str, object] | None = None,
                        ranking: Sequence[dict[str, object]] | None = None) -> list[Path]:
    """Write one Cornell-layout folder per robot and ``test/`` (see the module docstring).

    Returns the robot folders, R1 first. ``out`` must not exist or be empty.

    Raises
    ------
    FileExistsError
        ``out`` exists and is not empty.
    ValueError
        The dataset is not in Cornell's layout (Jacquard).
    """
    out = Path(out).expanduser()
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"--out {out} exists and is not empty")
    files = _sample_files(view.source)
    if not files:
        raise ArgumentError(f"{view.source}: no Cornell-layout images (pcdXXXXr.png); --out writes Cornell "
                            "layout only (synthetic and Cornell datasets)")
    z_lines = _z_lines(view.source)
    folders = []
    for r, part in enumerate(view.parts):
        folder = out / f"robot-{r + 1}"
        _write_folder(folder, [view.train_ids[i] for i in part], [view.labels[i] for i in part], view.source,
                      files, z_lines, copy)
        folders.append(folder)
    _write_folder(out / "test", view.test_ids, view.test_labels, view.source, files, z_lines, copy)
    manifest = {
        "source": str(view.source),
        "parameters": parameters or {},
        "classes": list(view.classes),
        "robots": {f"robot-{r + 1}": [view.train_ids[i] for i in part] for r, part in enumerate(view.parts)},
        "test": view.test_ids,
        "ranking": list(ranking or []),
    }
    (out / "partition.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return folders


def _check_folder(folder: Path, expected: int) -> None:
    """Read a written folder back with the Cornell reader and its categories file."""
    records = read_cornell(folder)
    mapping = read_categories_csv(folder / "categories.csv")
    if len(records) != expected or {r.sample_id for r in records} != set(mapping):
        raise RuntimeError(f"{folder}: read back {len(records)} samples / {len(mapping)} categories, "
                           f"expected {expected}")


def configure_parser(parser: argparse.ArgumentParser) -> None:
    """``mtf-grasp partition``: the run's own settings decide the split, as they do for its robots."""
    add_run_config_option(parser)
    add_setting_options(parser, _SETTING_FLAGS)
    parser.add_argument("--num-robots", type=int, default=7, help="robots n (default 7)")
    parser.add_argument("--out", type=Path, default=None, metavar="DIR",
                        help="write one Cornell-layout folder per robot and test/ for the server")
    parser.add_argument("--copy", action="store_true", help="copy the files instead of symlinking them")


def run(args: argparse.Namespace) -> int:
    """Print the table and ranking; optionally write the folders."""
    settings = settings_from_args(args, _SETTING_FLAGS)
    if args.num_robots < 1:
        raise ArgumentError(f"--num-robots must be >= 1, got {args.num_robots}")
    settings.check_num_robots(args.num_robots)  # before the dataset is read
    view = compute_partition(settings, args.num_robots)
    skew = {"quantity": f"beta={settings.beta:g}, j={settings.num_top}", "class": f"alpha={settings.alpha:g}",
            "iid": "iid"}
    print(f"{settings.partitioning} partitioning ({skew[settings.partitioning]}), {args.num_robots} robots, "
          f"seed {settings.seed}: {len(view.labels)} training samples, {len(view.test_ids)} test samples "
          f"({view.source})")
    print(format_partition_table(view.labels, view.parts, view.classes))
    rows = ranking_rows(view.class_counts, settings.num_top, settings.lambda_dds, settings.lambda_dqs)
    print(f"\nMTF-Grasp ranking (lambda_DDS={settings.lambda_dds:g}, lambda_DQS={settings.lambda_dqs:g}, "
          f"j={settings.num_top}):")
    print(format_ranking(rows))
    if args.out is not None:
        parameters = {"num-robots": args.num_robots, **{k: v for k, v in settings.to_run_config().items() if k in (
            "partitioning", "beta", "alpha", "num-top", "dataset", "split", "test-fraction", "seed")}}
        folders = write_robot_folders(view, args.out, copy=args.copy, parameters=parameters, ranking=rows)
        for folder, part in zip(folders, view.parts, strict=True):
            _check_folder(folder, len(part))
        _check_folder(Path(args.out) / "test", len(view.test_ids))
        print(f"\nwrote {len(folders)} robot folders and test/ under {args.out} "
              f"(a SuperNode: --node-config 'data-dir=\"{Path(args.out).resolve() / 'robot-1'}\"')")
    return 0

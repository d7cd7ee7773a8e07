"""``mtf-grasp check-data DIR``: whether a dataset folder is readable, and its grasps drawn.

The folder is read with the readers a run uses (:mod:`mtf_grasp_app.data.cornell`, ``jacquard``,
``folder``), sample by sample, so that every problem is listed, not only the first:

* each sample's annotations (a line that is not numbers, an incomplete rectangle, a missing or
  doubled depth or grasp file);
* its pixels, as :func:`~mtf_grasp_app.data.images.load_rgbd` reads them: an RGB or depth file that
  does not decode, a depth of another size than its RGB image, no valid depth pixel, a depth PNG that
  is not 16-bit, and a depth whose median lies outside ``0.05 .. 20`` m (millimetres saved where metres
  belong, or the other way round);
* the categories, as ``load_data`` assigns them (``--categories``, else ``DIR/categories.csv``, ...).

Each problem is printed as ``file:line: what is wrong`` (``file: ...`` where no line applies); what the
readers only warn about (rectangles left out, a sample without a usable grasp, a file without its image)
follows as ``warning: ...``. The exit status is 2 when there is a problem, else 0, after a summary.

``--draw N --out OUT`` writes the first N readable samples as ``OUT/<sample>.png``: the RGB crop the
network sees (Cornell and robot folders: ``--crop-size`` around the grasps; Jacquard: the whole image)
with the grasp rectangles in green, as ``mtf-grasp predict`` draws them
(:func:`~mtf_grasp_app.commands.overlays.draw_prediction`), beside the same crop of the depth (its range
stretched to grey levels), so that a depth shifted against its RGB image shows.

The layout is found from the file names (``pcdXXXXr.png``: Cornell, ``<k>_<id>_RGB.png``: Jacquard,
``<name>_rgb.png``: a robot folder) unless ``--dataset`` names it.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import logging
import re
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from mtf_grasp_app.commands.overlays import Prediction, draw_prediction
from mtf_grasp_app.data.categories import object_ids_from_z_txt
from mtf_grasp_app.data.cornell import find_cornell_images, read_cornell_sample
from mtf_grasp_app.data.folder import find_folder_images, read_folder_sample
from mtf_grasp_app.data.images import depth_from_pointcloud, read_depth, read_rgb
from mtf_grasp_app.data.jacquard import find_jacquard_views, read_jacquard_view
from mtf_grasp_app.data.loading import dataset_categories
from mtf_grasp_app.data.preprocess import crop_image, crop_window
from mtf_grasp_app.data.samples import SampleFiles
from mtf_grasp_app.data.walk import walk_files
from mtf_grasp_app.errors import DataError
from mtf_grasp_app.settings import RunSettings

__all__ = ["CHECKED_DATASETS", "DEPTH_RANGE_M", "CheckReport", "Problem", "check_folder", "configure_parser",
           "draw_samples", "guess_dataset", "run"]

#: The layouts ``check-data`` reads (the built-in synthetic set is in Cornell's layout).
CHECKED_DATASETS = ("cornell", "jacquard", "folder")
#: Median depth (metres) a grasping camera sees; outside it, the unit is most likely wrong.
DEPTH_RANGE_M = (0.05, 20.0)
#: Exit status when a problem was found.
EXIT_PROBLEMS = 2

_LAYOUT_NAMES = {"cornell": re.compile(r"^pcd\d{4}r\.png$"), "jacquard": re.compile(r"^\d+_.+_RGB\.png$"),
                 "folder": re.compile(r"^.+_rgb\.png$")}
_DATA_LOGGER = "mtf_grasp_app.data"
# One sample found by a reader: its id, the file it was found by, and how to read its record.
_Candidate = tuple[str, Path, Callable[[], SampleFiles | None]]


@dataclass(frozen=True)
class Problem:
    """One thing wrong with a file: the file, and the message (the readers' own, which give the line)."""

    path: Path
    message: str

    def __str__(self) -> str:
        """The message where it starts with a file (``file:line: ...``: the reader's), else ``file: message``."""
        head = self.message.split(":", 1)[0]
        named = head == str(self.path) or (bool(head) and Path(head).exists())
        return self.message if named else f"{self.path}: {self.message}"


@dataclass
class CheckReport:
    """What :func:`check_folder` found.

    Attributes
    ----------
    dataset, root
        The layout read and the folder.
    found : int
        Images the reader found.
    records : list of SampleFiles
        The samples whose annotations and pixels are readable, in the reader's order.
    problems : list of Problem
        What stops a run from reading the folder.
    warnings : list of str
        What the readers leave out with a warning.
    categories : str
        Where the categories come from ("object ids" without a categories file), "" when unread.
    """

    dataset: str
    root: Path
    found: int = 0
    records: list[SampleFiles] = field(default_factory=list)
    problems: list[Problem] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    categories: str = ""

    @property
    def rectangles(self) -> int:
        """Grasp rectangles of the readable samples."""
        return sum(len(record.grasps) for record in self.records)


class _Collect(logging.Handler):
    """Keeps the readers' warnings (their messages name the file and line)."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())


@contextmanager
def _reader_warnings() -> Iterator[list[str]]:
    """The data layer's warnings while the block runs, collected instead of printed."""
    logger = logging.getLogger(_DATA_LOGGER)
    handler = _Collect()
    propagate = logger.propagate
    logger.addHandler(handler)
    logger.propagate = False
    try:
        yield handler.messages
    finally:
        logger.removeHandler(handler)
        logger.propagate = propagate


def guess_dataset(root: Path) -> str:
    """The layout of ``root`` from its image names: ``"cornell"``, ``"jacquard"`` or ``"folder"``.

    Raises
    ------
    DataError
        No image of any of them, or images of more than one (then ``--dataset`` must choose).
    """
    names = [path.name for path in walk_files(root)]
    kinds = [kind for kind, pattern in _LAYOUT_NAMES.items() if any(pattern.match(name) for name in names)]
    if not kinds:
        raise DataError(f"{root}: no pcdXXXXr.png (Cornell), <k>_<id>_RGB.png (Jacquard) or <name>_rgb.png "
                         f"(robot folder) found")
    if len(kinds) > 1:
        raise DataError(f"{root}: holds images of the {' and '.join(kinds)} layouts; choose one with --dataset")
    return kinds[0]


def _candidates(dataset: str, root: Path, problems: list[Problem]) -> list[_Candidate]:
    """The samples the dataset's reader finds under ``root``, each with how to read it."""
    if dataset == "cornell":
        object_ids: dict[str, str] = {}
        if (root / "z.txt").is_file():
            try:
                object_ids = object_ids_from_z_txt(root / "z.txt")
            except (ValueError, OSError) as error:
                problems.append(Problem(root / "z.txt", str(error)))
        return [(sample_id, rgb, functools.partial(read_cornell_sample, sample_id, rgb, object_ids))
                for sample_id, rgb in find_cornell_images(root).items()]
    if dataset == "jacquard":
        return [(f"{view}_{object_id}", grasps, functools.partial(read_jacquard_view, grasps, view, object_id))
                for grasps, view, object_id in find_jacquard_views(root)]
    return [(sample_id, rgb, functools.partial(read_folder_sample, sample_id, rgb, root))
            for sample_id, rgb in find_folder_images(root).items()]


def _unit_hint(path: Path, median: float) -> str:
    if path.suffix.lower() == ".png":
        return "a 16-bit depth PNG holds millimetres" + ("; were metres saved?" if median < DEPTH_RANGE_M[0] else "")
    return "a float depth file holds metres" + ("; were millimetres saved?" if median > DEPTH_RANGE_M[1] else "")


def _pixel_problems(record: SampleFiles) -> list[Problem]:
    """The sample's pixels read as a run reads them: what does not decode, fit or look like metres."""
    try:
        rgb = read_rgb(record.rgb_path)
    except (ValueError, OSError) as error:
        return [Problem(record.rgb_path, str(error))]
    depth_file = record.depth_path if record.depth_path is not None else record.pointcloud_path
    if depth_file is None:
        return [Problem(record.rgb_path, f"sample {record.sample_id}: no depth file")]
    try:
        if record.depth_path is not None:
            depth = read_depth(record.depth_path)
        else:
            depth = depth_from_pointcloud(depth_file, shape=rgb.shape[:2])
    except (ValueError, OSError) as error:
        return [Problem(depth_file, str(error))]
    if depth.shape != rgb.shape[:2]:
        return [Problem(depth_file, f"depth is {depth.shape[1]}x{depth.shape[0]} but its RGB image "
                                    f"{record.rgb_path.name} is {rgb.shape[1]}x{rgb.shape[0]}")]
    median = float(np.median(depth))
    low, high = DEPTH_RANGE_M
    if not low <= median <= high:
        return [Problem(depth_file, f"median depth {median:.4g} m, outside the {low:g}..{high:g} m a grasping camera "
                                    f"sees: {_unit_hint(depth_file, median)}")]
    return []


def check_folder(root: Path, dataset: str | None = None, categories: str = "") -> CheckReport:
    """Read ``root`` as a run would, sample by sample, and list every problem and warning.

    Parameters
    ----------
    root : Path
        The dataset folder.
    dataset : {"cornell", "jacquard", "folder"}, optional
        Its layout; None: :func:`guess_dataset`.
    categories : str
        A categories file, as run config ``categories``; empty: the folder's own, as ``load_data`` looks.
    """
    if dataset is not None and dataset not in CHECKED_DATASETS:
        raise ValueError(f"dataset {dataset!r}: expected one of {', '.join(CHECKED_DATASETS)}")
    root = Path(root)
    report = CheckReport(dataset or "", root)
    if not root.is_dir():
        report.problems.append(Problem(root, "no such folder"))
        return report
    with _reader_warnings() as warnings:
        try:
            report.dataset = dataset or guess_dataset(root)
            candidates = _candidates(report.dataset, root, report.problems)
        except (ValueError, OSError) as error:
            report.problems.append(Problem(root, str(error)))
            candidates = []
        report.found = len(candidates)
        for _, found_by, read in candidates:
            try:
                record = read()
            except (ValueError, OSError) as error:
                report.problems.append(Problem(found_by, str(error)))
                continue
            if record is None:
                continue  # no usable grasp: the reader warned
            pixels = _pixel_problems(record)
            report.problems.extend(pixels)
            if not pixels:
                report.records.append(record)
        if candidates and not report.records:
            report.problems.append(Problem(root, f"none of its {len(candidates)} images is readable with a usable "
                                                 "grasp: a run reads no sample from it"))
        if report.records:
            spec = dataclasses.replace(RunSettings().data, dataset=report.dataset, data_dir=str(root),
                                       categories=categories)
            try:
                report.categories = dataset_categories(spec, report.records, root)[1]
            except (ValueError, OSError) as error:
                report.problems.append(Problem(Path(categories) if categories else root, str(error)))
    report.warnings = warnings
    return report


def _depth_picture(depth: np.ndarray, crop: tuple[int, int, int]) -> np.ndarray:
    """The depth crop as a grey RGB picture, its own range stretched (near = bright; the grasps show in green)."""
    window = crop_image(depth, *crop)
    low, high = np.percentile(window, [1, 99])
    grey = (np.clip((high - window) / max(float(high - low), 1e-6), 0.0, 1.0) * 255).astype(np.uint8)
    return np.ascontiguousarray(np.repeat(grey[:, :, None], 3, axis=2))


def draw_samples(records: list[SampleFiles], out: Path, crop_size: int | None) -> list[Path]:
    """Draw each record's grasps on its RGB and depth crop (see the module docstring); return the files written.

    Raises
    ------
    ValueError
        A picture could not be written.
    """
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for record in records:
        rgb = read_rgb(record.rgb_path)
        depth = (read_depth(record.depth_path) if record.depth_path is not None
                 else depth_from_pointcloud(record.pointcloud_path, shape=rgb.shape[:2]))
        centre = np.asarray(record.grasps, dtype=np.float64).reshape(-1, 2).mean(axis=0)
        crop = crop_window(rgb.shape[:2], (float(centre[0]), float(centre[1])), crop_size)
        # No model: the annotations alone, on the crop at its original resolution (scale 1).
        shown = Prediction(None, None, None, crop, (float(crop[0]), float(crop[1]), 1.0), record.grasps, None)
        canvas = np.hstack([draw_prediction(rgb, shown), draw_prediction(_depth_picture(depth, crop), shown)])
        path = out / f"{record.sample_id}.png"
        if not cv2.imwrite(str(path), canvas[:, :, ::-1]):
            raise ValueError(f"could not write {path}")
        written.append(path)
    return written


def configure_parser(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``mtf-grasp check-data``."""
    parser.add_argument("folder", type=Path, metavar="DIR", help="the dataset folder")
    parser.add_argument("--dataset", choices=CHECKED_DATASETS, default=None,
                        help="its layout (default: found from the image names)")
    parser.add_argument("--categories", default="",
                        help="categories file, as run config categories (default: the folder's categories.csv, "
                             "and Cornell's z.txt)")
    parser.add_argument("--draw", type=int, default=0, metavar="N",
                        help="draw the grasps of the first N readable samples (needs --out)")
    parser.add_argument("--out", type=Path, default=None, help="folder for the --draw pictures")
    parser.add_argument("--crop-size", type=int, default=None,
                        help=f"crop drawn around the grasps (default: run config crop-size, "
                             f"{RunSettings().crop_size}; Jacquard: the whole image; 0: the whole image)")


def _crop_size(args: argparse.Namespace, dataset: str) -> int | None:
    if args.crop_size is not None:
        return args.crop_size or None
    return None if dataset == "jacquard" else RunSettings().crop_size


def run(args: argparse.Namespace) -> int:
    """Run ``mtf-grasp check-data``; 2 when the folder has a problem (or the arguments do), else 0."""
    if args.draw < 0 or (args.draw and args.out is None) or (args.crop_size is not None and args.crop_size < 0):
        print("mtf-grasp check-data: --draw N needs N >= 0 and --out OUT; --crop-size must be >= 0")
        return EXIT_PROBLEMS
    report = check_folder(args.folder, args.dataset, args.categories)
    for problem in report.problems:
        print(problem)
    for warning in report.warnings:
        print(f"warning: {warning}")
    layout = report.dataset or "unknown"
    left_out = report.found - len(report.records)
    print(f"{args.folder} ({layout} layout): {report.found} images found, {len(report.records)} readable "
          f"({left_out} left out or with problems), {report.rectangles} grasp rectangles, categories from "
          f"{report.categories or '-'}; {len(report.problems)} problem(s), {len(report.warnings)} warning(s)")
    if args.draw and report.records:
        written = draw_samples(report.records[:args.draw], args.out, _crop_size(args, report.dataset))
        print(f"drew {len(written)} sample(s) in {args.out}")
    return EXIT_PROBLEMS if report.problems else 0

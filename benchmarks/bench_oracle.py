"""The label ceiling of a dataset: what a perfect model would score.

Each image's ground-truth rectangles are rendered into the four target maps a model is trained
on (:func:`mtf_grasp_app.grasp.targets.render_targets`, at the training resolution), decoded
exactly as a model's output is (:func:`mtf_grasp_app.grasp.decode.decode_grasps`) and scored with
the rectangle metric (:func:`mtf_grasp_app.grasp.training.oracle_accuracy`). Every image a
correct pipeline loses here is lost between an annotation and its score, not by a model. For
each failure it names the ground truth nearest the decoded grasp and why it failed (no peak, the
angle, or the IoU; with the IoU, whether the rectangle's opening was clipped by the width
normalisation or its jaw is more than twice the decoded jaw of half the opening).

``--candidates`` adds a second, stricter ceiling for the built-in synthetic set: that of a model
which sees only the image. The generator labels, in each view, a random subset of the object's
grasp candidates (at least half of them, ``synthetic/scene.py::_view_grasps``), so no model can
know which of two equally good candidates is labelled. The views are generated again in memory
(seed 0, about a minute of CPU), recording each view's whole candidate pool; for every candidate
the chance that it matches a labelled rectangle is estimated over 400 redraws of the subset by the
generator's rule, and the best candidate's chance, averaged over the images, is the expected
ceiling (it also prints how the best candidate scores against the labels actually drawn). It is
a lower bound of the image-only ceiling: only whole candidates are tried as predictions.

``--pool-score CSV …`` scores a model's top grasps, the per-image CSVs of ``mtf-grasp evaluate`` on the
built-in set, against each view's labels plus its object's whole candidate pool (the labels are the drawn
candidates, moved a little as annotators' rectangles are): how many of the model's failures are grasps the
generator could have labelled in that view but did not draw; and against those plus every look-alike grasp
(``synthetic/scene.py::look_alike_grasps``: the candidates slid along the straight part they close across,
turned around the loop or round rim they cross, where the image shows the part alike), how many are grasps
the image cannot tell from a candidate. It first checks that every CSV row's verdict comes out again against
the view's own labels (the rows are matched to the regenerated views by sample id). For scale it scores a
grasp that ignores the image the same three ways, and it prints how the failures lie to the nearest label of
their angle (along its closing axis, across its jaw). ``--data-dir DIR`` scores CSVs of another synthetic set
instead (regenerated from its ``synthetic.json``); ``--draw PNG`` pictures up to 8 top grasps that only a
look-alike grasp matches.

Usage::

    python benchmarks/bench_oracle.py                          # built-in synthetic set, 32 and 96 px
    python benchmarks/bench_oracle.py --dataset cornell --data-dir ../shared/data/cornell --split all
    python benchmarks/bench_oracle.py --sizes --candidates     # only the image-only ceiling
    python benchmarks/bench_oracle.py --sizes --pool-score EV/per-image.csv   # a model against pools, look-alikes
    python benchmarks/bench_oracle.py --sizes --data-dir /tmp/synth-val-s11 --pool-score EV-new/per-image.csv

``--synthetic-version V`` picks the built-in set's labels (default: the run config's default, 3); the figures
docs/pipeline.md gives for version 1 are rerun with ``--synthetic-version 1``.
"""

from __future__ import annotations

import argparse
import collections
import csv
import dataclasses
import functools
import math
import statistics
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout, uninstalled

from mtf_grasp_app.data.categories import PAPER_CLASS_COUNTS  # noqa: E402
from mtf_grasp_app.data.dataset import GraspDataset  # noqa: E402
from mtf_grasp_app.data.loading import load_data  # noqa: E402
from mtf_grasp_app.data.splits import image_wise_split  # noqa: E402
from mtf_grasp_app.data.synthetic.scene import DEFAULT_GENERATOR_VERSION, GENERATOR_VERSIONS  # noqa: E402
from mtf_grasp_app.data.synthetic.writer import read_synthetic_metadata  # noqa: E402
from mtf_grasp_app.grasp.decode import JAW_FRACTION, decode_grasps  # noqa: E402
from mtf_grasp_app.grasp.geometry import Grasp  # noqa: E402
from mtf_grasp_app.grasp.metric import angle_difference, is_grasp_success, rectangle_iou  # noqa: E402
from mtf_grasp_app.grasp.targets import render_targets, width_scale  # noqa: E402
from mtf_grasp_app.grasp.training import oracle_accuracy  # noqa: E402
from mtf_grasp_app.settings import RunSettings  # noqa: E402


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", default="synthetic", help="synthetic (default), cornell or jacquard")
    parser.add_argument("--data-dir", default="", help="dataset folder (default: the built-in synthetic set)")
    parser.add_argument("--synthetic-version", type=int, choices=GENERATOR_VERSIONS, default=DEFAULT_GENERATOR_VERSION,
                        help=f"labels of the built-in set (default {DEFAULT_GENERATOR_VERSION})")
    parser.add_argument("--sizes", type=int, nargs="*", default=[32, 96], help="model input sizes")
    parser.add_argument("--candidates", action="store_true",
                        help="also the image-only ceiling of the built-in synthetic set (regenerates it in memory)")
    parser.add_argument("--pool-score", type=Path, nargs="+", default=[], metavar="CSV",
                        help="score these per-image CSVs of `mtf-grasp evaluate` against whole pools and every "
                             "look-alike grasp (the built-in set's, or with --data-dir that synthetic set's)")
    parser.add_argument("--draw", type=Path, metavar="PNG",
                        help="with --pool-score: write a picture of up to 8 top grasps only a look-alike grasp matches")
    parser.add_argument("--split", choices=("test", "train", "all"), default="all",
                        help="which part of the run's split (default: both, each printed)")
    args = parser.parse_args(argv)
    if args.draw is not None and not args.pool_score:
        parser.error("--draw draws what --pool-score scores: give --pool-score CSV too")
    return args


def failure_kind(truths: np.ndarray, size: int) -> str | None:
    """None for a success, else why the top-1 decoded target fails against ``truths`` ``(k, 4, 2)``."""
    decoded = decode_grasps(render_targets(truths, size))
    if not decoded:
        return "no peak"
    grasp = decoded[0]
    if is_grasp_success(grasp, truths):
        return None
    nearest = min((Grasp.from_corners(t) for t in truths), key=lambda t: math.hypot(t.x - grasp.x, t.y - grasp.y))
    if angle_difference(grasp.angle, nearest.angle) > math.radians(30):
        return "angle"
    if nearest.length > width_scale(size):
        return "IoU, opening clipped"
    if nearest.width > 2 * JAW_FRACTION * nearest.length:
        return "IoU, jaw > 2x decoded jaw"
    return "IoU, other"


def _corners(grasps: list[Grasp]) -> np.ndarray:
    return np.stack([g.corners() for g in grasps]) if grasps else np.zeros((0, 4, 2))


@dataclasses.dataclass(frozen=True)
class ViewPool:
    """One regenerated view of a synthetic set: its labels and what it could have labelled, in image pixels."""

    sample_id: str
    description: str  # the object's, as in z.txt
    positives: np.ndarray  # (k, 4, 2): the view's labels, as in its cpos.txt
    pool: list[Grasp]  # its object's whole candidate pool
    look_alikes: list[Grasp]  # grasps the image cannot tell from a candidate (scene.look_alike_grasps)

    @functools.cached_property
    def labellings(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Corners ``(k, 4, 2)`` of :data:`LABELLINGS`: the labels, with the pool, with the look-alikes too."""
        with_pool = np.concatenate([self.positives, _corners(self.pool)])
        return self.positives, with_pool, np.concatenate([with_pool, _corners(self.look_alikes)])


def candidate_pools(seed: int = 0, class_counts: Sequence[int] = PAPER_CLASS_COUNTS,
                    version: int = DEFAULT_GENERATOR_VERSION) -> list[ViewPool]:
    """Every view of a synthetic set (default: the built-in one), with its objects' pools and look-alike grasps.

    Generates the views again (:func:`~mtf_grasp_app.data.synthetic.scene.iter_synthetic_views`,
    the same draws as the files), recording the object the generator's private ``_view_grasps``
    chose from and the pose ``_choose_pose`` placed it with.
    """
    from mtf_grasp_app.data.synthetic import scene

    current: dict[str, object] = {}
    view_grasps, choose_pose = scene._view_grasps, scene._choose_pose

    def recording_view_grasps(model, rng):  # noqa: ANN001, ANN202 - the generator's private signature
        current["model"] = model
        return view_grasps(model, rng)

    def recording_choose_pose(model, grasps, rng):  # noqa: ANN001, ANN202
        current["pose"] = choose_pose(model, grasps, rng)
        return current["pose"]

    views = []
    scene._view_grasps, scene._choose_pose = recording_view_grasps, recording_choose_pose
    try:
        for view in scene.iter_synthetic_views(seed, class_counts, version):
            pose, model = current["pose"], current["model"]
            views.append(ViewPool(view.sample_id, view.description, view.positives,
                                  [pose.grasp(g) for g in model.grasps],
                                  [pose.grasp(g) for g in scene.look_alike_grasps(model)]))
    finally:
        scene._view_grasps, scene._choose_pose = view_grasps, choose_pose
    return views


def candidate_ceiling(pool: list[Grasp], labelled: np.ndarray, rng: np.random.Generator,
                      draws: int = 400) -> tuple[float, bool]:
    """The best candidate's chance of matching a label under the generator's subset rule, and its result."""
    def as_prediction(g: Grasp) -> Grasp:  # what decoding would give for it: jaw half the opening
        return Grasp(g.x, g.y, g.angle, g.length, JAW_FRACTION * g.length)

    size = len(pool)
    corners = np.stack([g.corners() for g in pool])
    hits = np.array([[is_grasp_success(as_prediction(c), corners[j][None]) for j in range(size)] for c in pool])
    chance = np.zeros(size)
    for _ in range(draws):  # the rule of synthetic/scene.py::_view_grasps
        shown = rng.choice(size, size=int(rng.integers(max(3, size // 2), min(10, size) + 1)), replace=False)
        chance += hits[:, shown].any(axis=1)
    best = int(np.argmax(chance))
    return float(chance[best] / draws), is_grasp_success(as_prediction(pool[best]), labelled)


def print_candidate_ceiling(version: int = DEFAULT_GENERATOR_VERSION) -> None:
    base = RunSettings().data
    views = candidate_pools(seed=0, version=version)
    rng = np.random.default_rng(0)
    results = [candidate_ceiling(view.pool, view.positives, rng) for view in views]
    chance = np.array([r[0] for r in results])
    realised = np.array([r[1] for r in results], dtype=float)
    train, test = image_wise_split(len(views), base.test_fraction, base.seed)
    print("image-only ceiling (best candidate of the object's pool, the labelled subset unknown):")
    for name, rows in (("test", test), ("train", train), ("all", np.arange(len(views)))):
        print(f"  {name:>5} {len(rows):>4} images: expected {chance[rows].mean():.1%}, "
              f"against the labels drawn {realised[rows].mean():.1%}")


def predicted_grasp(row: dict[str, str]) -> Grasp | None:
    """The top grasp of one row of evaluate's per-image CSV (original image pixels), or None."""
    if not row["x"]:
        return None
    return Grasp(float(row["x"]), float(row["y"]), math.radians(float(row["angle_deg"])),
                 float(row["opening"]), float(row["jaw"]))


#: The three labellings a top grasp is scored against, in :attr:`ViewPool.labellings` order.
LABELLINGS = ("labels", "pools", "look-alikes")


def labelling_hits(grasp: Grasp | None, view: ViewPool) -> collections.Counter[str]:
    """Whether ``grasp`` succeeds against each of the view's :data:`LABELLINGS` (none when there is no grasp)."""
    if grasp is None:
        return collections.Counter()
    return collections.Counter({name: is_grasp_success(grasp, corners)
                                for name, corners in zip(LABELLINGS, view.labellings, strict=True)})


def fixed_grasp(view: ViewPool) -> Grasp:
    """A grasp that ignores the image, for scale: horizontal, at the mean centre of the view's labels (about
    where the crop centres), opening their median."""
    labels = [Grasp.from_corners(corners) for corners in view.positives]
    opening = float(np.median([g.length for g in labels]))
    return Grasp(float(np.mean([g.x for g in labels])), float(np.mean([g.y for g in labels])), 0.0, opening,
                 JAW_FRACTION * opening)


def _shares(counts: collections.Counter[str], count: int) -> str:
    return ", ".join(f"{name} {counts[name]} ({counts[name] / count:.1%})" for name in LABELLINGS)


#: Colours of --draw (BGR): labels, look-alike grasps, the model's top grasp.
_LABEL_BGR, _LOOK_ALIKE_BGR, _TOP_BGR = (0, 200, 0), (255, 160, 0), (0, 0, 230)


def draw_look_alike_hit(rgb_path: Path, view: ViewPool, grasp: Grasp, side: int = 224) -> np.ndarray:
    """A ``side`` px square of the image around ``grasp``: labels green, look-alikes blue, the grasp red."""
    import cv2

    image = cv2.imread(str(rgb_path), cv2.IMREAD_COLOR)
    if image is None:
        raise SystemExit(f"--draw: cannot read {rgb_path}")
    for corners in _corners(view.look_alikes):
        cv2.polylines(image, [np.round(corners).astype(np.int32)], True, _LOOK_ALIKE_BGR, 1, cv2.LINE_AA)
    for corners in view.positives:
        cv2.polylines(image, [np.round(corners).astype(np.int32)], True, _LABEL_BGR, 2, cv2.LINE_AA)
    cv2.polylines(image, [np.round(grasp.corners()).astype(np.int32)], True, _TOP_BGR, 2, cv2.LINE_AA)
    padded = cv2.copyMakeBorder(image, side, side, side, side, cv2.BORDER_CONSTANT)
    x, y = int(round(grasp.x)) + side // 2, int(round(grasp.y)) + side // 2
    tile = np.ascontiguousarray(padded[y:y + side, x:x + side])
    cv2.putText(tile, f"{view.sample_id} {view.description}"[:30], (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.42,
                (255, 255, 255), 1, cv2.LINE_AA)
    return tile


def write_montage(tiles: list[np.ndarray], path: Path, columns: int = 4) -> None:
    """The tiles in rows of ``columns`` (the last row filled with black), as one PNG."""
    import cv2

    if not tiles:
        print(f"--draw: no top grasp that only a look-alike grasp matches; {path} not written")
        return
    blank = np.zeros_like(tiles[0])
    rows = [tiles[i:i + columns] for i in range(0, len(tiles), columns)]
    rows[-1] = rows[-1] + [blank] * (columns - len(rows[-1]))
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.vstack([np.hstack(row) for row in rows]))
    print(f"--draw: wrote {path} ({len(tiles)} top grasps that only a look-alike grasp matches)")


def slide_from_label(grasp: Grasp, labels: np.ndarray) -> tuple[float, float, float] | None:
    """How a failed top grasp lies to the label within 30° of its angle that it overlaps most.

    Returns the IoU and the centres' offset along the label's closing axis (a fraction of its
    opening) and across it (a fraction of its jaw); None when no label is within 30°.
    """
    best: tuple[float, Grasp] | None = None
    for corners in labels:
        label = Grasp.from_corners(corners)
        if angle_difference(grasp.angle, label.angle) <= math.radians(30):
            iou = rectangle_iou(grasp, corners)
            if best is None or iou > best[0]:
                best = (iou, label)
    if best is None:
        return None
    iou, label = best
    dx, dy = grasp.x - label.x, grasp.y - label.y
    along = abs(dx * math.cos(label.angle) - dy * math.sin(label.angle))
    across = abs(dx * math.sin(label.angle) + dy * math.cos(label.angle))
    return iou, along / label.length, across / label.width


def print_slides(slides: list[tuple[float, float, float]], failures_with_grasp: int) -> None:
    """One line: how the failures with a grasp lie to the nearest label of their angle (medians)."""
    if not slides:
        print(f"    of {failures_with_grasp} failures with a grasp, none within 30° of a label")
        return
    iou, along, across = (statistics.median(values) for values in zip(*slides, strict=True))
    print(f"    of {failures_with_grasp} failures with a grasp, {len(slides)} within 30° of a label; to the one of "
          f"those they overlap most, medians: IoU {iou:.2f}, off along its closing axis {along:.2f} of its opening, "
          f"across it {across:.2f} of its jaw")


def print_pool_scores(csv_paths: list[Path], data_dir: str = "", draw: Path | None = None,
                      draw_count: int = 8, builtin_version: int = DEFAULT_GENERATOR_VERSION) -> None:
    """Each CSV's top grasps scored against the labels, the labels and whole pools, and every look-alike too.

    The CSVs are of the built-in set (of generator version ``builtin_version``), or of the synthetic set
    in ``data_dir`` (regenerated from its ``synthetic.json``). With ``draw``, a picture of the first
    ``draw_count`` top grasps that match a look-alike grasp but neither a label nor a candidate.
    """
    tiles: list[np.ndarray] = []
    seed, class_counts, version = 0, PAPER_CLASS_COUNTS, builtin_version
    try:
        if data_dir:
            seed, class_counts, version = read_synthetic_metadata(Path(data_dir))
    except ValueError as error:
        raise SystemExit(f"--pool-score: {error}") from None
    name = data_dir or "the built-in set"
    views = {view.sample_id: view for view in candidate_pools(seed, class_counts, version)}
    print(f"top grasps against each view's labels; with its object's whole candidate pool; and with every "
          f"look-alike grasp too ({name}: seed {seed}, generator version {version}, {len(views)} images):")
    totals, fixed_totals = collections.Counter(), collections.Counter()
    all_slides: list[tuple[float, float, float]] = []  # of the failures with a grasp near a label's angle
    images = all_failures = 0  # failures with a grasp
    for path in csv_paths:
        with path.open(newline="") as handle:
            reader = csv.DictReader(handle)
            missing = {"sample_id", "success", "x", "y", "angle_deg", "opening", "jaw"} - set(reader.fieldnames or ())
            if missing:
                raise SystemExit(f"{path}: not a per-image CSV of mtf-grasp evaluate (no {', '.join(sorted(missing))})")
            rows = list(reader)
        hits, fixed = collections.Counter(), collections.Counter()
        slides: list[tuple[float, float, float]] = []
        no_grasp = failures = 0
        for line, row in enumerate(rows, start=2):
            if row["sample_id"] not in views:
                raise SystemExit(f"{path}:{line}: {row['sample_id']!r} is not a view of {name} (seed {seed})")
            view = views[row["sample_id"]]
            grasp = predicted_grasp(row)
            row_hits = labelling_hits(grasp, view)
            if row_hits["labels"] != (row["success"] == "1"):
                raise SystemExit(f"{path}:{line}: the row's verdict ({row['success']}) does not come out again "
                                 f"against {row['sample_id']}'s labels: not a CSV of {name}?")
            hits += row_hits
            fixed += labelling_hits(fixed_grasp(view), view)
            if grasp is None:
                no_grasp += 1
                continue
            if draw is not None and row_hits["look-alikes"] and not row_hits["pools"] and len(tiles) < draw_count:
                tiles.append(draw_look_alike_hit(Path(row["file"]), view, grasp))
            if not row_hits["labels"]:
                failures += 1
                slide = slide_from_label(grasp, view.positives)
                if slide is not None:
                    slides.append(slide)
        count = len(rows)
        print(f"  {path}: {count} images, right against {_shares(hits, count)}; no grasp found {no_grasp}")
        print(f"    a fixed grasp on the same images (horizontal, at the labels' mean centre, their median opening): "
              f"{_shares(fixed, count)}")
        print_slides(slides, failures)
        totals += hits
        fixed_totals += fixed
        all_slides += slides
        images += count
        all_failures += failures
    if len(csv_paths) > 1:
        print(f"  all the CSVs together: {images} images, right against {_shares(totals, images)}")
        print(f"    the fixed grasp: {_shares(fixed_totals, images)}")
        print_slides(all_slides, all_failures)
    if draw is not None:
        write_montage(tiles, draw)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    base = dataclasses.replace(RunSettings().data, synthetic_version=args.synthetic_version)
    splits = ("test", "train") if args.split == "all" else (args.split,)
    print(f"label ceiling of {args.dataset} {args.data_dir or '(built-in set)'}, crop {base.crop_size}, "
          f"{base.split} split, test fraction {base.test_fraction}")
    print(f"{'size':>4}  {'split':>5}  {'images':>6}  {'oracle':>7}  failures")
    for size in args.sizes:
        data = load_data(dataclasses.replace(base, dataset=args.dataset, data_dir=args.data_dir, image_size=size))
        for name in splits:
            prepared = getattr(data, name)
            accuracy = oracle_accuracy(GraspDataset(prepared))
            kinds = collections.Counter(failure_kind(t, size) for t in prepared.grasps)
            kinds.pop(None, None)
            clipped = np.mean([np.linalg.norm(t[:, 1] - t[:, 0], axis=-1).max() > width_scale(size)
                               for t in prepared.grasps])
            print(f"{size:>4}  {name:>5}  {len(prepared):>6}  {accuracy:>7.1%}  {dict(kinds) or '-'}"
                  f"  (images with an opening > {width_scale(size):.0f} px, clipped: {clipped:.1%})")
    if args.candidates:
        print_candidate_ceiling(args.synthetic_version)
    if args.pool_score:
        print_pool_scores(args.pool_score, args.data_dir, args.draw, builtin_version=args.synthetic_version)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

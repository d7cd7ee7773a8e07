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
generator could have labelled in that view but did not draw. It first checks that every CSV row's verdict
comes out again against the view's own labels (the rows are matched to the regenerated views by sample id).

Usage::

    python benchmarks/bench_oracle.py                          # built-in synthetic set, 32 and 96 px
    python benchmarks/bench_oracle.py --dataset cornell --data-dir ../shared/data/cornell --split all
    python benchmarks/bench_oracle.py --sizes --candidates     # only the image-only ceiling
    python benchmarks/bench_oracle.py --sizes --pool-score EV/per-image.csv   # a model against whole pools
"""

from __future__ import annotations

import argparse
import collections
import csv
import dataclasses
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout, uninstalled

from mtf_grasp_app.data.dataset import GraspDataset  # noqa: E402
from mtf_grasp_app.data.loading import load_data  # noqa: E402
from mtf_grasp_app.data.splits import image_wise_split  # noqa: E402
from mtf_grasp_app.grasp.decode import JAW_FRACTION, decode_grasps  # noqa: E402
from mtf_grasp_app.grasp.geometry import Grasp  # noqa: E402
from mtf_grasp_app.grasp.metric import angle_difference, is_grasp_success  # noqa: E402
from mtf_grasp_app.grasp.targets import render_targets, width_scale  # noqa: E402
from mtf_grasp_app.grasp.training import oracle_accuracy  # noqa: E402
from mtf_grasp_app.settings import RunSettings  # noqa: E402


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", default="synthetic", help="synthetic (default), cornell or jacquard")
    parser.add_argument("--data-dir", default="", help="dataset folder (default: the built-in synthetic set)")
    parser.add_argument("--sizes", type=int, nargs="*", default=[32, 96], help="model input sizes")
    parser.add_argument("--candidates", action="store_true",
                        help="also the image-only ceiling of the built-in synthetic set (regenerates it in memory)")
    parser.add_argument("--pool-score", type=Path, nargs="+", default=[], metavar="CSV",
                        help="score these per-image CSVs of `mtf-grasp evaluate` (built-in set) against whole pools")
    parser.add_argument("--split", choices=("test", "train", "all"), default="all",
                        help="which part of the run's split (default: both, each printed)")
    return parser.parse_args(argv)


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


def candidate_pools(seed: int = 0) -> tuple[list[list[Grasp]], list[np.ndarray], list[str]]:
    """Every view of the built-in synthetic set: its object's whole candidate pool, its positives, its id.

    Generates the views again (:func:`~mtf_grasp_app.data.synthetic.scene.iter_synthetic_views`,
    the same draws as the files), recording what the generator's private ``_view_grasps`` chose
    from and the pose ``_choose_pose`` placed the object with.
    """
    from mtf_grasp_app.data.synthetic import scene

    current: dict[str, object] = {}
    view_grasps, choose_pose = scene._view_grasps, scene._choose_pose

    def recording_view_grasps(model, rng):  # noqa: ANN001, ANN202 - the generator's private signature
        current["pool"] = list(model.grasps)
        return view_grasps(model, rng)

    def recording_choose_pose(model, grasps, rng):  # noqa: ANN001, ANN202
        current["pose"] = choose_pose(model, grasps, rng)
        return current["pose"]

    pools, positives, sample_ids = [], [], []
    scene._view_grasps, scene._choose_pose = recording_view_grasps, recording_choose_pose
    try:
        for view in scene.iter_synthetic_views(seed):
            pose = current["pose"]
            pools.append([pose.grasp(g) for g in current["pool"]])
            positives.append(view.positives)
            sample_ids.append(view.sample_id)
    finally:
        scene._view_grasps, scene._choose_pose = view_grasps, choose_pose
    return pools, positives, sample_ids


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


def print_candidate_ceiling() -> None:
    base = RunSettings().data
    pools, positives, _ = candidate_pools(seed=0)
    rng = np.random.default_rng(0)
    results = [candidate_ceiling(pool, labelled, rng) for pool, labelled in zip(pools, positives, strict=True)]
    chance = np.array([r[0] for r in results])
    realised = np.array([r[1] for r in results], dtype=float)
    train, test = image_wise_split(len(pools), base.test_fraction, base.seed)
    print("image-only ceiling (best candidate of the object's pool, the labelled subset unknown):")
    for name, rows in (("test", test), ("train", train), ("all", np.arange(len(pools)))):
        print(f"  {name:>5} {len(rows):>4} images: expected {chance[rows].mean():.1%}, "
              f"against the labels drawn {realised[rows].mean():.1%}")


def predicted_grasp(row: dict[str, str]) -> Grasp | None:
    """The top grasp of one row of evaluate's per-image CSV (original image pixels), or None."""
    if not row["x"]:
        return None
    return Grasp(float(row["x"]), float(row["y"]), math.radians(float(row["angle_deg"])),
                 float(row["opening"]), float(row["jaw"]))


def print_pool_scores(csv_paths: list[Path]) -> None:
    """Each CSV's top grasps scored against the labels, and against the labels and the whole candidate pools."""
    pools, positives, sample_ids = candidate_pools(seed=0)
    view_of = {sample_id: index for index, sample_id in enumerate(sample_ids)}
    print("top grasps against each view's labels, and against its labels and its whole candidate pool:")
    for path in csv_paths:
        with path.open(newline="") as handle:
            reader = csv.DictReader(handle)
            missing = {"sample_id", "success", "x", "y", "angle_deg", "opening", "jaw"} - set(reader.fieldnames or ())
            if missing:
                raise SystemExit(f"{path}: not a per-image CSV of mtf-grasp evaluate (no {', '.join(sorted(missing))})")
            rows = list(reader)
        labelled = pooled = no_grasp = 0
        for line, row in enumerate(rows, start=2):
            if row["sample_id"] not in view_of:
                raise SystemExit(f"{path}:{line}: {row['sample_id']!r} is not a view of the built-in set (seed 0)")
            view = view_of[row["sample_id"]]
            grasp = predicted_grasp(row)
            right = grasp is not None and is_grasp_success(grasp, positives[view])
            if right != (row["success"] == "1"):
                raise SystemExit(f"{path}:{line}: the row's verdict ({row['success']}) does not come out again "
                                 f"against {row['sample_id']}'s labels: not the built-in set's CSV?")
            corners = np.concatenate([positives[view], np.stack([candidate.corners() for candidate in pools[view]])])
            labelled += right
            pooled += grasp is not None and is_grasp_success(grasp, corners)
            no_grasp += grasp is None
        count = len(rows)
        print(f"  {path}: {count} images, right against the labels {labelled} ({labelled / count:.1%}), "
              f"with the whole pools {pooled} ({pooled / count:.1%}); no grasp found {no_grasp}")


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    base = RunSettings().data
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
        print_candidate_ceiling()
    if args.pool_score:
        print_pool_scores(args.pool_score)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

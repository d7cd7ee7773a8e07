"""Where a trained model's grasps fail: position, angle or opening.

For a ``model.pt`` and the run's held-out split (or the training split) it prints the top-1
accuracy and what it would become if one part of each top-1 grasp were replaced by that of the
ground-truth rectangle nearest to it (its angle, its opening, both), how often any of the five
highest peaks succeeds, how often its own angle and opening would succeed at the nearest
rectangle's centre, and how far the top-1 centre lies from that centre.
If replacing angle and opening helps little and the centre is often far, the quality map's peak
is what fails, not the angle or width maps.

Usage::

    python benchmarks/bench_failure_modes.py --checkpoint outputs/central/model.pt [--split test train]
"""

from __future__ import annotations

import argparse
import collections
import math
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout, uninstalled

from mtf_grasp_app.data.dataset import GraspDataset  # noqa: E402
from mtf_grasp_app.data.loading import load_data  # noqa: E402
from mtf_grasp_app.grasp.checkpoint import load_model  # noqa: E402
from mtf_grasp_app.grasp.decode import JAW_FRACTION, decode_grasps  # noqa: E402
from mtf_grasp_app.grasp.geometry import Grasp  # noqa: E402
from mtf_grasp_app.grasp.metric import is_grasp_success  # noqa: E402
from mtf_grasp_app.settings import settings_from_model  # noqa: E402


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", type=Path, required=True, help="a model.pt (synthetic, built-in set)")
    parser.add_argument("--split", nargs="+", choices=("test", "train"), default=["test", "train"])
    return parser.parse_args(argv)


def _grasp(x: float, y: float, angle: float, opening: float) -> Grasp:
    return Grasp(x, y, angle, opening, JAW_FRACTION * opening)


def failure_modes(maps: np.ndarray, truths: np.ndarray) -> dict[str, bool | float]:
    """One image's figures: successes of the variants and the top-1 centre's distance."""
    peaks = decode_grasps(maps, max_grasps=5, threshold=-math.inf)  # no threshold: always a top-1
    top = peaks[0]
    nearest = min((Grasp.from_corners(t) for t in truths), key=lambda t: math.hypot(t.x - top.x, t.y - top.y))
    return {
        "top-1 as decoded": bool(decode_grasps(maps)) and is_grasp_success(decode_grasps(maps)[0], truths),
        "top-1, nearest truth's angle": is_grasp_success(_grasp(top.x, top.y, nearest.angle, top.length), truths),
        "top-1, nearest truth's opening": is_grasp_success(_grasp(top.x, top.y, top.angle, nearest.length), truths),
        "top-1, nearest truth's angle and opening": is_grasp_success(
            _grasp(top.x, top.y, nearest.angle, nearest.length), truths),
        "top-1 angle and opening at the nearest centre": is_grasp_success(
            _grasp(nearest.x, nearest.y, top.angle, top.length), truths),
        "any of the 5 highest peaks": any(is_grasp_success(p, truths) for p in peaks),
        "top-1 centre within 4 px of a truth's": math.hypot(nearest.x - top.x, nearest.y - top.y) <= 4.0,
        "distance": math.hypot(nearest.x - top.x, nearest.y - top.y),
    }


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(1)
    model, meta = load_model(args.checkpoint)
    # the data and held-out split the model's training used, as its model.pt records them
    spec = settings_from_model(meta).data
    data = load_data(spec)
    print(f"{args.checkpoint}: {meta['model']}, {meta['image_size']} px, held-out split "
          f"{spec.split} / {spec.test_fraction} / seed {spec.seed}")
    for name in args.split:
        dataset = GraspDataset(getattr(data, name))
        with torch.no_grad():
            maps = torch.cat([model(torch.stack([dataset[i][0] for i in range(start, min(start + 64, len(dataset)))]))
                              for start in range(0, len(dataset), 64)]).numpy()
        totals: collections.Counter[str] = collections.Counter()
        distances = []
        for index, image_maps in enumerate(maps):
            figures = failure_modes(image_maps, dataset.ground_truth(index))
            distances.append(figures.pop("distance"))
            totals.update({key: int(value) for key, value in figures.items()})
        print(f"{name} split, {len(dataset)} images:")
        for key, count in totals.items():
            print(f"  {key:<46} {count / len(dataset):6.1%}")
        quartiles = ", ".join(f"{v:.1f}" for v in np.percentile(distances, [25, 50, 75, 90]))
        print(f"  top-1 centre to the nearest truth's, px: 25/50/75/90th percentile {quartiles}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

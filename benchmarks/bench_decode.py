"""How much of a model's accuracy is its decoding and its view: the blur and threshold, the square's symmetries.

For each ``model.pt`` it scores the top-1 grasp on its run's held-out split (and, with ``--data-dir``,
on every image of another synthetic or Cornell-layout set) under several decoding blurs (the Gaussian
σ of the quality, angle and width maps, :func:`~mtf_grasp_app.grasp.decode.smooth_maps`; the
decoder's default is 2 / 2 / 1 px at every input size) and, with ``--thresholds``, under other quality
thresholds below which a peak is no grasp (the decoder's default 0.2; an image without a peak above it
counts as a failure). With ``--views`` it also scores each of the
eight symmetries of the square: the input turned and mirrored, the four output maps mapped back
(the angle maps included) and scored against the image's own rectangles, plus the maps of the eight
views averaged. The spread across views is how far one split's figure moves with the same model and
the same images; their mean is what the model knows.

With ``--ensemble`` the checkpoints, which must share one held-out split and input size (models of one
run seed from different starts, ``bench_central_loop.py --init-seed``), are also scored together at the
decoder's default blur, for the first k of them, k = 2 … K, two ways: their four output maps averaged
image by image and decoded once (averaging cos 2θ and sin 2θ is the circular mean of the angles), and
a vote among the members' own top grasps, taking the one whose centre the averaged quality map
rates highest (each grasp keeps its member's angle and opening, so two members' peaks a few pixels
apart do not merge into one between them). It also prints how often any member is right, the most a
choice among the members' grasps can reach.

Before scoring it checks the view mapping on the first image's own target maps: rendered from the
turned and mirrored rectangles and mapped back, their angles must equal the original's.

Usage::

    python benchmarks/bench_decode.py --checkpoint outputs/central-gl-48-s0 outputs/central-gl-48-s1 \
        [--data-dir DIR] [--blurs 2,2,1 1,2,1 0,0,1] [--thresholds 0.1 0] [--views] [--ensemble]
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout, uninstalled

from mtf_grasp_app.data.dataset import GraspDataset, mirror_sample, rotate_sample  # noqa: E402
from mtf_grasp_app.data.loading import load_data  # noqa: E402
from mtf_grasp_app.grasp.checkpoint import load_model  # noqa: E402
from mtf_grasp_app.grasp.decode import decode_grasps, smooth_maps  # noqa: E402
from mtf_grasp_app.grasp.geometry import Grasp  # noqa: E402
from mtf_grasp_app.grasp.metric import is_grasp_success  # noqa: E402
from mtf_grasp_app.grasp.targets import render_targets  # noqa: E402
from mtf_grasp_app.settings import settings_from_model  # noqa: E402

#: The decoder's own σ (quality, angle, width), listed first.
DEFAULT_BLUR = (2.0, 2.0, 1.0)
#: The decoder's own quality threshold.
DEFAULT_THRESHOLD = 0.2
#: The eight symmetries of the square: (quarter turns, mirrored).
VIEWS = [(turns, mirrored) for mirrored in (False, True) for turns in range(4)]


def parse_blur(text: str) -> tuple[float, float, float]:
    try:
        quality, angle, width = (float(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"a blur is three σ 'QUALITY,ANGLE,WIDTH', got {text!r}") from None
    if min(quality, angle, width) < 0:
        raise argparse.ArgumentTypeError(f"σ must be >= 0, got {text!r}")
    return quality, angle, width


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", type=Path, nargs="+", required=True, help="model.pt files or run folders")
    parser.add_argument("--data-dir", type=Path, help="also score every image of this Cornell-layout set")
    parser.add_argument("--blurs", type=parse_blur, nargs="+",
                        default=[DEFAULT_BLUR, (1.0, 2.0, 1.0), (1.0, 1.0, 1.0), (0.5, 0.5, 0.5), (0.0, 0.0, 1.0)],
                        help="decoding σ triples QUALITY,ANGLE,WIDTH (default: 2,2,1 1,2,1 1,1,1 0.5,0.5,0.5 0,0,1)")
    parser.add_argument("--thresholds", type=float, nargs="*", default=[],
                        help=f"also these quality thresholds, at the default blur (the decoder's: {DEFAULT_THRESHOLD})")
    parser.add_argument("--views", action="store_true", help="also score the eight symmetries of the square")
    parser.add_argument("--ensemble", action="store_true",
                        help="also score the first k checkpoints together, k = 2 ... K (one split and input size)")
    args = parser.parse_args(argv)
    if any(not 0 <= t < 1 for t in args.thresholds):
        parser.error(f"--thresholds must lie in [0, 1), got {args.thresholds}")
    if args.ensemble and len(args.checkpoint) < 2:
        parser.error("--ensemble needs at least two checkpoints")
    return args


def map_back(maps: np.ndarray, turns: int, mirrored: bool) -> np.ndarray:
    """Output maps of a view (input turned ``turns`` × 90°, then mirrored) in the original image's frame.

    A mirror negates the angle (sin 2θ changes sign); a quarter turn adds 90° (cos 2θ and sin 2θ change sign).
    """
    out = np.array(maps, dtype=np.float32, copy=True)
    if mirrored:
        out = out[:, :, ::-1].copy()
        out[2] *= -1.0
    out = np.rot90(out, -turns, axes=(1, 2)).copy()
    if turns % 2:
        out[1:3] *= -1.0
    return out


def view_input(sample: np.ndarray, grasps: np.ndarray, turns: int, mirrored: bool) -> tuple[np.ndarray, np.ndarray]:
    turned, turned_grasps = rotate_sample(sample, grasps, turns)
    return mirror_sample(turned, turned_grasps) if mirrored else (turned, turned_grasps)


def check_view_mapping(dataset: GraspDataset, images: int = 10) -> None:
    """The mapping back is right: the views' own targets, mapped back, carry the original's angles.

    Rasterising a turned polygon may differ from turning its raster on edge pixels, and where two
    rectangles overlap such a pixel can change hands, so a few pixels may disagree; a wrong mapping
    disagrees almost everywhere.
    """
    agree = total = 0
    for index in range(min(images, len(dataset))):
        sample, grasps = dataset.sample(index)
        size = sample.shape[-1]
        original = render_targets(grasps, size)
        for turns, mirrored in VIEWS:
            back = map_back(render_targets(view_input(sample, grasps, turns, mirrored)[1], size), turns, mirrored)
            both = (back[0] > 0) & (original[0] > 0)
            agree += int(np.isclose(back[1:3, both], original[1:3, both], atol=1e-5).all(axis=0).sum())
            total += int(both.sum())
    if total == 0 or agree < 0.95 * total:
        raise AssertionError(f"the views map back wrongly: {agree} of {total} target pixels keep their angle")


@torch.no_grad()
def view_maps(model: torch.nn.Module, dataset: GraspDataset, views: list[tuple[int, bool]]) -> np.ndarray:
    """``(views, images, 4, S, S)``: each view's output maps, mapped back to the image's frame."""
    out = []
    for turns, mirrored in views:
        per_image = []
        for index in range(len(dataset)):
            sample, grasps = dataset.sample(index)
            viewed = np.ascontiguousarray(view_input(sample, grasps, turns, mirrored)[0])
            per_image.append(map_back(model(torch.from_numpy(viewed)[None])[0].numpy(), turns, mirrored))
        out.append(per_image)
    return np.asarray(out, dtype=np.float32)


def accuracy(maps: np.ndarray, dataset: GraspDataset, blur: tuple[float, float, float],
             threshold: float = DEFAULT_THRESHOLD) -> float:
    quality, angle, width = blur
    successes = 0
    for index, image_maps in enumerate(maps):
        grasps = decode_grasps(image_maps, quality_sigma=quality, angle_sigma=angle, width_sigma=width,
                               threshold=threshold)
        successes += bool(grasps) and is_grasp_success(grasps[0], dataset.ground_truth(index))
    return 100.0 * successes / len(maps)


def quality_at(quality: np.ndarray, grasp: Grasp) -> float:
    """The quality map's value at a grasp's centre (rounded to a pixel, clamped into the map)."""
    last = quality.shape[0] - 1
    return float(quality[min(max(round(grasp.y), 0), last), min(max(round(grasp.x), 0), last)])


def ensemble_accuracy(member_maps: np.ndarray, dataset: GraspDataset | _AllImages) -> dict[str, float]:
    """Accuracy (%) of K models together, from their ``(K, images, 4, S, S)`` maps, at the default decoding.

    ``maps averaged`` decodes the mean of the K maps; ``top grasps voted`` takes, of the members' top
    grasps, the one at whose centre the mean quality map (blurred as the decoder blurs it) is highest;
    ``any member right`` counts an image when one member's top grasp succeeds.
    """
    counts = {"maps averaged": 0, "top grasps voted": 0, "any member right": 0}
    for index in range(member_maps.shape[1]):
        truth = dataset.ground_truth(index)
        averaged = member_maps[:, index].mean(axis=0)
        decoded = decode_grasps(averaged)
        counts["maps averaged"] += bool(decoded) and is_grasp_success(decoded[0], truth)
        tops = [grasps[0] for grasps in map(decode_grasps, member_maps[:, index]) if grasps]
        if tops:
            quality = smooth_maps(averaged)[0]
            voted = max(tops, key=lambda grasp: quality_at(quality, grasp))  # noqa: B023 (used at once)
            counts["top grasps voted"] += is_grasp_success(voted, truth)
            counts["any member right"] += any(is_grasp_success(grasp, truth) for grasp in tops)
    return {name: 100.0 * count / member_maps.shape[1] for name, count in counts.items()}


def describe(blur: tuple[float, float, float], threshold: float) -> str:
    """How a decoding is printed: its blur, and its threshold where it is not the decoder's."""
    text = f"blur {blur[0]:g} / {blur[1]:g} / {blur[2]:g}"
    return text if threshold == DEFAULT_THRESHOLD else f"{text}, threshold {threshold:g}"


class _AllImages:
    """The images of several GraspDatasets as one, with ``sample`` and ``ground_truth``."""

    def __init__(self, parts: list[GraspDataset]) -> None:
        self._rows = [(part, index) for part in parts for index in range(len(part))]

    def __len__(self) -> int:
        return len(self._rows)

    def sample(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        part, row = self._rows[index]
        return part.sample(row)

    def ground_truth(self, index: int) -> np.ndarray:
        part, row = self._rows[index]
        return part.ground_truth(row)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(1)
    decodings = [(blur, DEFAULT_THRESHOLD) for blur in args.blurs]
    decodings += [(DEFAULT_BLUR, threshold) for threshold in args.thresholds if threshold != DEFAULT_THRESHOLD]
    table: dict[tuple[str, tuple[float, float, float], float], list[float]] = {}
    #: Per set, each checkpoint's maps of the stored view, and the set itself, for --ensemble.
    members: dict[str, list[np.ndarray]] = {}
    scored: dict[str, _AllImages] = {}
    first_split: tuple[Path, object] | None = None
    for checkpoint in args.checkpoint:
        model, meta = load_model(checkpoint)
        held_out = settings_from_model(meta).data  # the data and held-out split of the model's training
        if args.ensemble:
            if first_split is None:
                first_split = (checkpoint, held_out)
            elif held_out != first_split[1]:
                raise SystemExit(f"--ensemble: {checkpoint} holds out another split or input size than "
                                 f"{first_split[0]} ({held_out} against {first_split[1]})")
        held_out_set = GraspDataset(load_data(held_out).test)
        check_view_mapping(held_out_set)
        sets = {"held-out": _AllImages([held_out_set])}
        if args.data_dir is not None:
            other = load_data(dataclasses.replace(held_out, data_dir=str(args.data_dir)))
            sets[args.data_dir.name] = _AllImages([GraspDataset(other.train), GraspDataset(other.test)])
        print(f"{checkpoint}: {meta['model']}, {meta['image_size']} px")
        for name, dataset in sets.items():
            maps = view_maps(model, dataset, VIEWS if args.views else VIEWS[:1])
            if args.ensemble:
                members.setdefault(name, []).append(maps[0])
                scored[name] = dataset
            for blur, threshold in decodings:
                figure = accuracy(maps[0], dataset, blur, threshold)
                table.setdefault((name, blur, threshold), []).append(figure)
                print(f"  {name:>14} ({len(dataset)} images), {describe(blur, threshold)}: {figure:5.1f} %")
            if args.views:
                per_view = [accuracy(view, dataset, DEFAULT_BLUR) for view in maps]
                shown = ", ".join(f"{'m' if mirrored else ''}{90 * turns}° {figure:.1f}"
                                  for (turns, mirrored), figure in zip(VIEWS, per_view, strict=True))
                averaged = accuracy(maps.mean(axis=0), dataset, DEFAULT_BLUR)
                print(f"  {name:>14} views (default blur): {shown}; min {min(per_view):.1f}, max {max(per_view):.1f}, "
                      f"mean {statistics.fmean(per_view):.1f} %; maps of the 8 averaged: {averaged:.1f} %")
    if args.ensemble:
        for name, dataset in scored.items():
            for k in range(2, len(members[name]) + 1):
                figures = ensemble_accuracy(np.asarray(members[name][:k]), dataset)
                print(f"  {name:>14} ensemble of the first {k}: maps averaged {figures['maps averaged']:.1f} %, "
                      f"top grasps voted {figures['top grasps voted']:.1f} %, any member right "
                      f"{figures['any member right']:.1f} %")
    print("mean over the checkpoints:")
    for (name, blur, threshold), figures in table.items():
        print(f"  {name:>14}, {describe(blur, threshold)}: {statistics.fmean(figures):5.1f} % "
              f"({' / '.join(f'{f:.1f}' for f in figures)})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

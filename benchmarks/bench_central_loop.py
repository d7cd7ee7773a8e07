"""Whether the centralised loop, rather than the model, holds the default back: its optimiser, weights and target.

``mtf-grasp train-central`` trains each epoch with a fresh optimiser (one ``train_local`` call, as
every federated round starts one), scores the last epoch's weights and trains towards a quality map
that is 1 all over each rectangle's centre third. This script trains the same model on the same
data, with the same seeds and learning-rate schedule, under three variants of that loop:

* ``default``: train-central's loop; its accuracies equal train-central's to the image;
* ``persistent-optimizer``: one optimiser for the whole run (Adam's moments carried across
  epochs), its learning rate set per epoch by the schedule;
* ``gaussian-quality``: the quality target peaks at each rectangle's centre (a Gaussian with σ a
  sixth of the opening along the closing axis and half the jaw across, over the same centre third)
  instead of being flat; the angle and width targets are unchanged;
* ``angle-bins``: one quality map per angle bin (``--angle-bins K``, K bins of 180°/K), each
  rectangle's centre third painted into its own angle's bin only, so overlapping grasps of different
  angles no longer share one quality map; the cos, sin and width maps stay. In evaluation each bin is
  decoded as a model's four maps are (its quality map, the regressed angle clamped into the bin, the
  shared width) and the highest of the bins' top grasps is the image's. Such runs write no ``model.pt``;

Any variant can also be trained with another loss or network: ``--quality-weight W`` weighs the
quality map's term W (the other three 1); ``--maps-on-grasps`` averages the cos, sin and width terms
over the pixels whose quality target is positive, where the decoder reads them, instead of over every
pixel; ``--width C`` and ``--residual-blocks N`` train a wider or deeper grconvnet-lite
(``GRConvNet(channels=C, num_residual=N)``, 8 and 5 by default; no model name builds it, so such runs
write no ``model.pt``). ``--init-seed N`` starts the network from the weights
``torch.manual_seed(N)`` gives instead of the run's seed, which still draws the split, the
shuffling and the augmentation: it tells a split's difficulty from its starting weights.
``--warmup-epochs K`` scales the schedule's rate of epoch ``e`` by ``min(1, e / K)``, a linear
warm-up over the first K epochs (the rate is set per epoch, as train-central sets it).
``--extra-train-dir DIR`` (repeatable) adds every image of another synthetic set (``mtf-grasp synth
--out DIR --seed S``: other objects) to the training split, whose held-out split stays the run's:
it tells whether more images of the same generator, rather than the model or the labels, would
raise the held-out figure.

Beside each run's weights it scores an exponential moving average of them updated after
every step (one per ``--ema`` decay; the averages copy the network's batch-norm statistics).
It prints each run's held-out accuracy per epoch every 5 epochs, the final one, the mean of the
last 10 and the averages' final ones, then a table of the variants' means over the seeds. With
``--out`` it writes ``OUT/VARIANT-sSEED[-initN]/{weights,ema-D}/model.pt`` for ``mtf-grasp evaluate``
(each records the run's seed, the start's seed and the warm-up).

Usage::

    python benchmarks/bench_central_loop.py --threads 1 --epochs 40 --seeds 0 1 2 \
        [--variants default persistent-optimizer gaussian-quality] [--ema 0.99 0.995 0.998] [--out DIR]
        [--quality-weight W] [--maps-on-grasps] [--width C] [--residual-blocks N] [--init-seed N]
        [--warmup-epochs K] [--angle-bins K] [--extra-train-dir DIR ...]
        [--run-config FILE|K=V] [--model M] [--lr LR] ...   # train-central's run settings
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import functools
import math
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout, uninstalled

from mtf_grasp_app.commands.options import (  # noqa: E402
    add_run_config_option,
    add_setting_options,
    settings_from_args,
)
from mtf_grasp_app.commands.train_central import LR_SCHEDULES, epoch_learning_rate  # noqa: E402
from mtf_grasp_app.commands.train_central import SETTING_FLAGS as TRAIN_CENTRAL_FLAGS  # noqa: E402
from mtf_grasp_app.data.dataset import GraspDataset  # noqa: E402
from mtf_grasp_app.data.loading import load_data  # noqa: E402
from mtf_grasp_app.data.preprocess import PreparedArrays  # noqa: E402
from mtf_grasp_app.grasp.checkpoint import save_model  # noqa: E402
from mtf_grasp_app.grasp.decode import decode_grasps, find_peaks, smooth_maps  # noqa: E402
from mtf_grasp_app.grasp.geometry import Grasp, GraspArrays, corners_of, grasps_from_corners  # noqa: E402
from mtf_grasp_app.grasp.metric import is_grasp_success  # noqa: E402
from mtf_grasp_app.grasp.models import build_model  # noqa: E402
from mtf_grasp_app.grasp.models.grconvnet import GRCONVNET_LITE_CHANNELS  # noqa: E402
from mtf_grasp_app.grasp.optim import make_optimizer  # noqa: E402
from mtf_grasp_app.grasp.targets import render_targets  # noqa: E402
from mtf_grasp_app.grasp.threads import configure_threads  # noqa: E402
from mtf_grasp_app.grasp.training import _run_epochs as run_epochs  # noqa: E402
from mtf_grasp_app.grasp.training import evaluate, grasp_loss, grasp_loss_terms  # noqa: E402
from mtf_grasp_app.settings import RunSettings  # noqa: E402

LossFunction = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
VARIANTS = ("default", "persistent-optimizer", "gaussian-quality", "angle-bins")
#: train-central's options but its one seed: the benchmark runs each of ``--seeds``.
SETTING_FLAGS = tuple(flag for flag in TRAIN_CENTRAL_FLAGS if flag != "seed")
# cv2.fillPoly's fixed-point bits, as render_targets fills the same centre thirds
FILL_SHIFT = 4


def centre_thirds(rects: np.ndarray) -> tuple[GraspArrays, np.ndarray]:
    """The rectangles ``(N, 4, 2)`` as arrays and the fixed-point polygons of the centre thirds render_targets fills."""
    arrays = grasps_from_corners(rects)
    inner = corners_of(arrays.centre, arrays.angle, arrays.length / 3.0, arrays.width)
    return arrays, np.round(inner * (1 << FILL_SHIFT)).astype(np.int32)


def gaussian_quality_targets(grasps: np.ndarray, size: int) -> np.ndarray:
    """:func:`render_targets`, with each centre third's quality a Gaussian peaked at its rectangle's centre."""
    maps = render_targets(grasps, size)
    rects = np.asarray(grasps, dtype=np.float64).reshape(-1, 4, 2)
    if len(rects) == 0:
        return maps
    arrays, polygons = centre_thirds(rects)
    owner = np.zeros((size, size), dtype=np.int32)  # later rectangles win, as in render_targets
    for index, polygon in enumerate(polygons, start=1):
        cv2.fillPoly(owner, [polygon], index, lineType=cv2.LINE_8, shift=FILL_SHIFT)
    rows, cols = np.nonzero(owner)
    k = owner[rows, cols] - 1
    dx, dy = cols - arrays.centre[k, 0], rows - arrays.centre[k, 1]
    cos, sin = np.cos(arrays.angle[k]), np.sin(arrays.angle[k])
    along, across = dx * cos - dy * sin, dx * sin + dy * cos  # the angle is counter-clockwise on screen
    sigma_along = np.maximum(arrays.length[k] / 6.0, 0.5)
    sigma_across = np.maximum(arrays.width[k] / 2.0, 0.5)
    maps[0][rows, cols] = np.exp(-0.5 * ((along / sigma_along) ** 2 + (across / sigma_across) ** 2))
    return maps


class GaussianQualityDataset(GraspDataset):
    """A :class:`GraspDataset` whose quality target is :func:`gaussian_quality_targets`'."""

    def __getitem__(self, index: int) -> tuple[torch.Tensor, torch.Tensor]:
        x, grasps = self.sample(index)
        return torch.from_numpy(x), torch.from_numpy(gaussian_quality_targets(grasps, self.image_size))


def angle_bin_of(angle: np.ndarray, bins: int) -> np.ndarray:
    """The bin (0 … bins − 1) of each angle in ``[-π/2, π/2)``, bins 180°/``bins`` wide from −90°."""
    return np.floor((np.asarray(angle) + np.pi / 2) / (np.pi / bins)).astype(np.int64).clip(0, bins - 1)


def angle_bin_targets(grasps: np.ndarray, size: int, bins: int) -> np.ndarray:
    """``(bins + 3, S, S)``: a quality map per angle bin, then :func:`render_targets`' cos, sin and width."""
    maps = render_targets(grasps, size)
    targets = np.zeros((bins + 3, size, size), dtype=np.float32)
    targets[bins:] = maps[1:]
    rects = np.asarray(grasps, dtype=np.float64).reshape(-1, 4, 2)
    if len(rects) == 0:
        return targets
    arrays, polygons = centre_thirds(rects)
    for polygon, angle_bin in zip(polygons, angle_bin_of(arrays.angle, bins), strict=True):
        cv2.fillPoly(targets[angle_bin], [polygon], 1.0, lineType=cv2.LINE_8, shift=FILL_SHIFT)
    return targets


class AngleBinDataset(GraspDataset):
    """A :class:`GraspDataset` whose targets are :func:`angle_bin_targets`'."""

    def __init__(self, *args: object, bins: int, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)
        self.bins = bins

    def __getitem__(self, index: int) -> tuple[torch.Tensor, torch.Tensor]:
        x, grasps = self.sample(index)
        return torch.from_numpy(x), torch.from_numpy(angle_bin_targets(grasps, self.image_size, self.bins))


def bin_grasp_maps(raw: np.ndarray, bins: int, angle_bin: int) -> np.ndarray:
    """The four maps the decoder reads for one angle bin of raw ``(bins + 3, S, S)`` maps.

    Quality is the bin's own map; the angle is the regressed one clamped into the bin (so the bin
    chooses the angle family and the regression only refines it), at the regressed (cos, sin)
    vector's length, so that the decoder's blur weighs pixels as it weighs a plain model's (with one
    bin the maps are the raw ones); the width map is shared.
    """
    half_bin = math.pi / (2 * bins)
    centre = -math.pi / 2 + (2 * angle_bin + 1) * half_bin
    cos2, sin2 = raw[bins], raw[bins + 1]
    regressed = 0.5 * np.arctan2(sin2, cos2)
    offset = np.remainder(regressed - centre + math.pi / 2, math.pi) - math.pi / 2
    angle = centre + np.clip(offset, -half_bin, half_bin)
    length = np.hypot(cos2, sin2)
    return np.stack([raw[angle_bin], length * np.cos(2 * angle), length * np.sin(2 * angle),
                     raw[bins + 2]]).astype(np.float32)


def angle_bin_top_grasp(raw: np.ndarray, bins: int) -> Grasp | None:
    """The highest of the bins' top grasps (each bin decoded as a model's four maps are), or None."""
    tops = []  # (the peak's smoothed quality, its grasp) of each bin that has a peak
    for angle_bin in range(bins):
        maps = bin_grasp_maps(raw, bins, angle_bin)
        peaks = find_peaks(smooth_maps(maps)[0], max_peaks=1)
        if peaks:
            tops.append((peaks[0][2], decode_grasps(maps)[0]))
    return max(tops, key=lambda top: top[0])[1] if tops else None


@torch.no_grad()
def angle_bin_accuracy(network: torch.nn.Module, test_set: GraspDataset, bins: int) -> float:
    """Top-1 rectangle-metric accuracy of an angle-bins network (no grasp = a failure), as ``evaluate``'s."""
    network.eval()
    successes = 0
    for index in range(len(test_set)):
        raw = network(test_set[index][0][None])[0].numpy()
        top = angle_bin_top_grasp(raw, bins)
        successes += top is not None and is_grasp_success(top, test_set.ground_truth(index))
    return successes / len(test_set)


def angle_bin_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """:func:`grasp_loss` over every map of the angle bins' targets: each map's smooth L1 mean, summed."""
    return F.smooth_l1_loss(pred, target, reduction="none", beta=1.0).mean(dim=(0, 2, 3)).sum()


def benchmark_loss(pred: torch.Tensor, target: torch.Tensor, quality_weight: float = 1.0,
                   maps_on_grasps: bool = False) -> torch.Tensor:
    """:func:`grasp_loss` with the quality term weighted and the other three optionally on grasp pixels only.

    With ``quality_weight=1`` and ``maps_on_grasps=False`` it is :func:`grasp_loss` itself.
    """
    if not maps_on_grasps:
        per_map = grasp_loss_terms(pred, target)
        return quality_weight * per_map[0] + per_map[1:].sum()
    quality = F.smooth_l1_loss(pred[:, 0], target[:, 0], beta=1.0)
    on_grasps = (target[:, :1] > 0).expand_as(target[:, 1:])
    if not on_grasps.any():  # a batch without a labelled grasp trains the quality map alone
        return quality_weight * quality
    others = F.smooth_l1_loss(pred[:, 1:][on_grasps], target[:, 1:][on_grasps], reduction="sum",
                              beta=1.0) / on_grasps[:, 0].sum()
    return quality_weight * quality + others


@torch.no_grad()
def update_average(average: torch.nn.Module, network: torch.nn.Module, decay: float) -> None:
    """One step of an exponential moving average of ``network``'s weights (its buffers copied)."""
    for kept, current in zip(average.parameters(), network.parameters(), strict=True):
        kept.mul_(decay).add_(current, alpha=1.0 - decay)
    for kept, current in zip(average.buffers(), network.buffers(), strict=True):
        kept.copy_(current)


def concatenated(parts: list[PreparedArrays]) -> PreparedArrays:
    """The samples of ``parts`` one after the other, in memory (all prepared with one spec)."""
    categories = None
    if all(part.categories is not None for part in parts):
        categories = [c for part in parts for c in part.categories]
    return PreparedArrays(
        inputs=np.concatenate([np.asarray(part.inputs) for part in parts]),
        grasps=[g for part in parts for g in part.grasps],
        sample_ids=[i for part in parts for i in part.sample_ids],
        object_ids=[i for part in parts for i in part.object_ids],
        categories=categories,
        image_size=parts[0].image_size,
        crop_size=parts[0].crop_size,
        transforms=np.concatenate([part.transforms for part in parts]),
    )


def extra_training_parts(settings: RunSettings, folders: list[Path], run_source: Path) -> list[PreparedArrays]:
    """Both splits of each synthetic set in ``folders``, prepared with the run's spec (so its size and crop).

    A folder that is the run's own data (``run_source``) is refused: its held-out images would train.
    """
    parts = []
    for folder in folders:
        extra = load_data(dataclasses.replace(settings.data, data_dir=str(folder)))
        if extra.source.resolve() == run_source.resolve():
            raise SystemExit(f"bench_central_loop.py: --extra-train-dir {folder} is the run's own data; "
                             f"its held-out split would be trained on")
        parts += [extra.train, extra.test]
    return parts


def train_run(settings: RunSettings, variant: str, epochs: int, lr_schedule: str, decays: list[float],
              loss_fn: LossFunction = grasp_loss, architecture: dict[str, int] | None = None,
              init_seed: int | None = None, warmup_epochs: int = 0, angle_bins: int = 6,
              extra_train_dirs: list[Path] | None = None) -> dict:
    """One run: per-epoch held-out accuracy of the weights and of each moving average; the final networks.

    ``init_seed`` (default: the run's seed) seeds the network's starting weights only;
    ``warmup_epochs`` > 0 ramps the rate up linearly over that many epochs; ``extra_train_dirs``
    add every image of those synthetic sets to the training split.
    """
    data = load_data(settings.data)
    training = data.train
    if extra_train_dirs:
        training = concatenated([data.train, *extra_training_parts(settings, extra_train_dirs, data.source)])
    train_options = {"augment": settings.augment, "seed": settings.seed, "mirror": settings.augment_mirror}
    if variant == "gaussian-quality":
        train_set = GaussianQualityDataset(training, **train_options)
    elif variant == "angle-bins":
        train_set = AngleBinDataset(training, bins=angle_bins, **train_options)
    else:
        train_set = GraspDataset(training, **train_options)
    test_set = GraspDataset(data.test, augment=False)
    torch.manual_seed(settings.seed if init_seed is None else init_seed)  # train-central's: the run's seed
    if architecture:  # grconvnet-lite resized: the "grconvnet" class at lite's width unless given
        network = build_model("grconvnet", standardise_input=settings.standardise_input,
                              **{"channels": GRCONVNET_LITE_CHANNELS, **architecture})
    else:
        network = build_model(settings.model, standardise_input=settings.standardise_input)
    if variant == "angle-bins":
        body = network.network if settings.standardise_input else network
        if not hasattr(body, "heads"):
            raise SystemExit(f"bench_central_loop.py: angle-bins replaces the heads of a grconvnet or ggcnn "
                             f"network; {settings.model!r} has none")
        body.heads = torch.nn.Conv2d(body.heads.quality.in_channels, angle_bins + 3, kernel_size=1)
        loss_fn = angle_bin_loss
        score = functools.partial(angle_bin_accuracy, test_set=test_set, bins=angle_bins)
    else:
        def score(candidate: torch.nn.Module) -> float:
            return evaluate(candidate, test_set).accuracy
    averages = {decay: copy.deepcopy(network) for decay in decays}

    def update_averages(*_: object) -> None:
        for decay, average in averages.items():
            update_average(average, network, decay)

    def new_optimizer(lr: float) -> torch.optim.Optimizer:
        optimizer = make_optimizer(network, settings.optimizer, lr, settings.momentum)
        optimizer.register_step_post_hook(update_averages)  # the averages follow every step
        return optimizer

    kept_optimizer = new_optimizer(settings.lr) if variant == "persistent-optimizer" else None
    history = []
    for epoch in range(1, epochs + 1):
        lr = epoch_learning_rate(settings.lr, lr_schedule, epoch, epochs)
        if warmup_epochs:
            lr *= min(1.0, epoch / warmup_epochs)
        optimizer = kept_optimizer if kept_optimizer is not None else new_optimizer(lr)
        for group in optimizer.param_groups:
            group["lr"] = lr
        # train_local's shuffling (a generator seeded with the run's seed + the epoch) and its step loop
        loader = DataLoader(train_set, batch_size=settings.batch_size, shuffle=True,
                            generator=torch.Generator().manual_seed(settings.seed + epoch))
        network.train()
        run_epochs(network, loader, optimizer, 1, torch.device("cpu"), loss_fn)
        row = {"weights": score(network)}
        row.update({f"ema-{decay:g}": score(average) for decay, average in averages.items()})
        history.append(row)
    return {"history": history, "networks": {"weights": network, **{f"ema-{d:g}": a for d, a in averages.items()}},
            "crop_size": data.train.crop_size, "training_images": len(training)}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_run_config_option(parser)
    add_setting_options(parser, SETTING_FLAGS)
    parser.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS))
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--epochs", type=int, default=40, help="default 40 (train-central's is 175)")
    parser.add_argument("--lr-schedule", choices=LR_SCHEDULES, default="cosine")
    parser.add_argument("--ema", type=float, nargs="*", default=[0.99, 0.995, 0.998],
                        help="moving-average decays per step (default 0.99 0.995 0.998; none: --ema)")
    parser.add_argument("--quality-weight", type=float, default=1.0,
                        help="weight of the loss's quality term (default 1, the others weigh 1)")
    parser.add_argument("--maps-on-grasps", action="store_true",
                        help="average the cos, sin and width loss terms over positive quality targets only")
    parser.add_argument("--width", type=int, help="grconvnet-lite's base width C (default 8)")
    parser.add_argument("--residual-blocks", type=int, help="grconvnet-lite's residual blocks (default 5)")
    parser.add_argument("--init-seed", type=int,
                        help="seed of the network's starting weights only (default: each run's seed)")
    parser.add_argument("--warmup-epochs", type=int, default=0,
                        help="ramp the rate up linearly over the first K epochs (default 0: none)")
    parser.add_argument("--angle-bins", type=int, default=6,
                        help="the angle-bins variant's number of bins over 180 degrees (default 6)")
    parser.add_argument("--extra-train-dir", type=Path, action="append", default=[],
                        help="add every image of this synthetic set to the training split (repeatable)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: all cores)")
    parser.add_argument("--out", type=Path, help="write each run's networks as model.pt files here")
    args = parser.parse_args(argv)
    if args.epochs < 1:
        parser.error(f"--epochs must be >= 1, got {args.epochs}")
    if (args.width is not None or args.residual_blocks is not None) and args.out is not None:
        parser.error("--out writes model.pt files that name their model; a resized network has no name: drop --out")
    if any(value is not None and value < 1 for value in (args.width, args.residual_blocks)):
        parser.error(f"--width and --residual-blocks must be >= 1, got {args.width} and {args.residual_blocks}")
    if "angle-bins" in args.variants and args.out is not None:
        parser.error("--out writes model.pt files that name their model; angle-bins' network has no name: drop --out")
    missing = [str(folder) for folder in args.extra_train_dir if not folder.is_dir()]
    if missing:
        parser.error(f"--extra-train-dir: no such folder: {', '.join(missing)}")
    if args.angle_bins < 1:
        parser.error(f"--angle-bins must be >= 1, got {args.angle_bins}")
    if args.warmup_epochs < 0 or args.warmup_epochs > args.epochs:
        parser.error(f"--warmup-epochs must lie in [0, --epochs], got {args.warmup_epochs}")
    if not args.quality_weight > 0:
        parser.error(f"--quality-weight must be > 0, got {args.quality_weight}")
    if any(not 0 < d < 1 for d in args.ema):
        parser.error(f"--ema decays must lie in (0, 1), got {args.ema}")
    return args


def describe_run(variant: str, seed: str, history: list[dict[str, float]], seconds: float) -> str:
    """One line: the weights' accuracy every 5 epochs, final and over the last 10 (or all); the averages' final.

    ``seed`` is the run's seed as printed, with its start seed when ``--init-seed`` gives one.
    """
    curve = " ".join(f"{100 * row['weights']:.1f}" for row in history[4::5])
    tail = history[-10:]  # a run of fewer than 10 epochs says over how many it averaged
    last = statistics.fmean(row["weights"] for row in tail)
    averages = "".join(f"; {name} {100 * value:.1f}%" for name, value in history[-1].items() if name != "weights")
    return (f"{variant} seed {seed}: every 5 epochs {curve}; final {100 * history[-1]['weights']:.1f}%, "
            f"last {len(tail)} {100 * last:.1f}%{averages} ({seconds:.0f} s)")


def save_networks(folder: Path, settings: RunSettings, run: dict, epochs: int, init_seed: int | None = None,
                  warmup_epochs: int = 0) -> None:
    """Each network of a run as ``folder/NAME/model.pt``, readable by ``mtf-grasp evaluate``.

    ``seed`` is the run's (it draws the split ``evaluate --split held-out`` rebuilds); ``init_seed``
    is the seed of the starting weights, the run's own unless ``--init-seed`` gave another;
    ``training_images`` counts the training split with any ``--extra-train-dir`` images.
    """
    for name, network in run["networks"].items():
        save_model(folder / name / "model.pt", network.state_dict(), settings.to_run_config(),
                   input_crop_size=run["crop_size"], epochs=epochs, test_accuracy=run["history"][-1][name],
                   init_seed=settings.seed if init_seed is None else init_seed, warmup_epochs=warmup_epochs,
                   training_images=run["training_images"])


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    configure_threads(args.threads)
    loss_fn = grasp_loss
    if args.quality_weight != 1 or args.maps_on_grasps:
        loss_fn = functools.partial(benchmark_loss, quality_weight=args.quality_weight,
                                    maps_on_grasps=args.maps_on_grasps)
    architecture = {key: value for key, value in (("channels", args.width), ("num_residual", args.residual_blocks))
                    if value is not None}
    finals: dict[str, dict[str, list[float]]] = {}
    for variant in args.variants:
        for seed in args.seeds:
            settings = settings_from_args(argparse.Namespace(**{**vars(args), "seed": seed}),
                                          (*SETTING_FLAGS, "seed"))
            if architecture and settings.model != "grconvnet-lite":
                raise SystemExit(f"bench_central_loop.py: --width and --residual-blocks resize grconvnet-lite, "
                                 f"not the run's model {settings.model!r}")
            started = time.perf_counter()
            run = train_run(settings, variant, args.epochs, args.lr_schedule, args.ema, loss_fn, architecture,
                            args.init_seed, args.warmup_epochs, args.angle_bins, args.extra_train_dir)
            label = f"{seed} (init {args.init_seed})" if args.init_seed is not None else f"{seed}"
            if args.extra_train_dir:
                label += f", {run['training_images']} training images"
            print(describe_run(variant, label, run["history"], time.perf_counter() - started), flush=True)
            for name, value in run["history"][-1].items():
                finals.setdefault(variant, {}).setdefault(name, []).append(value)
            if args.out is not None:
                start = "" if args.init_seed is None else f"-init{args.init_seed}"
                save_networks(args.out / f"{variant}-s{seed}{start}", settings, run, args.epochs, args.init_seed,
                              args.warmup_epochs)
    print(f"\nheld-out accuracy after {args.epochs} epochs, seeds {' / '.join(map(str, args.seeds))} (mean)")
    for variant, by_name in finals.items():
        for name, values in by_name.items():
            figures = " / ".join(f"{100 * v:.1f}" for v in values)
            print(f"  {variant:<22} {name:<10} {figures} ({100 * statistics.fmean(values):.1f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())

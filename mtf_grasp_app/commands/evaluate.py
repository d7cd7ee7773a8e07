"""``mtf-grasp evaluate``: the grasp accuracy of a saved model on a dataset, image by image.

The model is any ``model.pt`` (:func:`mtf_grasp_app.grasp.checkpoint.load_model`): of
``mtf-grasp train-central`` or of a federated run. Its network, input size and crop size come from
the file; the data are read by :func:`mtf_grasp_app.data.loading.load_data` (any dataset the
project reads) and preprocessed with them, so an image is scored exactly as training scores its
test set (:func:`mtf_grasp_app.grasp.training.evaluate`: top-1 grasp, rectangle metric in
model-input pixels).

Which images (``--split``):

* ``held-out`` (default): the test split that training held out — the run config's ``split``,
  ``test-fraction``, ``seed`` and, for the built-in set, ``synthetic-images`` (``--run-config`` as for
  training; each defaults to the one the model file records, :func:`mtf_grasp_app.settings.settings_from_model`:
  a model file holds its run config whole, an older one some of these keys);
* ``all``: every image, for data the model never saw (e.g. real images for a synthetic-trained model).

``--max-images`` keeps the first N of them, in the dataset's order. The built-in synthetic set's labels are
those of generator version ``synthetic-version``: the flag's, else the one the model was trained on (a model
file that records none was trained on version 1), else the settings' default.

Outputs in ``--out``:

* ``per-image.csv``: per image its sample id, RGB file, category, success, the IoU and the angle
  error (degrees) to the ground-truth rectangle that decides the verdict
  (:func:`mtf_grasp_app.grasp.metric.match_grasp`), that rectangle's index and opening, the
  predicted grasp (centre, angle in degrees, opening, jaw; original image pixels, as
  ``mtf-grasp predict`` prints it) and its quality; an image without a grasp has empty grasp fields;
* ``summary.json``: accuracy, counts, per-category accuracy (each with its 95 % Wilson interval:
  ``accuracy-interval-95``, per category ``interval-95``; ``few-images`` says when fewer than 30 images
  carry the figure), the model file and its metadata, the data and split used and the command's arguments;
* ``worst-NN-<sample>.png``: the ``--worst`` worst images (failures first, lowest IoU first), drawn
  as ``mtf-grasp predict`` draws (:func:`mtf_grasp_app.commands.overlays.draw_prediction`: ground
  truth green, prediction red).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from flwr.common import log

from mtf_grasp_app.commands.options import add_run_config_option, add_setting_options, read_run_config_args
from mtf_grasp_app.commands.overlays import Prediction, draw_prediction, to_image_grasp, top_grasp
from mtf_grasp_app.data.images import read_rgb
from mtf_grasp_app.data.loading import DataSpec, dataset_records, load_data
from mtf_grasp_app.data.preprocess import PreparedArrays
from mtf_grasp_app.data.samples import SampleFiles
from mtf_grasp_app.errors import ArgumentError, DataError
from mtf_grasp_app.federation.logs import use_flower_console
from mtf_grasp_app.grasp.checkpoint import MODEL_FILE, load_model
from mtf_grasp_app.grasp.metric import match_grasp
from mtf_grasp_app.grasp.stats import describe_share, few_images_note, wilson_interval
from mtf_grasp_app.grasp.threads import configure_threads
from mtf_grasp_app.settings import UNRECORDED_VALUES, ConfigError, load_settings, model_run_config, settings_from_model

__all__ = ["CSV_COLUMNS", "SPLITS", "ImageResult", "SelectedImage", "configure_parser", "evaluate_images", "run",
           "worst_first"]

#: Which images ``--split`` selects.
SPLITS = ("held-out", "all")
#: Columns of ``per-image.csv``, in order.
CSV_COLUMNS = ("sample_id", "file", "category", "success", "iou", "angle_error_deg", "match", "ground_truths",
               "truth_opening", "x", "y", "angle_deg", "opening", "jaw", "quality")
PER_IMAGE_FILE = "per-image.csv"
SUMMARY_FILE = "summary.json"
_OVERLAY_GLOB = "worst-*.png"
#: At most this many categories are printed (the paper's 7 classes are); summary.json has them all.
_PRINTED_CATEGORIES = 10
#: Run-config keys the command offers as flags (the held-out protocol and the rest via --run-config).
_SETTING_FLAGS = ("dataset", "data-dir", "categories", "synthetic-version", "test-fraction", "seed")

#: The run-config keys that fix the held-out images and their labels: each from the command line, else the model
#: file's (what its training held out).
_HELD_OUT_KEYS = ("split", "test-fraction", "seed", "synthetic-images", "synthetic-version")


@dataclass
class ImageResult:
    """One image's verdict; the grasp fields are None when the model found no grasp.

    Lengths and coordinates are original image pixels, angles degrees (counter-clockwise on
    screen); ``iou`` and ``angle_error_deg`` are those of the ground-truth rectangle ``match``
    (see :func:`~mtf_grasp_app.grasp.metric.match_grasp`).
    """

    sample_id: str
    file: str
    category: str
    success: bool
    iou: float | None
    angle_error_deg: float | None
    match: int | None
    ground_truths: int
    truth_opening: float | None
    x: float | None
    y: float | None
    angle_deg: float | None
    opening: float | None
    jaw: float | None
    quality: float | None


@dataclass
class SelectedImage:
    """One selected image: where its prepared sample is and its files."""

    prepared: PreparedArrays
    row: int
    record: SampleFiles


def _transform(item: SelectedImage) -> tuple[float, float, float]:
    offset_x, offset_y, scale = item.prepared.transforms[item.row]
    return float(offset_x), float(offset_y), float(scale)


def _crop(item: SelectedImage) -> tuple[int, int, int]:
    """The crop window ``(left, top, side)`` the sample was cut with, from its transform."""
    left, top, scale = _transform(item)
    return int(left), int(top), int(round(item.prepared.image_size / scale))


def _score(item: SelectedImage, maps: np.ndarray) -> tuple[ImageResult, Prediction]:
    """Decode one image's output maps and score the top grasp against its rectangles."""
    prepared, row, record = item.prepared, item.row, item.record
    truths = prepared.grasps[row]  # model-input pixels, what training's evaluation scores against
    category = prepared.categories[row] if prepared.categories is not None else ""
    transform = _transform(item)
    # non-finite maps (a diverged model) are a failure without a grasp, as in training's evaluation
    model_grasp, quality = top_grasp(maps) if np.isfinite(maps).all() else (None, None)
    result = ImageResult(prepared.sample_ids[row], str(record.rgb_path), category, False, None, None, None,
                         len(truths), None, None, None, None, None, None, None)
    grasp = None
    if model_grasp is not None:
        matched = match_grasp(model_grasp, truths)
        grasp = to_image_grasp(model_grasp, transform)
        truth = np.asarray(truths[matched.index], dtype=np.float64)
        result = dataclasses.replace(
            result, success=matched.success, iou=matched.iou, angle_error_deg=math.degrees(matched.angle_difference),
            match=matched.index, truth_opening=float(np.linalg.norm(truth[1] - truth[0])) / transform[2],
            x=grasp.x, y=grasp.y, angle_deg=math.degrees(grasp.angle), opening=grasp.length, jaw=grasp.width,
            quality=quality,
        )
    prediction = Prediction(grasp, quality, model_grasp, _crop(item), transform, record.grasps, result.success)
    return result, prediction


def evaluate_images(model: torch.nn.Module, items: list[SelectedImage], batch_size: int = 32,
                    ) -> tuple[list[ImageResult], list[Prediction]]:
    """Run ``model`` on the items in batches; one result and one prediction per item, in order."""
    results: list[ImageResult] = []
    predictions: list[Prediction] = []
    successes = 0
    model.eval()
    for start in range(0, len(items), batch_size):
        batch = items[start:start + batch_size]
        inputs = torch.from_numpy(np.stack([np.asarray(i.prepared.inputs[i.row], dtype=np.float32) for i in batch]))
        with torch.no_grad():
            maps = model(inputs).float().cpu().numpy()
        for item, image_maps in zip(batch, maps, strict=True):
            result, prediction = _score(item, image_maps)
            results.append(result)
            predictions.append(prediction)
            successes += result.success
        log(logging.INFO, "evaluated %d/%d images: %d successes (%.1f%%)", len(results), len(items), successes,
            100 * successes / len(results))
    return results, predictions


def worst_first(results: list[ImageResult]) -> list[int]:
    """Indices of ``results`` from the worst: failures (no grasp first), then lowest IoU, then largest angle."""
    def badness(index: int) -> tuple[bool, bool, float, float]:
        r = results[index]
        return (r.success, r.iou is not None, -1.0 if r.iou is None else r.iou,
                -(r.angle_error_deg or 0.0))

    return sorted(range(len(results)), key=badness)


# ----------------------------------------------------------------------------------- data
def _requested(args: argparse.Namespace, overrides: dict[str, object], key: str) -> object:
    """A key's value given on the command line (its flag or --run-config), or None."""
    flag = getattr(args, key.replace("-", "_"), None)
    return flag if flag is not None else overrides.get(key)


def _data_spec(args: argparse.Namespace, meta: dict[str, Any], checkpoint: Path) -> tuple[DataSpec, dict[str, Any]]:
    """The data spec: the dataset and held-out protocol from the arguments, the input from the model file."""
    overrides = read_run_config_args(args.run_config)
    values = dict(overrides)
    for key in _SETTING_FLAGS:
        if getattr(args, key.replace("-", "_")) is not None:
            values[key] = getattr(args, key.replace("-", "_"))
    image_size = int(meta["image_size"])
    requested_size = _requested(args, overrides, "image-size")
    if requested_size is not None and int(requested_size) != image_size:  # type: ignore[call-overload]
        raise ArgumentError(f"{checkpoint}: the model takes {image_size} px inputs, but image size {requested_size} "
                            f"was asked for; leave --image-size out (the model file's size is used)")
    values["image-size"] = image_size
    # The held-out split and its labels: each key from the command line, else the model file's
    try:
        trained = settings_from_model(meta).to_run_config()
    except ConfigError as error:  # a corrupt or hand-edited model file
        raise DataError(f"{checkpoint}: its recorded {error}") from None
    sources, recorded = {}, model_run_config(meta)
    for key in _HELD_OUT_KEYS:
        if key in values:
            sources[key] = f"--{key} / --run-config" if key in _SETTING_FLAGS else "--run-config"
            continue
        values[key] = trained[key]
        if key in recorded:
            sources[key] = "the model file"
        elif key in UNRECORDED_VALUES:
            sources[key] = f"the model file's time (it records none: {UNRECORDED_VALUES[key]})"
        else:
            sources[key] = "the settings' default"
    if args.crop_size is not None:
        values["crop-size"] = args.crop_size
    elif meta["crop_size"] is not None:
        values["crop-size"] = int(meta["crop_size"])
    settings = load_settings(values)
    spec = settings.data
    if meta["crop_size"] is None and spec.input_crop_size is not None and args.crop_size is None:
        log(logging.WARNING, "%s was trained on whole images (no crop); %s images are cut to crop-size %d around "
            "their grasps", checkpoint, spec.dataset, spec.crop_size)
    elif meta["crop_size"] is not None and spec.input_crop_size is None:
        log(logging.WARNING, "%s was trained on %d px crops, but %s images are resized whole (the project's %s "
            "pipeline): objects appear at another scale than in training", checkpoint, meta["crop_size"],
            spec.dataset, spec.dataset)
    if args.split == "held-out" and meta.get("dataset") not in (None, spec.dataset):
        log(logging.WARNING, "%s was trained on %s, not %s: every %s image is unseen; --split all scores them all",
            checkpoint, meta.get("dataset"), spec.dataset, spec.dataset)
    held_out = {"split": spec.split, "test-fraction": spec.test_fraction, "seed": spec.seed,
                **{f"{key}-from": source for key, source in sources.items()}}
    return spec, held_out


def _selected_items(spec: DataSpec, split: str, max_images: int | None) -> tuple[list[SelectedImage], Path]:
    """The images of ``split`` in the dataset's order, each with its prepared sample and its files."""
    data = load_data(spec)
    records, _ = dataset_records(spec)
    order = {record.sample_id: index for index, record in enumerate(records)}
    parts = (data.test,) if split == "held-out" else (data.train, data.test)
    items = []
    for prepared in parts:
        for row, sample_id in enumerate(prepared.sample_ids):
            if sample_id not in order:
                raise ValueError(f"{data.source}: prepared sample {sample_id!r} has no files any more; rerun")
            items.append(SelectedImage(prepared, row, records[order[sample_id]]))
    items.sort(key=lambda item: order[item.record.sample_id])
    if max_images is not None:
        items = items[:max_images]
    return items, data.source


# ----------------------------------------------------------------------------------- outputs
def _csv_value(value: object) -> object:
    if value is None:
        return ""
    if isinstance(value, bool):
        return int(value)
    return value  # floats at full precision (str of a float round-trips)


def _write_csv(path: Path, results: list[ImageResult]) -> None:
    with path.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(CSV_COLUMNS)
        for result in results:
            row = dataclasses.asdict(result)
            writer.writerow([_csv_value(row[column]) for column in CSV_COLUMNS])


def _write_overlays(out: Path, results: list[ImageResult], predictions: list[Prediction], worst: int) -> list[str]:
    """The ``worst`` worst images drawn as ``mtf-grasp predict`` draws; older overlays in ``out`` go first."""
    for old in out.glob(_OVERLAY_GLOB):
        old.unlink()
    written = []
    for rank, index in enumerate(worst_first(results)[:worst], start=1):
        result = results[index]
        canvas = draw_prediction(read_rgb(Path(result.file)), predictions[index])
        path = out / f"worst-{rank:02d}-{result.sample_id}.png"
        if not cv2.imwrite(str(path), canvas[:, :, ::-1]):
            raise ValueError(f"could not write {path}")
        written.append(path.name)
    return written


def _summary(results: list[ImageResult], args: argparse.Namespace, checkpoint: Path, meta: dict[str, Any],
             spec: DataSpec, held_out: dict[str, Any], source: Path, overlays: list[str], seconds: float,
             ) -> dict[str, Any]:
    found = [r for r in results if r.iou is not None]
    categories: dict[str, dict[str, float]] = {}
    for name in sorted({r.category for r in results}):
        scored = [r.success for r in results if r.category == name]
        categories[name] = {"count": len(scored), "accuracy": sum(scored) / len(scored), "successes": sum(scored),
                            "interval-95": list(wilson_interval(sum(scored), len(scored)))}
    successes = sum(r.success for r in results)
    return {
        "accuracy": successes / len(results),
        "accuracy-interval-95": list(wilson_interval(successes, len(results))),  # Wilson score interval
        "few-images": few_images_note(len(results)) or None,
        "successes": successes,
        "count": len(results),
        "no-grasp": len(results) - len(found),
        "mean-iou": float(np.mean([r.iou for r in found])) if found else None,
        "median-angle-error-deg": float(np.median([r.angle_error_deg for r in found])) if found else None,
        "per-category": categories,
        "checkpoint": {"path": str(checkpoint), **meta},
        "data": {"dataset": spec.dataset, "source": str(source), "synthetic-version": spec.builtin_version,
                 "categories": spec.categories or None,
                 "split": args.split, "held-out": held_out if args.split == "held-out" else None,
                 "max-images": args.max_images, "image-size": spec.image_size, "crop-size": spec.input_crop_size},
        "args": {key: str(value) if isinstance(value, Path) else value for key, value in vars(args).items()},
        "files": {"per-image": PER_IMAGE_FILE, "overlays": overlays},
        "seconds": seconds,
    }


# ----------------------------------------------------------------------------------- command
def configure_parser(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``mtf-grasp evaluate``."""
    parser.add_argument("--checkpoint", type=Path, required=True,
                        help="model.pt of train-central or of a federated run (or the folder holding it)")
    add_setting_options(parser, _SETTING_FLAGS)
    parser.add_argument("--split", choices=SPLITS, default="held-out",
                        help="held-out: the test split training held out (run config split, test-fraction, seed); "
                             "all: every image (default held-out)")
    add_run_config_option(parser)
    parser.add_argument("--image-size", type=int, default=None,
                        help="must equal the model file's input size (the default), which is always used")
    parser.add_argument("--crop-size", type=int, default=None,
                        help="override the model file's crop size (Cornell-layout data; Jacquard is resized whole)")
    parser.add_argument("--max-images", type=int, default=None, help="only the first N selected images")
    parser.add_argument("--worst", type=int, default=8, help="overlay pictures of the N worst images (default 8)")
    parser.add_argument("--batch-size", type=int, default=32, help="images per forward pass (default 32)")
    parser.add_argument("--threads", type=int, default=None,
                        help="torch threads (default: MTF_GRASP_THREADS or all cores)")
    parser.add_argument("--out", type=Path, default=Path("outputs/evaluate"),
                        help="folder for per-image.csv, summary.json and the overlays (default outputs/evaluate)")


def _check_counts(args: argparse.Namespace) -> None:
    for name in ("max_images", "batch_size", "crop_size"):
        value = getattr(args, name)
        if value is not None and value < 1:
            raise ArgumentError(f"--{name.replace('_', '-')} must be >= 1, got {value}")
    if args.worst < 0:
        raise ArgumentError(f"--worst must be >= 0, got {args.worst}")


def run(args: argparse.Namespace) -> int:
    """Run ``mtf-grasp evaluate``; prints the accuracy and where the files are."""
    use_flower_console()
    _check_counts(args)
    started = time.perf_counter()
    checkpoint = Path(args.checkpoint).expanduser()
    checkpoint = checkpoint / MODEL_FILE if checkpoint.is_dir() else checkpoint
    model, meta = load_model(checkpoint)
    spec, held_out = _data_spec(args, meta, checkpoint)
    configure_threads(args.threads)
    items, source = _selected_items(spec, args.split, args.max_images)
    if not items:
        raise ArgumentError(f"{source}: no image selected (--split {args.split}, --max-images {args.max_images})")
    origins = "; ".join(f"{key} from {held_out[f'{key}-from']}" for key in _HELD_OUT_KEYS)
    which = (f"held-out split ({held_out['split']}, test-fraction {held_out['test-fraction']}, "
             f"seed {held_out['seed']}; {origins})" if args.split == "held-out" else "all images")
    log(logging.INFO, "evaluate %s (%s, %d px, crop %s) on %d %s images of %s: %s", checkpoint, meta["model"],
        spec.image_size, spec.input_crop_size or "none (whole images)", len(items), spec.dataset, source, which)
    results, predictions = evaluate_images(model, items, args.batch_size)

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    _write_csv(out / PER_IMAGE_FILE, results)
    overlays = _write_overlays(out, results, predictions, args.worst)
    summary = _summary(results, args, checkpoint, meta, spec, held_out, source, overlays,
                       time.perf_counter() - started)
    (out / SUMMARY_FILE).write_text(json.dumps(summary, indent=2) + "\n")
    print(f"{meta['model']} from {checkpoint} on {len(results)} {spec.dataset} images ({which})")
    print(f"grasp accuracy {describe_share(summary['successes'], summary['count'])}, "
          f"no grasp found on {summary['no-grasp']}")
    per_category = summary["per-category"]
    if len(per_category) > _PRINTED_CATEGORIES:  # e.g. object ids where no categories file was found
        print(f"  accuracy of each of {len(per_category)} categories in {out / SUMMARY_FILE}")
    else:
        for name, row in per_category.items():
            print(f"  {name:<20} {describe_share(row['successes'], row['count'])}")
    print(f"wrote {out / PER_IMAGE_FILE}, {out / SUMMARY_FILE} and {len(overlays)} overlays in {out}")
    return 0

"""``mtf-grasp predict``: the top grasp of a trained model on one RGB-D image, drawn and printed.

The model file is any ``model.pt`` (:func:`mtf_grasp_app.grasp.checkpoint.load_model`): of
``mtf-grasp train-central`` or of a federated run. Preprocessing is the training pipeline's
(:func:`mtf_grasp_app.data.preprocess.preprocess_sample`) with the file's image size and crop
size. The crop's centre cannot be the mean of the ground-truth rectangles as in training when
there are none, so:

* with ``--annotations`` (Cornell ``cpos.txt`` or Jacquard ``grasps.txt``, chosen by the file
  name: ``*grasps.txt`` is Jacquard, any other ``*.txt`` Cornell) the crop is centred on the mean
  of their vertices, exactly as in training;
* without, it is centred on the image centre.

A model trained on whole images (Jacquard, crop size None) resizes the whole image instead;
``--crop-size`` overrides the file's value (0 = whole image).

The output PNG is the RGB crop (at its original resolution) with the ground-truth rectangles in
green and the predicted grasp in red (its jaws thicker). The grasp is printed in original image
pixels: centre, angle (degrees, counter-clockwise on screen), opening and jaw size.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from mtf_grasp_app.data.cornell import read_rectangles
from mtf_grasp_app.data.images import read_depth_tiff, read_rgb
from mtf_grasp_app.data.jacquard import read_jacquard_grasps
from mtf_grasp_app.data.preprocess import crop_image, crop_window, image_to_model, model_to_image, preprocess_sample
from mtf_grasp_app.grasp.checkpoint import load_model
from mtf_grasp_app.grasp.decode import decode_grasps, smooth_maps
from mtf_grasp_app.grasp.geometry import Grasp
from mtf_grasp_app.grasp.metric import is_grasp_success

__all__ = ["Prediction", "configure_parser", "draw_prediction", "predict_image", "read_annotations", "run"]

_GT_COLOUR = (0, 200, 0)  # RGB
_PRED_COLOUR = (230, 0, 0)


@dataclass
class Prediction:
    """What :func:`predict_image` found.

    Attributes
    ----------
    grasp : Grasp or None
        Top grasp in original image pixels; None when no quality peak passes the threshold.
    quality : float or None
        Smoothed quality at the grasp's centre.
    model_grasp : Grasp or None
        The same grasp in model-input pixels.
    crop : tuple of int
        ``(left, top, side)`` of the crop in original pixels.
    transform : tuple of float
        ``(offset_x, offset_y, scale)``, see :func:`~mtf_grasp_app.data.preprocess.image_to_model`.
    annotations : np.ndarray or None
        Ground-truth rectangles ``(k, 4, 2)`` in original pixels, when given.
    success : bool or None
        Rectangle-metric success of the grasp against the annotations (None without them).
    """

    grasp: Grasp | None
    quality: float | None
    model_grasp: Grasp | None
    crop: tuple[int, int, int]
    transform: tuple[float, float, float]
    annotations: np.ndarray | None
    success: bool | None


def read_annotations(path: str | Path) -> np.ndarray:
    """Read ground-truth rectangles ``(k, 4, 2)`` from a Cornell ``cpos.txt`` or Jacquard ``grasps.txt``."""
    path = Path(path)
    if path.name.endswith("grasps.txt"):
        rectangles = read_jacquard_grasps(path)
    elif path.suffix == ".txt":
        rectangles, _ = read_rectangles(path)
    else:
        raise ValueError(f"annotations {path}: expected a Cornell cpos.txt or a Jacquard *_grasps.txt")
    if len(rectangles) == 0:
        raise ValueError(f"annotations {path}: no usable rectangle")
    return rectangles


def _to_image_grasp(grasp: Grasp, transform: tuple[float, float, float]) -> Grasp:
    x, y = model_to_image([[grasp.x, grasp.y]], transform)[0]
    scale = transform[2]
    return Grasp(float(x), float(y), grasp.angle, grasp.length / scale, grasp.width / scale)


def predict_image(
    model: torch.nn.Module,
    rgb: np.ndarray,
    depth: np.ndarray,
    image_size: int,
    crop_size: int | None,
    annotations: np.ndarray | None = None,
) -> Prediction:
    """Preprocess one RGB-D image as in training, run ``model`` and decode its top grasp.

    Parameters
    ----------
    model : torch.nn.Module
        Grasp network (evaluated in eval mode, without gradients).
    rgb, depth : np.ndarray
        ``(H, W, 3)`` uint8 RGB and ``(H, W)`` float32 metres.
    image_size : int
        Model input side.
    crop_size : int or None
        Crop side in original pixels; None = whole image.
    annotations : np.ndarray or None
        Ground-truth rectangles in original pixels; they centre the crop and are scored.
    """
    centre = None
    if annotations is not None:
        mean = np.asarray(annotations, dtype=np.float64).reshape(-1, 2).mean(axis=0)
        centre = (float(mean[0]), float(mean[1]))
    sample, transform = preprocess_sample(rgb, depth, image_size, crop_size, centre)
    crop = crop_window(depth.shape, centre, crop_size)
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            maps = model(torch.from_numpy(sample)[None])[0].float().cpu().numpy()
    finally:
        model.train(was_training)
    found = decode_grasps(maps, max_grasps=1)
    if not found:
        return Prediction(None, None, None, crop, transform, annotations, False if annotations is not None else None)
    model_grasp = found[0]
    quality = smooth_maps(maps)[0]
    row = min(max(int(round(model_grasp.y)), 0), image_size - 1)
    col = min(max(int(round(model_grasp.x)), 0), image_size - 1)
    success = None
    if annotations is not None:
        success = bool(is_grasp_success(model_grasp, image_to_model(annotations, transform)))
    return Prediction(
        _to_image_grasp(model_grasp, transform), float(quality[row, col]), model_grasp, crop, transform,
        annotations, success,
    )


def _polygon(corners: np.ndarray, offset: tuple[int, int]) -> np.ndarray:
    return np.round(np.asarray(corners) - np.asarray(offset, dtype=np.float64)).astype(np.int32)


def draw_prediction(rgb: np.ndarray, prediction: Prediction) -> np.ndarray:
    """The RGB crop ``(side, side, 3)`` uint8 with the annotations (green) and the grasp (red)."""
    left, top, side = prediction.crop
    canvas = np.ascontiguousarray(crop_image(rgb, left, top, side))
    thickness = max(1, side // 224)
    if prediction.annotations is not None:
        for rect in prediction.annotations:
            cv2.polylines(canvas, [_polygon(rect, (left, top))], True, _GT_COLOUR, thickness, cv2.LINE_AA)
    if prediction.grasp is not None:
        p = _polygon(prediction.grasp.corners(), (left, top))
        # p1 -> p2 and p3 -> p0 are the jaws (across the closing axis): drawn thicker
        cv2.line(canvas, tuple(p[0]), tuple(p[1]), _PRED_COLOUR, thickness, cv2.LINE_AA)
        cv2.line(canvas, tuple(p[2]), tuple(p[3]), _PRED_COLOUR, thickness, cv2.LINE_AA)
        cv2.line(canvas, tuple(p[1]), tuple(p[2]), _PRED_COLOUR, 2 * thickness + 1, cv2.LINE_AA)
        cv2.line(canvas, tuple(p[3]), tuple(p[0]), _PRED_COLOUR, 2 * thickness + 1, cv2.LINE_AA)
        centre = np.round(np.array([prediction.grasp.x - left, prediction.grasp.y - top])).astype(int)
        cv2.circle(canvas, tuple(int(v) for v in centre), 2 * thickness, _PRED_COLOUR, -1, cv2.LINE_AA)
    return canvas


def configure_parser(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``mtf-grasp predict``."""
    parser.add_argument("--checkpoint", type=Path, required=True,
                        help="model.pt of train-central or of a federated run (or the folder holding it)")
    parser.add_argument("--rgb", type=Path, required=True, help="colour image (PNG)")
    parser.add_argument("--depth", type=Path, required=True, help="depth image (float32 TIFF, metres)")
    parser.add_argument("--out", type=Path, required=True, help="PNG to write")
    parser.add_argument("--annotations", type=Path, default=None, help="Cornell cpos.txt or Jacquard *_grasps.txt")
    parser.add_argument("--crop-size", type=int, default=None,
                        help="override the model file's crop size (0 = whole image)")


def run(args: argparse.Namespace) -> int:
    """Run ``mtf-grasp predict``."""
    model, meta = load_model(args.checkpoint)
    crop_size = meta["crop_size"] if args.crop_size is None else (args.crop_size or None)
    rgb = read_rgb(args.rgb)
    depth = read_depth_tiff(args.depth)
    if depth.shape != rgb.shape[:2]:
        raise ValueError(f"depth {args.depth} is {depth.shape[::-1]} but RGB {args.rgb} is {rgb.shape[1::-1]}")
    annotations = None if args.annotations is None else read_annotations(args.annotations)
    prediction = predict_image(model, rgb, depth, int(meta["image_size"]), crop_size, annotations)  # type: ignore[arg-type]

    canvas = draw_prediction(rgb, prediction)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(args.out), canvas[:, :, ::-1]):
        raise ValueError(f"could not write {args.out}")
    left, top, side = prediction.crop
    print(f"crop {side}x{side} px at ({left}, {top}), model input {meta['image_size']} px, model {meta['model']}")
    if prediction.grasp is None:
        print("no grasp found: no quality peak above the decoding threshold")
    else:
        g = prediction.grasp
        print(
            f"grasp centre ({g.x:.1f}, {g.y:.1f}) px, angle {math.degrees(g.angle):.1f} deg, "
            f"opening {g.length:.1f} px, jaw {g.width:.1f} px, quality {prediction.quality:.2f}"
        )
    if prediction.success is not None:
        print(f"against {len(annotations)} annotated rectangles: {'success' if prediction.success else 'failure'}")  # type: ignore[arg-type]
    print(f"wrote {args.out}")
    return 0

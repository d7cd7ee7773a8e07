"""``mtf-grasp predict``: the top grasp of a trained model on one RGB-D image, drawn and printed.

The model file is any ``model.pt`` (:func:`mtf_grasp_app.grasp.checkpoint.load_model`): of
``mtf-grasp train-central`` or of a federated run. Preprocessing is the training pipeline's
(:func:`mtf_grasp_app.data.preprocess.preprocess_sample`) with the file's image size and crop
size. The crop's centre cannot be the mean of the ground-truth rectangles as in training when
there are none, so:

* with ``--annotations`` (Cornell ``cpos.txt`` or Jacquard ``grasps.txt``, chosen by the file
  name: ``*grasps.txt`` and a robot folder's ``*_grasps.jacquard.txt`` are Jacquard, any other
  ``*.txt`` Cornell) the crop is centred on the mean of their vertices, exactly as in training;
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
from pathlib import Path

import cv2
import numpy as np
import torch

from mtf_grasp_app.commands.overlays import Prediction, draw_prediction, to_image_grasp, top_grasp
from mtf_grasp_app.data.cornell import read_rectangles
from mtf_grasp_app.data.images import read_depth, read_rgb
from mtf_grasp_app.data.jacquard import read_jacquard_grasps
from mtf_grasp_app.data.preprocess import crop_window, image_to_model, preprocess_sample
from mtf_grasp_app.errors import ArgumentError, DataError
from mtf_grasp_app.grasp.checkpoint import load_model
from mtf_grasp_app.grasp.metric import is_grasp_success

__all__ = ["Prediction", "configure_parser", "draw_prediction", "predict_image", "read_annotations", "run"]

def read_annotations(path: str | Path) -> np.ndarray:
    """Read ground-truth rectangles ``(k, 4, 2)`` from a Cornell ``cpos.txt`` or Jacquard ``grasps.txt``."""
    path = Path(path)
    if path.name.endswith(("grasps.txt", "_grasps.jacquard.txt")):
        rectangles = read_jacquard_grasps(path)
    elif path.suffix == ".txt":
        rectangles, _ = read_rectangles(path)
    else:
        raise ArgumentError(f"--annotations {path}: expected a Cornell cpos.txt or a Jacquard *_grasps.txt")
    if len(rectangles) == 0:
        raise DataError(f"annotations {path}: no usable rectangle")
    return rectangles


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
    model_grasp, quality = top_grasp(maps)
    if model_grasp is None:
        return Prediction(None, None, None, crop, transform, annotations, False if annotations is not None else None)
    success = None
    if annotations is not None:
        success = bool(is_grasp_success(model_grasp, image_to_model(annotations, transform)))
    return Prediction(
        to_image_grasp(model_grasp, transform), quality, model_grasp, crop, transform,
        annotations, success,
    )


def configure_parser(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``mtf-grasp predict``."""
    parser.add_argument("--checkpoint", type=Path, required=True,
                        help="model.pt of train-central or of a federated run (or the folder holding it)")
    parser.add_argument("--rgb", type=Path, required=True, help="colour image (PNG)")
    parser.add_argument("--depth", type=Path, required=True,
                        help="depth image: float TIFF or .npy of metres, or 16-bit PNG of millimetres")
    parser.add_argument("--out", type=Path, required=True, help="PNG to write")
    parser.add_argument("--annotations", type=Path, default=None, help="Cornell cpos.txt or Jacquard *_grasps.txt")
    parser.add_argument("--crop-size", type=int, default=None,
                        help="override the model file's crop size (0 = whole image)")


def run(args: argparse.Namespace) -> int:
    """Run ``mtf-grasp predict``."""
    model, meta = load_model(args.checkpoint)
    crop_size = meta["crop_size"] if args.crop_size is None else (args.crop_size or None)
    rgb = read_rgb(args.rgb)
    depth = read_depth(args.depth)
    if depth.shape != rgb.shape[:2]:
        raise ArgumentError(f"--depth {args.depth} is {depth.shape[::-1]} px but --rgb {args.rgb} is "
                            f"{rgb.shape[1::-1]} px: give the two images of one view")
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

"""``mtf-grasp predict``: coordinates back in original pixels, drawing, real samples."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from torch import nn

from mtf_grasp_app.commands import main
from mtf_grasp_app.commands.predict import draw_prediction, predict_image, read_annotations
from mtf_grasp_app.data.preprocess import model_to_image
from mtf_grasp_app.grasp.checkpoint import load_model, save_model
from mtf_grasp_app.grasp.geometry import Grasp
from mtf_grasp_app.grasp.models import build_model
from mtf_grasp_app.settings import RunSettings
from tests.helpers import FixedMaps


def test_predicted_grasp_is_mapped_back_to_original_pixels():
    size, crop = 32, 64
    rgb = np.full((120, 160, 3), 90, np.uint8)
    depth = np.full((120, 160), 0.8, np.float32)
    in_model = Grasp(12.0, 20.0, 0.5, 14.0, 7.0)
    annotations = np.stack([Grasp(50.0, 70.0, 0.2, 20.0, 8.0).corners()]).astype(np.float32)
    prediction = predict_image(FixedMaps(in_model, size), rgb, depth, size, crop, annotations)

    # crop centred on the annotations' vertex mean (50, 70): left = floor(50 - 31.5 + 0.5) = 19
    assert prediction.crop == (19, 39, 64)
    assert prediction.transform == (19.0, 39.0, 0.5)
    found = prediction.model_grasp
    assert found is not None and prediction.grasp is not None
    x, y = model_to_image([[found.x, found.y]], prediction.transform)[0]
    assert (prediction.grasp.x, prediction.grasp.y) == pytest.approx((x, y))
    assert prediction.grasp.length == pytest.approx(found.length * 2)
    assert prediction.grasp.angle == found.angle
    # the decoded grasp sits on the rendered one (blur and peak picking move it by < 1 px)
    assert abs(found.x - 12.0) < 1.0 and abs(found.y - 20.0) < 1.0
    assert abs(math.degrees(found.angle) - math.degrees(0.5)) < 3.0
    assert prediction.success is False  # far from the annotation
    assert prediction.quality is not None and prediction.quality > 0.2

    canvas = draw_prediction(rgb, prediction)
    assert canvas.shape == (64, 64, 3)
    assert (canvas != 90).any(axis=2).sum() > 0  # something was drawn


def test_no_grasp_is_reported_as_none():
    class Zeros(nn.Module):
        def forward(self, x):
            return torch.zeros(len(x), 4, x.shape[2], x.shape[3])

    rgb = np.zeros((60, 80, 3), np.uint8)
    depth = np.ones((60, 80), np.float32)
    prediction = predict_image(Zeros(), rgb, depth, 16, None)
    assert prediction.grasp is None and prediction.success is None
    assert prediction.crop == (0, -10, 80)  # whole image, padded to a square
    assert draw_prediction(rgb, prediction).shape == (80, 80, 3)


def test_read_annotations_picks_the_format_by_name(tmp_path: Path):
    cornell = tmp_path / "pcd0001cpos.txt"
    cornell.write_text("1 2\r\n3 2\r\n3 5\r\n1 5\r\n")
    np.testing.assert_array_equal(read_annotations(cornell), [[[1, 2], [3, 2], [3, 5], [1, 5]]])
    jacquard = tmp_path / "0_abc_grasps.txt"
    jacquard.write_text("10;20;0;8;4\n")
    rect = read_annotations(jacquard)
    assert rect.shape == (1, 4, 2)
    assert Grasp.from_corners(rect[0]).length == pytest.approx(8.0)
    with pytest.raises(ValueError, match="expected a Cornell cpos.txt"):
        read_annotations(tmp_path / "grasps.json")


@pytest.fixture()
def untrained_checkpoint(tmp_path: Path) -> Path:
    torch.manual_seed(0)
    config = RunSettings(model="ggcnn", image_size=96, crop_size=224).to_run_config()
    return save_model(tmp_path / "model.pt", build_model("ggcnn").state_dict(), config, input_crop_size=224)


def test_predict_on_a_real_cornell_sample(cornell_dir: Path, untrained_checkpoint: Path, tmp_path: Path, capsys):
    folder = cornell_dir / "01"
    out = tmp_path / "pred" / "pcd0100.png"
    code = main([
        "predict", "--checkpoint", str(untrained_checkpoint), "--rgb", str(folder / "pcd0100r.png"),
        "--depth", str(folder / "pcd0100d.tiff"), "--annotations", str(folder / "pcd0100cpos.txt"),
        "--out", str(out),
    ])
    assert code == 0
    image = cv2.imread(str(out))
    assert image is not None and image.shape == (224, 224, 3)
    printed = capsys.readouterr().out
    assert "crop 224x224 px" in printed and f"wrote {out}" in printed
    assert "against 4 annotated rectangles" in printed


def test_predict_on_a_real_jacquard_view_uses_the_whole_image(jacquard_dir: Path, tmp_path: Path, capsys):
    torch.manual_seed(0)
    config = RunSettings(model="ggcnn", image_size=96, dataset="jacquard").to_run_config()
    checkpoint = save_model(tmp_path / "j.pt", build_model("ggcnn").state_dict(), config, input_crop_size=None)
    stem = jacquard_dir / "1a9fa4c269cfcc1b738e43095496b061" / "0_1a9fa4c269cfcc1b738e43095496b061"
    out = tmp_path / "j.png"
    code = main([
        "predict", "--checkpoint", str(checkpoint), "--rgb", f"{stem}_RGB.png",
        "--depth", f"{stem}_perfect_depth.tiff", "--annotations", f"{stem}_grasps.txt", "--out", str(out),
    ])
    assert code == 0
    image = cv2.imread(str(out))
    assert image is not None and image.shape == (1024, 1024, 3)
    assert "crop 1024x1024 px at (0, 0)" in capsys.readouterr().out


def _predict_on_a_synthetic_view(checkpoint: Path, data_dir: Path, out: Path) -> None:
    """Run ``mtf-grasp predict`` on the first view of a synthetic set (Cornell layout)."""
    folder = data_dir / "01"
    code = main([
        "predict", "--checkpoint", str(checkpoint), "--rgb", str(folder / "pcd0100r.png"),
        "--depth", str(folder / "pcd0100d.tiff"), "--annotations", str(folder / "pcd0100cpos.txt"),
        "--out", str(out),
    ])
    assert code == 0
    image = cv2.imread(str(out))
    assert image is not None and image.shape == (224, 224, 3)  # the crop the model was trained on


def test_predict_loads_the_model_of_train_central(tiny_synthetic: Path, tmp_path: Path, capsys):
    run = tmp_path / "central"
    code = main([
        "train-central", "--data-dir", str(tiny_synthetic), "--image-size", "32", "--crop-size", "224",
        "--epochs", "1", "--batch-size", "8", "--threads", "1", "--out", str(run),
    ])
    assert code == 0
    capsys.readouterr()
    _predict_on_a_synthetic_view(run / "model.pt", tiny_synthetic, tmp_path / "central.png")
    printed = capsys.readouterr().out
    assert "crop 224x224 px" in printed and "model input 32 px, model grconvnet-lite" in printed
    annotated = len(read_annotations(tiny_synthetic / "01" / "pcd0100cpos.txt"))
    assert annotated >= 3 and f"against {annotated} annotated rectangles" in printed


@pytest.mark.slow
def test_predict_loads_the_model_of_a_federated_run(tiny_synthetic: Path, tmp_path: Path, capsys, monkeypatch):
    # the real ServerApp and ClientApp in one process (see tests/federation/test_reliability.py)
    import json

    from mtf_grasp_app.federation.run import server_test_set
    from mtf_grasp_app.grasp.training import evaluate
    from mtf_grasp_app.settings import load_settings
    from tests.federation.test_reliability import run_config, serve

    monkeypatch.setenv("MTF_GRASP_THREADS", "1")
    config = run_config(tiny_synthetic, tmp_path, "fed", **{"num-server-rounds": 1})
    serve(config)
    model_file = tmp_path / "fed" / "model.pt"
    model, meta = load_model(model_file)
    assert (meta["model"], meta["image_size"], meta["crop_size"]) == ("grconvnet-lite", 32, 224)
    recorded = meta["config"]
    assert (recorded["dataset"], recorded["strategy"], recorded["num-server-rounds"]) == ("synthetic", "mtf-avg", 1)
    assert recorded == load_settings(config).to_run_config()
    # it is the final global model: it scores what the run recorded on the server's test set
    final = json.loads((tmp_path / "fed" / "results.json").read_text())["final"]
    scored = evaluate(model, server_test_set(load_settings(config)))
    assert scored.accuracy == final["accuracy"]
    assert scored.loss == pytest.approx(final["loss"], rel=1e-5)
    capsys.readouterr()
    _predict_on_a_synthetic_view(model_file, tiny_synthetic, tmp_path / "fed.png")
    printed = capsys.readouterr().out
    assert "crop 224x224 px" in printed and "model input 32 px, model grconvnet-lite" in printed


def test_jacquard_models_of_both_writers_store_no_crop(jacquard_dir: Path, tmp_path: Path, capsys):
    # train-central and the federated recorder follow one rule: Jacquard's whole images, crop None
    from flwr.app import ArrayRecord

    from mtf_grasp_app.federation.results import RunRecorder

    code = main([
        "train-central", "--dataset", "jacquard", "--data-dir", str(jacquard_dir), "--image-size", "32",
        "--epochs", "1", "--test-fraction", "0.2", "--threads", "1", "--out", str(tmp_path / "central"),
    ])
    assert code == 0
    assert load_model(tmp_path / "central")[1]["crop_size"] is None
    settings = RunSettings(dataset="jacquard", data_dir=str(jacquard_dir), image_size=32, crop_size=224)
    recorder = RunRecorder(tmp_path / "fed", settings, 0, 0)
    recorder.save_model(ArrayRecord(build_model(settings.model).state_dict()))
    assert load_model(tmp_path / "fed")[1]["crop_size"] is None

    stem = jacquard_dir / "1a9fa4c269cfcc1b738e43095496b061" / "0_1a9fa4c269cfcc1b738e43095496b061"
    capsys.readouterr()
    assert main(["predict", "--checkpoint", str(tmp_path / "fed" / "model.pt"), "--rgb", f"{stem}_RGB.png",
                 "--depth", f"{stem}_perfect_depth.tiff", "--out", str(tmp_path / "fed.png")]) == 0
    assert "crop 1024x1024 px at (0, 0)" in capsys.readouterr().out

"""``mtf-grasp evaluate``: accuracy of a saved model, per-image figures checked against the metric."""

from __future__ import annotations

import csv
import json
import math
import re
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import torch
from torch import nn

from mtf_grasp_app.commands import main
from mtf_grasp_app.commands.evaluate import CSV_COLUMNS, ImageResult, worst_first
from mtf_grasp_app.commands.predict import predict_image, read_annotations
from mtf_grasp_app.data import loading
from mtf_grasp_app.data.dataset import GraspDataset
from mtf_grasp_app.data.images import load_rgbd
from mtf_grasp_app.grasp.checkpoint import MODEL_FILE, load_model, save_model
from mtf_grasp_app.grasp.geometry import Grasp
from mtf_grasp_app.grasp.metric import angle_difference, match_grasp, rectangle_iou
from mtf_grasp_app.grasp.models import build_model
from mtf_grasp_app.grasp.stats import describe_share, few_images_note, wilson_interval
from mtf_grasp_app.grasp.targets import render_targets
from mtf_grasp_app.grasp.training import evaluate
from mtf_grasp_app.settings import RunSettings
from tests.helpers import FixedMaps, data_spec, serve_builtin_set_from


@pytest.fixture(autouse=True)
def _one_thread(monkeypatch):
    monkeypatch.setenv("MTF_GRASP_THREADS", "1")
    torch.set_num_threads(1)


def _evaluate(*args: str) -> int:
    return main(["evaluate", "--threads", "1", *args])


def _rows(out: Path) -> list[dict[str, str]]:
    with (out / "per-image.csv").open(newline="") as handle:
        reader = csv.DictReader(handle)
        assert tuple(reader.fieldnames or ()) == CSV_COLUMNS
        return list(reader)


def _summary(out: Path) -> dict[str, Any]:
    return json.loads((out / "summary.json").read_text())


def _annotations_of(rgb_file: str) -> np.ndarray:
    """The rectangles of a sample, read from its annotation file (Cornell layout or Jacquard)."""
    if rgb_file.endswith("_RGB.png"):
        return read_annotations(rgb_file[: -len("_RGB.png")] + "_grasps.txt")
    return read_annotations(rgb_file[: -len("r.png")] + "cpos.txt")


def assert_rows_follow_the_metric(rows: list[dict[str, str]]) -> int:
    """Rescore each row's printed grasp (original pixels) on its annotation file; return the successes."""
    for row in rows:
        truths = _annotations_of(row["file"])
        assert int(row["ground_truths"]) == len(truths)
        if row["x"] == "":
            assert row["success"] == "0" and row["iou"] == "" and row["match"] == ""
            continue
        grasp = Grasp(float(row["x"]), float(row["y"]), math.radians(float(row["angle_deg"])),
                      float(row["opening"]), float(row["jaw"]))
        rescored = match_grasp(grasp, truths)
        assert rescored.success == (row["success"] == "1"), row["sample_id"]
        # evaluate scores in model-input pixels against float32 rectangles (as training does), this
        # rescoring in original pixels against the file's values: they agree to float32 rounding,
        # which on Jacquard's 2-pixel rectangles at 96 px turns an angle by ~1e-4 degrees. The
        # row's figures are those of the rectangle it names, and no rectangle matches better.
        truth = truths[int(row["match"])]
        for iou, angle in ((rectangle_iou(grasp, truth), angle_difference(grasp, truth)),
                           (rescored.iou, rescored.angle_difference)):
            assert iou == pytest.approx(float(row["iou"]), abs=1e-4), row["sample_id"]
            assert math.degrees(angle) == pytest.approx(float(row["angle_error_deg"]), abs=1e-3), row["sample_id"]
        if not np.array_equal(truth, truths[rescored.index]):  # a tie up to rounding: Jacquard's jaw-size duplicates
            assert len(truths) > 1
        assert float(row["truth_opening"]) == pytest.approx(float(np.linalg.norm(truth[1] - truth[0])), rel=1e-5)
        assert 0.0 <= float(row["quality"])
    return sum(row["success"] == "1" for row in rows)


# ------------------------------------------------------------------- a model trained a few steps
@pytest.fixture(scope="module")
def central_run(tiny_synthetic: Path, tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("central") / "run"
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("MTF_GRASP_CACHE", str(tmp_path_factory.getbasetemp() / "cache"))
        # not the default seed and test fraction: evaluate must take the held-out split from the model file
        code = main(["train-central", "--data-dir", str(tiny_synthetic), "--image-size", "32", "--crop-size", "224",
                     "--epochs", "2", "--batch-size", "8", "--threads", "1", "--seed", "5",
                     "--test-fraction", "0.2", "--out", str(run)])
    assert code == 0
    return run


@pytest.mark.slow
def test_the_held_out_accuracy_is_what_train_central_measured(central_run: Path, tiny_synthetic: Path,
                                                              tmp_path: Path, capsys):
    out = tmp_path / "eval"
    assert _evaluate("--checkpoint", str(central_run), "--data-dir", str(tiny_synthetic), "--out", str(out)) == 0
    history = json.loads((central_run / "history.json").read_text())
    summary = _summary(out)
    assert summary["count"] == history["num_test"] == 6  # round(28 * 0.2)
    assert summary["accuracy"] == history["final_accuracy"]
    assert summary["checkpoint"]["path"] == str(central_run / MODEL_FILE)
    assert (summary["checkpoint"]["model"], summary["checkpoint"]["image_size"]) == ("grconvnet-lite", 32)
    assert summary["checkpoint"]["config"]["data-dir"] == str(tiny_synthetic)  # a data-dir set, not the built-in one
    assert summary["data"]["synthetic-version"] is None
    held_out = summary["data"]["held-out"]
    assert summary["data"]["split"] == "held-out"
    assert (held_out["split"], held_out["test-fraction"], held_out["seed"]) == ("image-wise", 0.2, 5)
    assert {held_out[f"{key}-from"] for key in ("split", "test-fraction", "seed")} == {"the model file"}
    rows = _rows(out)
    data = loading.load_data(data_spec(data_dir=tiny_synthetic, image_size=32, seed=5, test_fraction=0.2))
    assert data.test.sample_ids != loading.load_data(data_spec(data_dir=tiny_synthetic, image_size=32)).test.sample_ids
    assert [r["sample_id"] for r in rows] == data.test.sample_ids
    assert assert_rows_follow_the_metric(rows) == summary["successes"]
    assert f"grasp accuracy {summary['accuracy']:.1%}" in capsys.readouterr().out
    # the command line still wins over the model file
    assert _evaluate("--checkpoint", str(central_run), "--data-dir", str(tiny_synthetic), "--seed", "0",
                     "--out", str(tmp_path / "seed0")) == 0
    held_out = _summary(tmp_path / "seed0")["data"]["held-out"]
    assert (held_out["seed"], held_out["seed-from"], held_out["test-fraction-from"]) == (
        0, "--seed / --run-config", "the model file")


def test_a_format_1_model_file_is_scored_on_the_held_out_split_it_records(central_run: Path, tiny_synthetic: Path,
                                                                          tmp_path: Path):
    # train-central's model written as train-central wrote it before the run config was stored whole
    model, meta = load_model(central_run)
    assert meta["config"]["seed"] == 5 and meta["config"]["test-fraction"] == 0.2
    old = tmp_path / "old.pt"
    torch.save({"format": 1, "model": meta["model"], "image_size": 32, "crop_size": 224, "standardise_input": False,
                "state_dict": model.state_dict(), "dataset": "synthetic", "synthetic_version": None,
                "split": "image-wise", "test_fraction": 0.2, "seed": 5, "epochs": 2, "test_accuracy": 0.5}, old)
    for checkpoint, out in ((central_run, tmp_path / "new"), (old, tmp_path / "old")):
        assert _evaluate("--checkpoint", str(checkpoint), "--data-dir", str(tiny_synthetic), "--out", str(out)) == 0
    new_summary, old_summary = _summary(tmp_path / "new"), _summary(tmp_path / "old")
    assert old_summary["count"] == new_summary["count"] == 6
    assert old_summary["accuracy"] == new_summary["accuracy"]
    assert _rows(tmp_path / "old") == _rows(tmp_path / "new")
    held_out = old_summary["data"]["held-out"]
    assert (held_out["split"], held_out["test-fraction"], held_out["seed"]) == ("image-wise", 0.2, 5)
    assert {held_out[f"{key}-from"] for key in ("split", "test-fraction", "seed")} == {"the model file"}
    assert held_out["synthetic-images-from"] == "the settings' default"  # format 1 did not record it


def test_all_images_and_max_images(central_run: Path, tiny_synthetic: Path, tmp_path: Path):
    out = tmp_path / "eval"
    assert _evaluate("--checkpoint", str(central_run / MODEL_FILE), "--data-dir", str(tiny_synthetic),
                     "--split", "all", "--max-images", "10", "--worst", "3", "--out", str(out)) == 0
    rows = _rows(out)
    assert [r["sample_id"] for r in rows] == [f"pcd{100 + i:04d}" for i in range(10)]  # the dataset's order
    summary = _summary(out)
    assert summary["count"] == 10 and summary["data"]["held-out"] is None
    assert len(summary["files"]["overlays"]) == 3
    for name in summary["files"]["overlays"]:
        image = cv2.imread(str(out / name))
        assert image is not None and image.shape == (224, 224, 3)  # the crop the model saw
    assert_rows_follow_the_metric(rows)
    # a rerun with fewer overlays leaves none of the old ones behind
    assert _evaluate("--checkpoint", str(central_run), "--data-dir", str(tiny_synthetic), "--split", "all",
                     "--worst", "1", "--out", str(out)) == 0
    assert len(list(out.glob("worst-*.png"))) == 1 and len(_rows(out)) == 28


class _LookupMaps(nn.Module):
    """A "model" that answers each known input with the target maps of a chosen grasp."""

    def __init__(self, answers: dict[bytes, np.ndarray]) -> None:
        super().__init__()
        self.answers = answers
        self.anchor = nn.Parameter(torch.zeros(1))  # so that it has a parameter, like a network

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.stack([torch.from_numpy(self.answers[sample.numpy().tobytes()]) for sample in x])


def test_csv_figures_are_the_metric_of_each_grasp_with_successes_and_failures(tiny_synthetic: Path, tmp_path: Path,
                                                                           monkeypatch, capsys):
    # every second image is answered with its first ground-truth grasp, the others with that
    # grasp turned by 60 degrees (an angle failure) or moved off the object (an IoU failure)
    data = loading.load_data(data_spec(data_dir=tiny_synthetic, image_size=32))
    answers: dict[bytes, np.ndarray] = {}
    for part in (data.train, data.test):
        for row in range(len(part)):
            truth = Grasp.from_corners(part.grasps[row][0])
            index = int(part.sample_ids[row][3:]) - 100
            if index % 4 == 1:
                truth = Grasp(truth.x, truth.y, truth.angle + math.radians(60), truth.length, truth.width)
            elif index % 4 == 3:
                truth = Grasp(truth.x + 2 * truth.length, truth.y, truth.angle, truth.length, truth.width)
            answers[np.asarray(part.inputs[row], dtype=np.float32).tobytes()] = render_targets(truth.corners()[None],
                                                                                             32)
    lookup = _LookupMaps(answers)
    meta = {"format": 1, "model": "ggcnn-lite", "image_size": 32, "crop_size": 224, "dataset": "synthetic"}
    monkeypatch.setattr("mtf_grasp_app.commands.evaluate.load_model", lambda path: (lookup, meta))
    out = tmp_path / "eval"
    assert _evaluate("--checkpoint", str(tmp_path / "any.pt"), "--data-dir", str(tiny_synthetic), "--split", "all",
                     "--batch-size", "5", "--worst", "2", "--out", str(out)) == 0
    rows = _rows(out)
    successes = assert_rows_follow_the_metric(rows)
    summary = _summary(out)
    assert 0 < successes < len(rows) == 28 and summary["successes"] == successes
    assert summary["accuracy"] == successes / 28
    # the same verdicts as training's own evaluation of the same model
    train, test = (evaluate(lookup, GraspDataset(part)) for part in (data.train, data.test))
    assert round(train.accuracy * len(data.train)) + round(test.accuracy * len(data.test)) == successes
    by_id = {r["sample_id"]: r for r in rows}
    assert any(by_id[f"pcd{100 + i:04d}"]["success"] == "1" for i in range(0, 28, 2))  # answered with a truth
    per_category = summary["per-category"]
    assert sum(c["count"] for c in per_category.values()) == 28 and len(per_category) == 7
    worst = [name.split("-", 2)[2][: -len(".png")] for name in summary["files"]["overlays"]]
    assert all(by_id[sample]["success"] == "0" for sample in worst)
    # every accuracy printed and written with its 95 % Wilson interval; 28 images are flagged as few
    printed = capsys.readouterr().out
    assert summary["accuracy-interval-95"] == list(wilson_interval(successes, 28))
    assert f"grasp accuracy {describe_share(successes, 28)}, no grasp found on" in printed
    assert summary["few-images"] == few_images_note(28) and "n=28: ±" in printed
    for name, row in per_category.items():
        assert row["successes"] == sum(r["success"] == "1" for r in rows if r["category"] == name)
        assert row["interval-95"] == list(wilson_interval(row["successes"], row["count"]))
        assert f"  {name:<20} {describe_share(row['successes'], row['count'])}\n" in printed


def test_worst_first_puts_missing_grasps_then_low_overlaps_first():
    def result(success: bool, iou: float | None, angle: float | None) -> ImageResult:
        return ImageResult("s", "f", "c", success, iou, angle, None, 1, None, None, None, None, None, None, None)

    results = [result(True, 0.3, 5.0), result(False, 0.5, 40.0), result(False, None, None),
               result(False, 0.1, 10.0), result(False, 0.1, 50.0), result(True, 0.9, 1.0)]
    assert worst_first(results) == [2, 4, 3, 1, 0, 5]


# ------------------------------------------------------------------- real samples
@pytest.fixture()
def untrained(tmp_path: Path):
    def write(crop_size: int | None) -> Path:
        torch.manual_seed(0)
        config = RunSettings(model="ggcnn-lite", image_size=96).to_run_config()
        return save_model(tmp_path / f"untrained-{crop_size}.pt", build_model("ggcnn-lite").state_dict(), config,
                          input_crop_size=crop_size)
    return write


def _format_1_model_file(path: Path, **fields: Any) -> Path:
    """A model file as every writer wrote it before the run config was stored whole (format 1)."""
    torch.manual_seed(0)
    torch.save({"format": 1, "model": "ggcnn-lite", "image_size": 32, "crop_size": 224, "standardise_input": False,
                "state_dict": build_model("ggcnn-lite").state_dict(), "dataset": "synthetic", "seed": 0, **fields},
               path)
    return path


@pytest.mark.parametrize(("recorded", "flag", "scored"), [
    ({}, [], 1),                                  # a format-1 file from before the field: the built-in set of its time
    ({"synthetic_version": 2}, [], 2),            # what the model was trained on
    ({"synthetic_version": None}, [], 3),         # trained on a data-dir set: the settings' default
    ({"synthetic_version": 1}, ["--synthetic-version", "3"], 3),  # the flag wins
    ({"config": {"synthetic-version": 2}}, [], 2),                      # the run config a model file holds
    ({"config": {"synthetic-version": 2}}, ["--synthetic-version", "1"], 1),
])
def test_the_built_in_set_is_scored_with_the_labels_the_model_was_trained_on(
        recorded: dict[str, Any], flag: list[str], scored: int, tiny_synthetic: Path, tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch) -> None:
    asked = serve_builtin_set_from(tiny_synthetic, monkeypatch)
    if "config" in recorded:
        torch.manual_seed(0)
        config = {**RunSettings(model="ggcnn-lite", image_size=32).to_run_config(), **recorded["config"]}
        checkpoint = save_model(tmp_path / "model.pt", build_model("ggcnn-lite").state_dict(), config,
                                input_crop_size=224)
    else:
        checkpoint = _format_1_model_file(tmp_path / "model.pt", **recorded)
    out = tmp_path / "eval"
    assert _evaluate("--checkpoint", str(checkpoint), "--run-config", "synthetic-images=28", "--max-images", "2",
                     "--worst", "0", "--out", str(out), *flag) == 0
    assert {version for _, version in asked} == {scored}
    assert _summary(out)["data"]["synthetic-version"] == scored


def test_on_every_real_cornell_sample(cornell_dir: Path, untrained, tmp_path: Path, monkeypatch):
    checkpoint = untrained(224)
    out = tmp_path / "cornell"
    assert _evaluate("--checkpoint", str(checkpoint), "--dataset", "cornell", "--data-dir", str(cornell_dir),
                     "--split", "all", "--out", str(out)) == 0
    rows = _rows(out)
    assert [r["sample_id"] for r in rows] == [f"pcd{i:04d}" for i in range(100, 112)]
    assert_rows_follow_the_metric(rows)
    assert _summary(out)["count"] == 12 and len(_summary(out)["files"]["overlays"]) == 8

    # a model that always answers one grasp near the crop centre: a grasp on every image, and it
    # is the grasp mtf-grasp predict finds on the same image, in the same original pixels
    fixed = FixedMaps(Grasp(50.0, 44.0, 0.4, 24.0, 12.0), 96)
    meta = {"format": 1, "model": "ggcnn-lite", "image_size": 96, "crop_size": 224, "dataset": "synthetic"}
    monkeypatch.setattr("mtf_grasp_app.commands.evaluate.load_model", lambda path: (fixed, meta))
    assert _evaluate("--checkpoint", str(checkpoint), "--dataset", "cornell", "--data-dir", str(cornell_dir),
                     "--split", "all", "--out", str(out)) == 0
    rows = _rows(out)
    assert all(r["x"] != "" for r in rows)
    assert_rows_follow_the_metric(rows)
    records = loading.dataset_records(data_spec("cornell", cornell_dir))[0]
    for record, row in zip(records[:3], rows, strict=False):
        rgb, depth = load_rgbd(record)
        predicted = predict_image(fixed, rgb, depth, 96, 224, read_annotations(
            cornell_dir / "01" / f"{record.sample_id}cpos.txt"))
        assert predicted.grasp is not None and row["sample_id"] == record.sample_id
        assert (float(row["x"]), float(row["y"])) == pytest.approx((predicted.grasp.x, predicted.grasp.y), abs=1e-6)
        assert float(row["opening"]) == pytest.approx(predicted.grasp.length, rel=1e-6)
        assert (row["success"] == "1") == predicted.success


def test_on_every_real_jacquard_view(jacquard_dir: Path, untrained, tmp_path: Path):
    out = tmp_path / "jacquard"
    assert _evaluate("--checkpoint", str(untrained(None)), "--dataset", "jacquard", "--data-dir", str(jacquard_dir),
                     "--split", "all", "--worst", "1", "--out", str(out)) == 0
    rows = _rows(out)
    assert len(rows) == 5 and all(r["file"].endswith("_RGB.png") for r in rows)
    assert_rows_follow_the_metric(rows)
    summary = _summary(out)
    assert summary["data"]["crop-size"] is None  # Jacquard: whole images
    image = cv2.imread(str(out / summary["files"]["overlays"][0]))
    assert image is not None and image.shape == (1024, 1024, 3)


# ------------------------------------------------------------------- a federated run's model
@pytest.fixture(scope="module")
def federated_run(tiny_synthetic: Path, tmp_path_factory) -> Path:
    """One round of the real ServerApp and ClientApp in process (tests/federation/test_reliability.py)."""
    from tests.federation.test_reliability import run_config, serve

    out = tmp_path_factory.mktemp("federated")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("MTF_GRASP_THREADS", "1")
        patch.setenv("MTF_GRASP_CACHE", str(tmp_path_factory.getbasetemp() / "cache"))
        serve(run_config(tiny_synthetic, out, "fed", **{"num-server-rounds": 1}))
    return out / "fed"


@pytest.mark.slow
def test_a_federated_model_on_its_own_held_out_split(federated_run: Path, tiny_synthetic: Path, tmp_path: Path):
    out = tmp_path / "eval"
    assert _evaluate("--checkpoint", str(federated_run), "--data-dir", str(tiny_synthetic), "--out", str(out)) == 0
    summary = _summary(out)
    final = json.loads((federated_run / "results.json").read_text())["final"]
    assert summary["accuracy"] == final["accuracy"]
    assert summary["data"]["held-out"]["seed"] == 3  # the run's seed, read from its model.pt
    assert {summary["data"]["held-out"][f"{key}-from"] for key in ("split", "test-fraction", "seed")} == {
        "the model file"}
    assert summary["checkpoint"]["config"] == json.loads((federated_run / "results.json").read_text())["config"]
    assert_rows_follow_the_metric(_rows(out))


def _refused(capsys, pattern: str, *args: str) -> None:
    """``mtf-grasp evaluate args`` ends in exit status 2 and one line matching ``pattern``, no traceback."""
    assert _evaluate(*args) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert err.strip().splitlines()[-1].startswith("mtf-grasp evaluate: ")
    assert re.search(pattern, err.strip().splitlines()[-1]), err


def test_bad_input_is_refused_naming_the_file(federated_run: Path, central_run: Path, tiny_synthetic: Path,
                                              tmp_path: Path, capsys):
    out = str(tmp_path / "eval")
    _refused(capsys, "model file not found: .*missing.pt",
             "--checkpoint", str(tmp_path / "missing.pt"), "--out", out)
    _refused(capsys, r"checkpoint.pt: not an mtf-grasp checkpoint \(missing format",
             "--checkpoint", str(federated_run / "checkpoint.pt"), "--out", out)
    _refused(capsys, "results.json: not a readable model file, not a torch file",
             "--checkpoint", str(federated_run / "results.json"), "--out", out)
    _refused(capsys, r"run/model.pt: the model takes 32 px inputs, but image size 96",
             "--checkpoint", str(central_run), "--image-size", "96", "--out", out)
    _refused(capsys, r"run/model.pt: the model takes 32 px inputs, but image size 64",
             "--checkpoint", str(central_run), "--run-config", "image-size=64", "--out", out)
    _refused(capsys, re.escape(str(tmp_path / "nowhere")),
             "--checkpoint", str(central_run), "--dataset", "cornell", "--data-dir", str(tmp_path / "nowhere"),
             "--out", out)
    _refused(capsys, "needs data-dir",
             "--checkpoint", str(central_run), "--dataset", "jacquard", "--out", out)
    _refused(capsys, "--max-images must be >= 1",
             "--checkpoint", str(central_run), "--max-images", "0", "--out", out)
    # a model file whose recorded held-out split is not one: refused naming the file and the key
    model, meta = load_model(central_run)
    odd = save_model(tmp_path / "odd.pt", model.state_dict(), {**meta["config"], "split": "sideways"},
                     input_crop_size=meta["crop_size"])
    _refused(capsys, r"odd.pt: its recorded run config 'split'",
             "--checkpoint", str(odd), "--data-dir", str(tiny_synthetic), "--out", out)
    assert not (tmp_path / "eval").exists()  # nothing written on refusal

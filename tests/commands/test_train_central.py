"""Centralised training: per-epoch figures, baselines, checkpoint and the command."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from mtf_grasp_app.commands import main
from mtf_grasp_app.commands.train_central import (
    PAPER_SCHEDULE_EPOCHS,
    CentralSchedule,
    epoch_learning_rate,
    fixed_grasp_accuracy,
    train_central,
)
from mtf_grasp_app.data import loading
from mtf_grasp_app.data.dataset import GraspDataset
from mtf_grasp_app.data.loading import DataSplits
from mtf_grasp_app.data.preprocess import PreparedArrays
from mtf_grasp_app.grasp.checkpoint import load_model
from mtf_grasp_app.grasp.geometry import Grasp
from mtf_grasp_app.grasp.models import build_model
from mtf_grasp_app.grasp.training import evaluate
from mtf_grasp_app.settings import RunSettings, load_settings
from tests.data.test_loading import _write_cornell


@pytest.fixture(autouse=True)
def _isolated(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    monkeypatch.setenv("MTF_GRASP_CACHE", str(tmp_path / "cache"))
    loading.clear_loaded()
    torch.set_num_threads(1)
    yield
    loading.clear_loaded()


@pytest.fixture()
def tiny_dataset(tmp_path: Path) -> Path:
    return _write_cornell(tmp_path / "tiny", n=10)


@pytest.fixture(scope="module")
def small_synthetic(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Eight images of the built-in synthetic generator (one or two per class)."""
    from mtf_grasp_app.data.synthetic import generate_synthetic

    out = tmp_path_factory.mktemp("synthetic") / "small"
    return generate_synthetic(out, class_counts=[2, 1, 1, 1, 1, 1, 1], progress=False)


def test_train_central_reports_epochs_baselines_and_a_reloadable_checkpoint(tiny_dataset: Path, tmp_path: Path):
    out = tmp_path / "run"
    settings = load_settings({"data-dir": str(tiny_dataset), "image-size": 32, "crop-size": 64, "batch-size": 4,
                              "lr": 1e-3, "test-fraction": 0.2})
    result = train_central(settings, CentralSchedule(epochs=2, lr_schedule="cosine"), out=out)
    summary = dataclasses.asdict(result)
    assert summary["num_train"] == 8 and summary["num_test"] == 2
    assert [row["epoch"] for row in summary["epochs"]] == [1, 2]
    for row in summary["epochs"]:
        assert set(row) == {"epoch", "train_loss", "test_loss", "test_accuracy", "seconds", "lr"}
        assert np.isfinite(row["train_loss"]) and np.isfinite(row["test_loss"])
        assert 0.0 <= row["test_accuracy"] <= 1.0
    assert [row["lr"] for row in summary["epochs"]] == [1e-3, 0.5e-3]  # cosine over 2 epochs
    assert summary["final_accuracy"] == summary["epochs"][-1]["test_accuracy"]
    assert set(summary["baselines"]) == {"untrained", "fixed_grasp"}
    assert Path(summary["checkpoint"]) == out / "model.pt"
    assert json.loads((out / "history.json").read_text()) == json.loads(json.dumps(summary))

    model, meta = load_model(out / "model.pt")
    described = (meta["model"], meta["image_size"], meta["crop_size"], meta["dataset"])
    assert described == ("grconvnet-lite", 32, 64, "synthetic")
    data = loading.load_data(settings.data)
    reloaded = evaluate(model, GraspDataset(data.test), batch_size=32)
    assert reloaded.accuracy == summary["final_accuracy"]
    assert reloaded.loss == pytest.approx(summary["epochs"][-1]["test_loss"], rel=1e-5)


def test_untrained_baseline_is_the_initial_model(tiny_dataset: Path):
    settings = load_settings({"data-dir": str(tiny_dataset), "image-size": 32, "crop-size": 64, "test-fraction": 0.2,
                              "seed": 5})
    result = train_central(settings, CentralSchedule(epochs=0))
    torch.manual_seed(5)
    data = loading.load_data(settings.data)
    initial = evaluate(build_model(RunSettings().model), GraspDataset(data.test), batch_size=32)
    assert result.baselines["untrained"]["test_loss"] == pytest.approx(initial.loss, rel=1e-6)
    assert result.final_accuracy == initial.accuracy and result.epochs == []


def _data_with_test_grasps(test_grasps: list[np.ndarray], train_openings: list[float]) -> DataSplits:
    size = 32
    def prepared(grasps):
        n = len(grasps)
        return PreparedArrays(np.zeros((n, 4, size, size), np.float32), grasps, [f"s{i}" for i in range(n)],
                               [f"o{i}" for i in range(n)], ["tools"] * n, size, 64, np.zeros((n, 3)))
    train = [Grasp(10.0, 10.0, 0.7, w, 4.0).corners()[None].astype(np.float32) for w in train_openings]
    return DataSplits(prepared(train), prepared(test_grasps), ("tools",), ["tools"] * len(train), "synthetic",
                      Path("."))


def test_fixed_grasp_baseline_is_centred_horizontal_with_the_median_opening():
    centred = Grasp(15.5, 15.5, 0.0, 12.0, 6.0).corners()[None].astype(np.float32)
    rotated = Grasp(15.5, 15.5, 1.2, 12.0, 6.0).corners()[None].astype(np.float32)  # > 30° off
    away = Grasp(4.0, 4.0, 0.0, 12.0, 6.0).corners()[None].astype(np.float32)  # no overlap
    data = _data_with_test_grasps([centred, rotated, away, centred], train_openings=[8.0, 12.0, 30.0])
    accuracy, grasp = fixed_grasp_accuracy(data)
    assert accuracy == 0.5
    assert (grasp["x"], grasp["y"], grasp["angle"]) == (15.5, 15.5, 0.0)
    assert grasp["length"] == pytest.approx(12.0, abs=1e-4)


def test_command_on_generated_synthetic_data(small_synthetic: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    out = tmp_path / "cli"
    code = main([
        "train-central", "--data-dir", str(small_synthetic), "--image-size", "32", "--crop-size", "224",
        "--epochs", "1", "--batch-size", "4", "--test-fraction", "0.25", "--threads", "1", "--out", str(out),
    ])
    assert code == 0
    printed = capsys.readouterr().out
    assert "6 train / 2 test images, model grconvnet-lite" in printed
    assert "baseline untrained model" in printed and "baseline fixed grasp" in printed
    assert "final test accuracy" in printed
    assert (out / "model.pt").is_file() and (out / "history.json").is_file()


def test_learning_rate_schedules():
    assert [epoch_learning_rate(0.1, "constant", e, 4) for e in (1, 4)] == [0.1, 0.1]
    cosine = [epoch_learning_rate(0.1, "cosine", e, 4) for e in (1, 2, 3, 4)]
    assert cosine == pytest.approx([0.1, 0.1 * (1 + 2**-0.5) / 2, 0.05, 0.1 * (1 - 2**-0.5) / 2])
    with pytest.raises(ValueError, match="unknown lr_schedule 'step'"):
        epoch_learning_rate(0.1, "step", 1, 4)
    with pytest.raises(ValueError, match="unknown lr_schedule 'step'"):
        CentralSchedule(lr_schedule="step")  # before any data is loaded
    with pytest.raises(ValueError, match="epochs must be >= 0, got -1"):
        CentralSchedule(epochs=-1)


def test_the_default_schedule_has_the_compute_of_the_federated_paper_schedule():
    defaults, paper = CentralSchedule(), RunSettings()
    assert (defaults.epochs, defaults.lr_schedule) == (PAPER_SCHEDULE_EPOCHS, "cosine")
    # 10 rounds x (e_r + beta x e_t) epochs of the training set: the main job's 139,475 image passes
    epochs = paper.num_server_rounds * (paper.low_epochs + paper.beta * paper.top_epochs)
    assert defaults.epochs == epochs == 175 and defaults.epochs * 797 == 139_475


def test_defaults_come_from_the_run_settings_and_the_schedule(tiny_dataset: Path, tmp_path: Path):
    result = train_central(load_settings({"data-dir": str(tiny_dataset), "image-size": 32, "crop-size": 64}),
                           CentralSchedule(epochs=0))
    defaults = RunSettings()
    assert result.config["model"] == defaults.model and result.config["lr"] == defaults.lr
    assert result.config["central-epochs"] == 0 and result.config["central-lr-schedule"] == "cosine"


def test_sgd_momentum_reaches_the_central_training(tiny_dataset: Path):
    """``momentum`` is a run setting the robots train with; central training must use it too."""
    def final_loss(momentum: float) -> float:
        settings = load_settings({"data-dir": str(tiny_dataset), "image-size": 32, "crop-size": 64, "batch-size": 4,
                                  "test-fraction": 0.2, "optimizer": "sgd", "lr": 0.01, "momentum": momentum})
        result = train_central(settings, CentralSchedule(epochs=2, lr_schedule="constant"))
        assert result.config["momentum"] == momentum
        return result.epochs[-1]["train_loss"]

    assert final_loss(0.9) != final_loss(0.0)


def test_the_mirror_augmentation_reaches_the_central_training(tiny_dataset: Path):
    def final_loss(mirror: bool) -> float:
        settings = load_settings({"data-dir": str(tiny_dataset), "image-size": 32, "crop-size": 64, "batch-size": 4,
                                  "test-fraction": 0.2, "augment-mirror": mirror})
        result = train_central(settings, CentralSchedule(epochs=2, lr_schedule="constant"))
        assert result.config["augment-mirror"] is mirror
        return result.epochs[-1]["train_loss"]

    assert final_loss(True) != final_loss(False)

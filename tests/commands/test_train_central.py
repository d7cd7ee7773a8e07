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
    cross_validate,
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
from mtf_grasp_app.grasp.stats import describe_share, mean_interval, wilson_interval
from mtf_grasp_app.grasp.training import evaluate
from mtf_grasp_app.settings import ConfigError, RunSettings, load_settings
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
    described = (meta["model"], meta["image_size"], meta["crop_size"], meta["epochs"])
    assert described == ("grconvnet-lite", 32, 64, 2)
    assert meta["config"] == settings.to_run_config()  # the run config whole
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


def _fold_settings(data_dir: Path, **extra: object) -> RunSettings:
    return load_settings({"data-dir": str(data_dir), "image-size": 32, "crop-size": 64, "batch-size": 4, **extra})


def test_cross_validation_scores_every_image_once_by_a_model_that_never_trained_on_it(
        tiny_dataset: Path, monkeypatch: pytest.MonkeyPatch):
    from mtf_grasp_app.commands import train_central as module

    seen: list[tuple[list[str], list[str]]] = []
    real_train_central = module.train_central

    def spy(settings, schedule=None, out=None, data=None):
        seen.append((list(data.train.sample_ids), list(data.test.sample_ids)))
        assert out is None  # a fold writes no model.pt
        return real_train_central(settings, schedule, out=out, data=data)

    monkeypatch.setattr(module, "train_central", spy)
    result = module.cross_validate(_fold_settings(tiny_dataset), 3, "image", CentralSchedule(epochs=1))
    everything = sorted(f"pcd{100 + i:04d}" for i in range(10))
    assert [len(test) for _, test in seen] == [4, 3, 3]
    for train, test in seen:
        assert not set(train) & set(test) and sorted(train + test) == everything
    assert sorted(s for f in result.folds for s in f.sample_ids) == everything  # each image scored exactly once
    assert [f.sample_ids for f in result.folds] == [test for _, test in seen]
    assert result.pooled_count == 10 and result.pooled_successes == sum(f.successes for f in result.folds)
    assert result.pooled_interval == wilson_interval(result.pooled_successes, 10)
    for fold in result.folds:
        assert fold.accuracy == fold.successes / fold.num_test
        assert fold.interval == wilson_interval(fold.successes, fold.num_test)
    mean, half, _ = mean_interval([f.accuracy for f in result.folds])
    assert (result.mean_accuracy, result.mean_half_width) == (mean, half)
    assert result.config["central-folds"] == 3 and result.config["central-fold-by"] == "image"
    # the folds follow the seed
    reseeded = module.cross_validate(_fold_settings(tiny_dataset, seed=1), 3, "image", CentralSchedule(epochs=0))
    assert [f.sample_ids for f in reseeded.folds] != [f.sample_ids for f in result.folds]


def test_object_wise_folds_take_objects_from_a_z_txt_given_as_categories(tiny_dataset: Path):
    # objects_z.txt: images pcd0100 + pcd0101 are object 0, pcd0102 + pcd0103 object 1, ...
    settings = _fold_settings(tiny_dataset, categories=str(tiny_dataset / "objects_z.txt"))
    result = cross_validate(settings, 3, "object", CentralSchedule(epochs=0))
    assert result.num_objects == 5 and sorted(len(f.sample_ids) for f in result.folds) == [2, 4, 4]
    for fold in result.folds:
        assert {int(s[3:]) for s in fold.sample_ids} == {100 + 2 * int(o) + k for o in fold.object_ids for k in (0, 1)}
    assert sorted(o for f in result.folds for o in f.object_ids) == ["0", "1", "2", "3", "4"]


def test_object_wise_folds_on_real_cornell_images_never_split_an_object(cornell_dir: Path, tmp_path: Path):
    # The 12 genuine images (pcd0100-0111) with an object table in z.txt's layout: 4 objects of 3 views
    z_txt = tmp_path / "z.txt"
    z_txt.write_text("".join(f"{100 + i:04d} {i // 3} object{i // 3} bg{i // 3}\n" for i in range(12)))
    settings = load_settings({"dataset": "cornell", "data-dir": str(cornell_dir), "categories": str(z_txt),
                              "image-size": 32, "crop-size": 224, "batch-size": 4})
    result = cross_validate(settings, 4, "object", CentralSchedule(epochs=0))
    assert result.num_images == 12 and result.num_objects == 4
    assert sorted(s for f in result.folds for s in f.sample_ids) == [f"pcd{100 + i:04d}" for i in range(12)]
    for fold in result.folds:
        assert len(fold.object_ids) == 1 and {(int(s[3:]) - 100) // 3 for s in fold.sample_ids} == {
            int(fold.object_ids[0])}


def test_object_wise_folds_without_an_object_table_name_the_categories_key(tiny_dataset: Path):
    with pytest.raises(ConfigError, match="'categories': object-wise folds need each image's object"):
        cross_validate(_fold_settings(tiny_dataset), 2, "object", CentralSchedule(epochs=0))


def test_folds_command_prints_each_fold_with_its_interval_and_writes_the_summary(
        tiny_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    out = tmp_path / "folds"
    code = main(["train-central", "--data-dir", str(tiny_dataset), "--categories", str(tiny_dataset / "objects_z.txt"),
                 "--image-size", "32", "--crop-size", "64", "--epochs", "1", "--batch-size", "4", "--threads", "1",
                 "--folds", "2", "--fold-by", "object", "--out", str(out)])
    assert code == 0
    printed = capsys.readouterr().out
    summary = json.loads((out / "folds.json").read_text())
    assert "2-fold cross-validation by object of 10 synthetic images (5 objects)" in printed
    for fold in summary["folds"]:
        share = describe_share(fold["successes"], fold["num_test"])
        assert "95% CI" in share and "read with care" in share  # 5 or so images a fold
        assert share in printed
    pooled = describe_share(summary["pooled_successes"], 10)
    assert f"pooled, every image scored once: {pooled}" in printed
    assert "95% t interval, 1 degree of freedom" in printed
    fixed = sum(round(f["baselines"]["fixed_grasp"] * f["num_test"]) for f in summary["folds"])
    assert f"baseline fixed grasp, pooled: {describe_share(fixed, 10)}" in printed
    rows = (out / "folds.csv").read_text().splitlines()
    assert rows[0].startswith("fold,train_images,test_images,successes,accuracy,ci95_low,ci95_high")
    assert [row.split(",")[0] for row in rows[1:]] == ["1", "2", "pooled"]
    assert not (out / "model.pt").exists()


def test_folds_flag_needs_two_folds(tiny_dataset: Path, capsys: pytest.CaptureFixture[str]):
    with pytest.raises(SystemExit):
        main(["train-central", "--data-dir", str(tiny_dataset), "--folds", "1"])
    assert "--folds: cross-validation needs at least 2 folds, got 1" in capsys.readouterr().err

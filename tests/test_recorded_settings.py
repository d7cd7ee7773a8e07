"""Recorded run configs read back as settings: a model file's (both formats), a checkpoint's."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from mtf_grasp_app.federation.results import check_resume_config
from mtf_grasp_app.grasp.checkpoint import load_model, save_model
from mtf_grasp_app.grasp.models import build_model
from mtf_grasp_app.settings import (
    UNRECORDED_VALUES,
    ConfigError,
    RunSettings,
    load_settings,
    model_run_config,
    recorded_settings,
    settings_from_model,
)


def test_a_model_file_gives_back_the_settings_it_was_written_with(tmp_path: Path) -> None:
    settings = load_settings({"model": "ggcnn-lite", "image-size": 40, "strategy": "fedavg", "seed": 7,
                              "split": "object-wise", "test-fraction": 0.3, "synthetic-images": 70,
                              "synthetic-version": 2, "beta": 0.9, "run-name": "r"}, check_paths=False)
    path = save_model(tmp_path / "model.pt", build_model("ggcnn-lite").state_dict(), settings.to_run_config(),
                      input_crop_size=settings.data.input_crop_size, epochs=3)
    _, meta = load_model(path)
    assert model_run_config(meta) == settings.to_run_config()
    assert settings_from_model(meta) == settings


def test_a_format_1_model_file_maps_its_snake_case_fields_to_run_config_keys() -> None:
    # the fields of a federated run's model.pt before the run config was stored whole (load_model's meta)
    meta = {"format": 1, "model": "ggcnn-lite", "image_size": 40, "crop_size": 200, "standardise_input": True,
            "dataset": "synthetic", "synthetic_version": 2, "strategy": "mtf-nova", "rounds": 4,
            "split": "object-wise", "test_fraction": 0.3, "seed": 7}
    assert model_run_config(meta) == {"model": "ggcnn-lite", "image-size": 40, "crop-size": 200,
                                      "standardise-input": True, "dataset": "synthetic", "synthetic-version": 2,
                                      "strategy": "mtf-nova", "num-server-rounds": 4, "split": "object-wise",
                                      "test-fraction": 0.3, "seed": 7}
    settings = settings_from_model(meta)
    assert (settings.strategy, settings.num_server_rounds, settings.data.split, settings.seed) == (
        "mtf-nova", 4, "object-wise", 7)
    assert settings.lr == RunSettings().lr  # a key it did not record: today's default


def test_a_format_1_file_without_a_version_read_version_1_and_none_means_the_key_did_not_apply() -> None:
    base = {"format": 1, "model": "ggcnn-lite", "image_size": 48, "crop_size": 224}
    assert settings_from_model(base).synthetic_version == UNRECORDED_VALUES["synthetic-version"] == 1
    # None: trained on a data-dir set (no version applied), Jacquard's whole images (no crop applied)
    trained_elsewhere = settings_from_model({**base, "synthetic_version": None, "crop_size": None,
                                             "dataset": "jacquard"})
    assert trained_elsewhere.synthetic_version == RunSettings().synthetic_version
    assert trained_elsewhere.crop_size == RunSettings().crop_size and trained_elsewhere.data.input_crop_size is None


def test_a_recorded_config_takes_the_unrecorded_values_and_refuses_what_this_version_does_not_know() -> None:
    assert recorded_settings({}).synthetic_version == 1
    assert recorded_settings({"synthetic-version": 3}).synthetic_version == 3
    with pytest.raises(ConfigError, match="unknown key") as caught:
        recorded_settings({"no-such-key": 1})
    assert caught.value.key == "no-such-key"
    with pytest.raises(ConfigError) as caught:
        settings_from_model({"format": 2, "config": {"model": "ggcnn-lite", "image-size": 48, "split": "sideways"}})
    assert caught.value.key == "split"
    # paths are not checked: the record may come from another machine
    assert recorded_settings({"data-dir": "/nowhere/at/all", "initial-model": "/nowhere.pt"}).data_dir


def test_a_resume_from_a_checkpoint_whose_config_this_version_refuses_names_resume_from(tmp_path: Path) -> None:
    stored = {**RunSettings().to_run_config(), "no-such-key": 1}
    settings = load_settings({"resume-from": str(tmp_path)}, check_paths=False)
    with pytest.raises(ConfigError, match="its recorded run config 'no-such-key': unknown key") as caught:
        check_resume_config({"results": {"config": stored}, "round": 1}, settings)
    assert caught.value.key == "resume-from"
    # the same record without it resumes; one from before initial-model existed too
    check_resume_config({"results": {"config": RunSettings().to_run_config()}, "round": 1}, settings)
    before = {k: v for k, v in RunSettings().to_run_config().items() if k != "initial-model"}
    check_resume_config({"results": {"config": before}, "round": 1}, settings)


def test_initial_model_is_a_path_the_server_checks_unless_it_resumes(tmp_path: Path) -> None:
    assert RunSettings().initial_model == ""
    missing = str(tmp_path / "missing.pt")
    with pytest.raises(ConfigError, match="missing.pt does not exist") as caught:
        load_settings({"initial-model": missing, "output-dir": str(tmp_path)})
    assert caught.value.key == "initial-model"
    load_settings({"initial-model": missing}, check_paths=False)  # a robot reads no such file
    torch.save({}, tmp_path / "checkpoint.pt")
    resumed = load_settings({"initial-model": missing, "resume-from": str(tmp_path / "checkpoint.pt"),
                             "output-dir": str(tmp_path)})
    assert resumed.initial_model == missing

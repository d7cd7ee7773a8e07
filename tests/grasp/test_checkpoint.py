"""Tests of the one model-file format and the safe torch file I/O (mtf_grasp_app.grasp.checkpoint)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from mtf_grasp_app.grasp.checkpoint import (
    MODEL_FORMAT,
    READABLE_FORMATS,
    atomic_write,
    load_model,
    load_torch_file,
    save_model,
    save_torch_file,
)
from mtf_grasp_app.grasp.models import build_model
from mtf_grasp_app.grasp.models.common import StandardisedInput


class _WritesAMarker:
    """Unpickling this runs ``open(marker, "w")``: what a malicious model file would do."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


def _config(model: str, image_size: int, **keys: object) -> dict[str, object]:
    """The few run-config keys save_model itself reads (a run records all of them)."""
    return {"model": model, "image-size": image_size, **keys}


def _ggcnn_file(path: Path, **extra) -> tuple[Path, dict[str, torch.Tensor]]:
    torch.manual_seed(0)
    state = build_model("ggcnn").state_dict()
    return save_model(path, state, _config("ggcnn", 96, dataset="cornell"), input_crop_size=224, **extra), state


def test_a_model_that_standardises_its_input_is_rebuilt_standardising(tmp_path: Path) -> None:
    torch.manual_seed(0)
    net = build_model("ggcnn", standardise_input=True)
    path = save_model(tmp_path / "model.pt", net.state_dict(), _config("ggcnn", 32, **{"standardise-input": True}),
                      input_crop_size=None)
    model, meta = load_model(path)
    assert isinstance(model, StandardisedInput) and meta["standardise_input"] is True
    x = torch.randn(2, 4, 32, 32) * 0.02
    net.eval()
    assert torch.equal(model(x), net(x))


def test_a_model_file_from_before_standardise_input_loads_as_not_standardising(tmp_path: Path) -> None:
    path, _ = _ggcnn_file(tmp_path / "model.pt")
    payload = torch.load(path, weights_only=True)
    del payload["standardise_input"]
    torch.save(payload, path)
    model, meta = load_model(path)
    assert not isinstance(model, StandardisedInput) and "standardise_input" not in meta


def test_a_model_file_with_a_non_boolean_standardise_input_is_refused_naming_it(tmp_path: Path) -> None:
    path, _ = _ggcnn_file(tmp_path / "model.pt")
    payload = torch.load(path, weights_only=True)
    payload["standardise_input"] = "yes"
    torch.save(payload, path)
    with pytest.raises(ValueError, match=r"model\.pt: standardise_input must be true or false"):
        load_model(path)


def test_a_saved_model_loads_back_with_its_weights_and_metadata(tmp_path: Path) -> None:
    path, state = _ggcnn_file(tmp_path / "run" / "model.pt", epochs=3, test_accuracy=0.5)
    model, meta = load_model(path)
    assert not model.training
    assert meta == {"format": MODEL_FORMAT, "config": {"model": "ggcnn", "image-size": 96, "dataset": "cornell"},
                    "model": "ggcnn", "image_size": 96, "crop_size": 224, "standardise_input": False, "epochs": 3,
                    "test_accuracy": 0.5}
    loaded = model.state_dict()
    assert list(loaded) == list(state)
    assert all(torch.equal(loaded[key], state[key]) for key in state)
    # a run folder names its model.pt
    assert load_model(tmp_path / "run")[1] == meta
    # the file is plain tensors and values: a bare weights-only load reads it
    assert torch.load(path, weights_only=True)["format"] == MODEL_FORMAT


def test_whole_image_models_store_no_crop(tmp_path: Path) -> None:
    path = save_model(tmp_path / "j.pt", build_model("ggcnn-lite").state_dict(), _config("ggcnn-lite", 96),
                      input_crop_size=None)
    assert load_model(path)[1]["crop_size"] is None


def test_missing_corrupt_and_foreign_files_are_refused_naming_the_file(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        load_model(tmp_path / "missing.pt")
    good, _ = _ggcnn_file(tmp_path / "good.pt")
    content = good.read_bytes()
    cases = {
        "empty.pt": b"",
        "truncated.pt": content[: len(content) // 2],
        "text.pt": b"hello, not a model\n",
        "summary.json": b'{"accuracy": 0.5}\n',  # a JSON file is not a model with pickled objects
    }
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(ValueError, match=rf"{name}: not a readable model file"):
            load_model(tmp_path / name)
    torch.save({"weights": torch.zeros(1)}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match=r"other.pt: not an mtf-grasp checkpoint \(missing format, model"):
        load_model(tmp_path / "other.pt")


def test_an_old_federated_model_file_gets_its_own_message(tmp_path: Path) -> None:
    # what RunRecorder.save_model wrote before the formats were unified
    old = {"state_dict": build_model("ggcnn").state_dict(), "model": "ggcnn", "image_size": 96, "crop_size": 224}
    torch.save(old, tmp_path / "model.pt")
    with pytest.raises(ValueError, match=r"model.pt: .*missing format.*older mtf-grasp.*resume"):
        load_model(tmp_path / "model.pt")


def test_other_formats_unknown_models_and_mismatched_weights_are_refused(tmp_path: Path) -> None:
    state = build_model("ggcnn").state_dict()
    torch.save({"format": 99, "model": "ggcnn", "image_size": 96, "crop_size": None, "state_dict": state},
               tmp_path / "future.pt")
    with pytest.raises(ValueError, match="future.pt: model file format 99, this mtf-grasp reads 1 and 2"):
        load_model(tmp_path / "future.pt")
    save_model(tmp_path / "unknown.pt", state, _config("resnet", 96), input_crop_size=None)
    with pytest.raises(ValueError, match="unknown.pt: names a model this mtf-grasp does not have"):
        load_model(tmp_path / "unknown.pt")
    save_model(tmp_path / "wrong.pt", state, _config("grconvnet", 96), input_crop_size=None)
    with pytest.raises(ValueError, match=r"wrong.pt: its weights do not fit the network it names \(grconvnet\)"):
        load_model(tmp_path / "wrong.pt")


def test_a_file_with_a_pickled_callable_is_refused_and_the_callable_never_runs(tmp_path: Path) -> None:
    marker = tmp_path / "was-run"
    payload = {"format": MODEL_FORMAT, "model": "ggcnn", "image_size": 96, "crop_size": 224,
               "state_dict": build_model("ggcnn").state_dict(), "note": _WritesAMarker(marker)}
    torch.save(payload, tmp_path / "evil.pt")
    with pytest.raises(ValueError, match=r"evil.pt: refused: it holds Python objects that a safe"):
        load_model(tmp_path / "evil.pt")
    assert not marker.exists()
    torch.save({"run": os.system}, tmp_path / "system.pt")
    with pytest.raises(ValueError, match=r"system.pt: refused") as caught:
        load_torch_file(tmp_path / "system.pt", "checkpoint")
    # what the file holds is not quoted (the message may reach whoever submitted the run)
    assert "system" not in str(caught.value).replace(str(tmp_path / "system.pt"), "")


def test_metadata_must_be_plain_values_and_sizes_positive(tmp_path: Path) -> None:
    state = build_model("ggcnn-lite").state_dict()
    config = _config("ggcnn-lite", 96)
    with pytest.raises(ValueError, match="extra field values must be str, int, float, bool or None"):
        save_model(tmp_path / "m.pt", state, config, input_crop_size=224, history=[1, 2])
    with pytest.raises(ValueError, match="config values must be str, int, float, bool or None"):
        save_model(tmp_path / "m.pt", state, {**config, "lr": [0.1]}, input_crop_size=224)
    for field in ("format", "model", "image_size", "crop_size", "standardise_input"):
        with pytest.raises(ValueError, match=f"may not set {field}"):
            save_model(tmp_path / "m.pt", state, config, input_crop_size=224, **{field: "x"})
    with pytest.raises(ValueError, match="config lacks image-size"):
        save_model(tmp_path / "m.pt", state, {"model": "ggcnn-lite"}, input_crop_size=224)
    with pytest.raises(ValueError, match="image-size must be a positive integer"):
        save_model(tmp_path / "m.pt", state, _config("ggcnn-lite", 0), input_crop_size=224)
    with pytest.raises(ValueError, match="input_crop_size"):
        save_model(tmp_path / "m.pt", state, config, input_crop_size=0)
    assert not (tmp_path / "m.pt").exists()


def test_an_interrupted_write_keeps_the_previous_file_and_leaves_no_temporary(tmp_path: Path) -> None:
    path = save_torch_file(tmp_path / "f.pt", {"round": 1})

    def fail(tmp: str) -> None:
        Path(tmp).write_bytes(b"half a fi")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        atomic_write(path, fail)
    assert load_torch_file(path, "file") == {"round": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["f.pt"]


def test_the_module_imports_neither_torch_nor_flower() -> None:
    code = ("import sys, mtf_grasp_app.grasp.checkpoint; "
            "assert 'torch' not in sys.modules and 'flwr' not in sys.modules, sorted(sys.modules)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr


def test_a_format_1_model_file_still_loads_with_its_snake_case_fields(tmp_path: Path) -> None:
    # what every writer wrote before the run config was stored whole: no config, run-config values as fields
    torch.manual_seed(0)
    state = build_model("ggcnn-lite").state_dict()
    old = {"format": 1, "model": "ggcnn-lite", "image_size": 48, "crop_size": 224, "standardise_input": False,
           "state_dict": state, "dataset": "synthetic", "synthetic_version": 2, "split": "object-wise",
           "test_fraction": 0.2, "seed": 4, "epochs": 3}
    torch.save(old, tmp_path / "model.pt")
    assert 1 in READABLE_FORMATS
    model, meta = load_model(tmp_path / "model.pt")
    assert meta == {key: value for key, value in old.items() if key != "state_dict"}
    loaded = model.state_dict()
    assert all(torch.equal(loaded[key], state[key]) for key in state)


def test_a_format_2_file_without_its_run_config_is_refused(tmp_path: Path) -> None:
    torch.save({"format": 2, "model": "ggcnn", "image_size": 96, "crop_size": 224,
                "state_dict": build_model("ggcnn").state_dict()}, tmp_path / "model.pt")
    with pytest.raises(ValueError, match=r"model.pt: not an mtf-grasp checkpoint \(format 2 without its run config"):
        load_model(tmp_path / "model.pt")

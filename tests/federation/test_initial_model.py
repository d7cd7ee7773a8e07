"""Run config ``initial-model``: the checks of the file, the ServerApp's start from it, train-central's too.

The ServerApp runs in process on a :class:`strategies.LocalGrid` (see test_reliability.py); the
real simulation on the quick profile is the slow test at the end.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest
import torch

from mtf_grasp_app.client_app import app as client_app
from mtf_grasp_app.commands import main
from mtf_grasp_app.commands.train_central import CentralSchedule, train_central
from mtf_grasp_app.federation.initial_model import load_initial_model, model_file_fields
from mtf_grasp_app.federation.robot import new_model
from mtf_grasp_app.grasp.checkpoint import load_model, save_model
from mtf_grasp_app.grasp.models import build_model
from mtf_grasp_app.settings import ConfigError, RunSettings, load_settings
from strategies import LocalGrid
from strategies.protocol import ARRAYS_KEY
from tests.federation.test_reliability import node_configs, results, run_config, serve


@pytest.fixture(autouse=True)
def _one_thread(monkeypatch):
    monkeypatch.setenv("MTF_GRASP_THREADS", "1")
    torch.set_num_threads(1)


def _model_file(path: Path, seed: int = 11, **keys: object) -> Path:
    """A model file of ``keys``' network (default: the tiny runs' grconvnet-lite at 32 px), seeded by ``seed``."""
    settings = RunSettings(**{"image_size": 32, **keys})  # type: ignore[arg-type]
    torch.manual_seed(seed)
    network = build_model(settings.model, standardise_input=settings.standardise_input)
    return save_model(path, network.state_dict(), settings.to_run_config(), input_crop_size=settings.crop_size)


def _weights(path: Path) -> dict[str, torch.Tensor]:
    return torch.load(path, map_location="cpu", weights_only=True)["state_dict"]


def _equal(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return list(a) == list(b) and all(torch.equal(a[key], b[key]) for key in a)


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _run_settings(path: Path | str, **keys: object) -> RunSettings:
    return load_settings({"image-size": 32, "initial-model": str(path), **keys}, check_paths=False)


# ---------------------------------------------------------------- the checks of the file
def test_a_model_file_of_the_runs_network_is_read_with_its_path_and_digest(tmp_path: Path) -> None:
    path = _model_file(tmp_path / "start" / "model.pt")
    for named in (path, path.parent):  # the file, or the run folder holding it
        initial = load_initial_model(_run_settings(named))
        assert initial is not None and initial.path == path.resolve()
        assert initial.sha256 == _sha256(path)
        assert _equal(initial.state_dict, _weights(path))
        assert initial.record() == {"path": str(path.resolve()), "sha256": _sha256(path)}
        assert model_file_fields(initial.record()) == {"initial_model_path": str(path.resolve()),
                                                       "initial_model_sha256": _sha256(path)}
    assert load_initial_model(RunSettings()) is None and model_file_fields(None) == {}


@pytest.mark.parametrize(("keys", "named"), [
    ({"model": "ggcnn-lite"}, ("model", "'ggcnn-lite'", "'grconvnet-lite'")),
    ({"image_size": 48}, ("image-size", "48", "32")),
    ({"standardise_input": True}, ("standardise-input", "True", "False")),
])
def test_a_model_file_of_another_network_is_refused_naming_the_key_and_both_values(
        keys: dict[str, object], named: tuple[str, str, str], tmp_path: Path) -> None:
    path = _model_file(tmp_path / "other.pt", **keys)
    with pytest.raises(ConfigError) as caught:
        load_initial_model(_run_settings(path))
    key, theirs, ours = named
    message = str(caught.value)
    assert caught.value.key == "initial-model" and str(path) in message
    assert f"with {key} {theirs}, but this run's {key} is {ours}" in message


def test_missing_truncated_and_foreign_files_are_refused_naming_them(tmp_path: Path) -> None:
    good = _model_file(tmp_path / "good.pt")
    (tmp_path / "truncated.pt").write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    (tmp_path / "empty.pt").write_bytes(b"")
    (tmp_path / "results.json").write_text('{"status": "completed"}\n')
    torch.save({"weights": torch.zeros(3)}, tmp_path / "foreign.pt")
    torch.save({"version": 2, "round": 1, "state_dict": _weights(good), "results": "{}"}, tmp_path / "checkpoint.pt")
    cases = {
        "nowhere.pt": "model file not found: .*nowhere.pt",
        "truncated.pt": "truncated.pt: not a readable model file",
        "empty.pt": "empty.pt: not a readable model file",
        "results.json": "results.json: not a readable model file, not a torch file",
        "foreign.pt": r"foreign.pt: not an mtf-grasp checkpoint \(missing format",
        "checkpoint.pt": r"checkpoint.pt: not an mtf-grasp checkpoint \(missing format",
    }
    for name, pattern in cases.items():
        with pytest.raises(ConfigError, match=pattern) as caught:
            load_initial_model(_run_settings(tmp_path / name))
        assert caught.value.key == "initial-model"
    # the server's own check of the settings stops at a missing file before anything is read
    with pytest.raises(ConfigError, match="model file .*nowhere.pt does not exist") as caught:
        load_settings({"initial-model": str(tmp_path / "nowhere.pt"), "output-dir": str(tmp_path)})
    assert caught.value.key == "initial-model"


class _WritesAMarker:
    """Unpickling this runs ``open(marker, "w")``: what a tampered model file would do."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


def test_a_model_file_with_a_pickled_callable_is_refused_and_never_runs(tmp_path: Path) -> None:
    payload = torch.load(_model_file(tmp_path / "model.pt"), weights_only=True)
    marker = tmp_path / "was-run"
    torch.save({**payload, "note": _WritesAMarker(marker)}, tmp_path / "evil.pt")
    with pytest.raises(ConfigError, match=r"evil.pt: refused: it holds Python objects"):
        load_initial_model(_run_settings(tmp_path / "evil.pt"))
    assert not marker.exists()


# ---------------------------------------------------------------- the ServerApp
@pytest.mark.parametrize("strategy", ["mtf-avg", "fedavg"])
def test_the_server_starts_the_global_model_from_the_file(strategy: str, tiny_synthetic: Path,
                                                           tmp_path: Path) -> None:
    start = _model_file(tmp_path / "start.pt")
    config = run_config(tiny_synthetic, tmp_path, "from-file", strategy=strategy,
                        **{"num-server-rounds": 1, "initial-model": str(start)})
    assert not _equal(new_model(load_settings(config)).state_dict(), _weights(start))  # not the fresh weights
    grid = serve(config)
    # every model the server sent out in round 1 is the file's: top-level robots' (mtf) or all robots' (fedavg)
    first_wave = "train.top" if strategy == "mtf-avg" else "train"
    sent = [m for m in grid.delivered if m.metadata.message_type == first_wave]
    assert sent
    for message in sent:
        assert _equal(message.content[ARRAYS_KEY].to_torch_state_dict(), _weights(start))
    res = results(config)
    assert res["status"] == "completed" and res["config"]["initial-model"] == str(start)
    assert res["initial-model"] == {"path": str(start.resolve()), "sha256": _sha256(start)}
    _, meta = load_model(tmp_path / "from-file" / "model.pt")
    assert (meta["initial_model_path"], meta["initial_model_sha256"]) == (str(start.resolve()), _sha256(start))
    assert meta["config"]["initial-model"] == str(start)


def test_a_run_from_scratch_records_no_start(tiny_synthetic: Path, tmp_path: Path) -> None:
    config = run_config(tiny_synthetic, tmp_path, "scratch", **{"num-server-rounds": 1})
    serve(config)
    assert results(config)["initial-model"] is None
    _, meta = load_model(tmp_path / "scratch" / "model.pt")
    assert "initial_model_sha256" not in meta and meta["config"]["initial-model"] == ""


def test_a_wrong_file_stops_the_server_before_any_message_or_folder(tiny_synthetic: Path, tmp_path: Path) -> None:
    wrong = _model_file(tmp_path / "wrong.pt", image_size=48)
    config = run_config(tiny_synthetic, tmp_path / "out", "refused", **{"initial-model": str(wrong)})
    grid = LocalGrid(client_app, node_configs(), config)
    with pytest.raises(ConfigError, match="image-size 48, but this run's image-size is 32") as caught:
        serve(config, grid)
    assert caught.value.key == "initial-model"
    assert grid.delivered == [] and not (tmp_path / "out" / "refused").exists()


def test_a_resume_continues_from_its_checkpoint_and_keeps_the_record(tiny_synthetic: Path, tmp_path: Path) -> None:
    start = _model_file(tmp_path / "start.pt")
    config = run_config(tiny_synthetic, tmp_path, "cut", **{"num-server-rounds": 1, "initial-model": str(start)})
    serve(config)
    record = results(config)["initial-model"]
    start.unlink()  # a resume reads its checkpoint, not the start
    serve({**config, "num-server-rounds": 2, "resume-from": str(tmp_path / "cut")})
    res = results(config)
    assert res["status"] == "completed" and [r["round"] for r in res["rounds"]] == [1, 2]
    assert res["initial-model"] == record


# ---------------------------------------------------------------- train-central
def test_train_central_starts_from_the_file_and_records_it(tiny_synthetic: Path, tmp_path: Path) -> None:
    start = _model_file(tmp_path / "start.pt")
    out = tmp_path / "central"
    assert main(["train-central", "--data-dir", str(tiny_synthetic), "--image-size", "32", "--epochs", "0",
                 "--threads", "1", "--initial-model", str(start), "--out", str(out)]) == 0
    assert _equal(_weights(out / "model.pt"), _weights(start))  # no epoch: the start itself
    history = json.loads((out / "history.json").read_text())
    assert history["initial_model"] == {"path": str(start.resolve()), "sha256": _sha256(start)}
    assert history["config"]["initial-model"] == str(start)
    _, meta = load_model(out / "model.pt")
    assert meta["initial_model_sha256"] == _sha256(start) and meta["config"]["initial-model"] == str(start)
    # and a file of another network stops it before any data is read
    lite = _model_file(tmp_path / "lite.pt", model="ggcnn-lite")
    settings = _run_settings(lite, **{"data-dir": str(tmp_path / "never-read")})
    with pytest.raises(ConfigError, match="'ggcnn-lite', but this run's model is 'grconvnet-lite'"):
        train_central(settings, CentralSchedule(epochs=1), out=tmp_path / "refused")
    assert not (tmp_path / "refused").exists()


# ---------------------------------------------------------------- a real simulation
@pytest.mark.slow
def test_a_simulation_on_the_quick_profile_starts_from_a_train_central_model(tiny_synthetic: Path,
                                                                              tmp_path: Path) -> None:
    from mtf_grasp_app.commands.deploy_local import processes_of
    from mtf_grasp_app.commands.options import read_run_config_args
    from mtf_grasp_app.commands.simulate import simulate

    profile = read_run_config_args([str(Path(__file__).resolve().parents[2] / "conf" / "quick.toml")])
    central = tmp_path / "central"
    assert main(["train-central", "--run-config", f"image-size={profile['image-size']}", "--data-dir",
                 str(tiny_synthetic), "--epochs", "1", "--threads", "1", "--out", str(central)]) == 0
    start = central / "model.pt"
    status, _ = simulate({**profile, "data-dir": str(tiny_synthetic), "output-dir": str(tmp_path), "run-name": "sim",
                          "initial-model": str(start), "node-timeout": 600.0},
                         num_robots=7, work_dir=tmp_path / "flower")
    assert status == "finished:completed"
    res = json.loads((tmp_path / "sim" / "results.json").read_text())
    assert res["status"] == "completed" and len(res["rounds"]) == profile["num-server-rounds"]
    assert res["initial-model"] == {"path": str(start.resolve()), "sha256": _sha256(start)}
    # the server's first evaluation is of the start: train-central's model on the same held-out split
    history = json.loads((central / "history.json").read_text())
    assert res["initial"]["accuracy"] == history["final_accuracy"]
    assert res["initial"]["loss"] == pytest.approx(history["epochs"][-1]["test_loss"], rel=1e-5)
    _, meta = load_model(tmp_path / "sim" / "model.pt")
    assert meta["initial_model_sha256"] == _sha256(start)
    assert processes_of(tmp_path / "flower" / "flwr-home") == []

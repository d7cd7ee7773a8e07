"""The final model on every robot (mtf_grasp_app/federation/delivery.py), in process.

The real ServerApp and ClientApp on a :class:`strategies.LocalGrid` (see test_reliability.py):
after the last round each robot saves the final global model where its node config says, the
server checks each saved file's digest, and results.json names who holds it and who does not.
The real simulation and the loopback deployment check the same in tests/test_simulation.py and
tests/commands/test_deploy_local.py.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import pytest
import torch
from flwr.app import ArrayRecord, ConfigRecord, Context, Message, RecordDict

from mtf_grasp_app.client_app import app as client_app
from mtf_grasp_app.federation.delivery import (
    DELIVERY_KEY,
    DIGEST,
    FINAL_MODEL,
    PATH,
    RUN_NAME,
    delivered_model_path,
    receive_final_model,
    state_dict_digest,
)
from mtf_grasp_app.grasp.checkpoint import load_model, load_torch_file
from mtf_grasp_app.grasp.models import build_model
from mtf_grasp_app.settings import load_settings, settings_from_model
from strategies import LocalGrid
from strategies.protocol import ARRAYS_KEY, CONFIG_KEY
from tests.commands.test_predict import _predict_on_a_synthetic_view
from tests.federation.test_reliability import node_configs, node_of, results, run_config, serve

SEVEN = 7


@pytest.fixture(autouse=True)
def _one_thread(monkeypatch):
    monkeypatch.setenv("MTF_GRASP_THREADS", "1")
    torch.set_num_threads(1)


def _config(data: Path, out: Path, name: str, **extra: object) -> dict[str, object]:
    return run_config(data, out, name, **{"min-robots": SEVEN, "num-server-rounds": 1, **extra})


def _server_digest(config: dict[str, object]) -> str:
    path = Path(str(config["output-dir"])) / str(config["run-name"]) / "model.pt"
    return state_dict_digest(load_torch_file(path, "model file")["state_dict"])


@pytest.mark.slow
def test_every_robot_holds_the_final_model_and_predict_runs_from_one(tiny_synthetic, tmp_path, capsys):
    config = _config(tiny_synthetic, tmp_path, "seven")
    grid = serve(config, LocalGrid(client_app, node_configs(SEVEN), config))
    res = results(config)
    assert res["status"] == "completed"
    final = res["final"]
    # default place (no node config model-dir): the run's folder, one sub-folder per robot
    assert final["delivered"] == {str(p): str(tmp_path / "seven" / "robots" / str(p) / "model.pt")
                                  for p in range(SEVEN)}
    assert final["delivery-failures"] == {}
    sent = [m for m in grid.delivered if m.metadata.message_type == FINAL_MODEL]
    assert sorted(m.metadata.dst_node_id for m in sent) == sorted(node_configs(SEVEN))  # one each, after training
    assert grid.delivered[-SEVEN:] == sent
    server = _server_digest(config)
    for path in final["delivered"].values():
        model, meta = load_model(path)
        assert state_dict_digest(model.state_dict()) == server  # the server's final global model, bit for bit
        described = (meta["model"], meta["image_size"], meta["crop_size"], meta["run"])
        assert described == ("grconvnet-lite", 32, 224, "seven")
    capsys.readouterr()
    _predict_on_a_synthetic_view(Path(final["delivered"]["4"]), tiny_synthetic, tmp_path / "robot-4.png")
    assert "model input 32 px, model grconvnet-lite" in capsys.readouterr().out


@pytest.mark.slow
def test_model_dir_of_the_node_config_is_where_a_robot_keeps_it(tiny_synthetic, tmp_path):
    config = _config(tiny_synthetic, tmp_path / "out", "own-disk")
    nodes = {node: {**c, "model-dir": str(tmp_path / f"disk-{c['partition-id']}" / "models")}
             for node, c in node_configs(SEVEN).items()}
    serve(config, LocalGrid(client_app, nodes, config))
    final = results(config)["final"]
    assert final["delivered"] == {str(p): str(tmp_path / f"disk-{p}" / "models" / "own-disk" / "model.pt")
                                  for p in range(SEVEN)}
    assert not (tmp_path / "out" / "own-disk" / "robots").exists()


class _SilentOnDelivery(LocalGrid):
    """Robots in ``silent`` never answer the final model's message."""

    def __init__(self, config, silent: set[int]) -> None:
        super().__init__(client_app, node_configs(SEVEN), config)
        self.silent = {node_of(p) for p in silent}

    def push_messages(self, messages: Iterable[Message]) -> Iterable[str]:
        messages = list(messages)
        if any(m.metadata.message_type == FINAL_MODEL for m in messages):
            self.offline |= self.silent
        return super().push_messages(messages)


@pytest.mark.slow
def test_robots_that_fail_the_delivery_are_recorded_and_the_run_completes(tiny_synthetic, tmp_path):
    # robot 1: its model-dir is a file (cannot be written); robot 2: an injected error; robot 5:
    # silent past phase-timeout
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("")
    config = _config(tiny_synthetic, tmp_path, "partial", **{"inject-fault": "2:*:error:evaluate.final",
                                                             "phase-timeout": 2.0})
    grid = _SilentOnDelivery(config, silent={5})
    grid.contexts[node_of(1)].node_config["model-dir"] = str(blocker)
    serve(config, grid)
    res = results(config)
    assert res["status"] == "completed" and len(res["rounds"]) == 1
    final = res["final"]
    assert sorted(final["delivered"]) == ["0", "3", "4", "6"]
    assert sorted(final["delivery-failures"]) == ["1", "2", "5"]
    assert "not-a-folder" in final["delivery-failures"]["1"]
    assert "injected fault: robot 2 fails" in final["delivery-failures"]["2"]
    assert final["delivery-failures"]["5"] == "no reply within 2s"
    assert (tmp_path / "partial" / "model.pt").is_file()  # the server's copy is there whatever happened


@pytest.mark.slow
def test_a_saved_model_that_is_not_the_one_sent_is_not_counted(tiny_synthetic, tmp_path):
    def tampering_app(message: Message, context: Context) -> Message:
        reply = client_app(message, context)
        if message.metadata.message_type == FINAL_MODEL and context.node_config["partition-id"] == 3:
            receipt = ConfigRecord(dict(reply.content.config_records[DELIVERY_KEY]))
            receipt[DIGEST] = "0" * 64
            return Message(RecordDict({DELIVERY_KEY: receipt}), reply_to=message)
        return reply

    config = _config(tiny_synthetic, tmp_path, "tampered")
    serve(config, LocalGrid(tampering_app, node_configs(SEVEN), config))
    final = results(config)["final"]
    assert "3" not in final["delivered"] and len(final["delivered"]) == SEVEN - 1
    assert "is not the one sent (digest 000000000000" in final["delivery-failures"]["3"]


@pytest.mark.parametrize("name", ["", ".", "..", "../escape", "/abs", "a/b", "a\\b"])
def test_a_robot_refuses_a_run_name_that_is_not_a_plain_folder_name(tmp_path, name):
    settings = load_settings({"output-dir": str(tmp_path)}, check_paths=False)
    with pytest.raises(ValueError, match="not a plain folder name"):
        delivered_model_path(settings, {"partition-id": 0}, 123, name)


def test_a_robot_without_partition_id_is_named_by_its_node_id(tmp_path):
    settings = load_settings({"output-dir": str(tmp_path)}, check_paths=False)
    path = delivered_model_path(settings, {"data-dir": "/data"}, 987654321, "run-1")
    assert path == tmp_path / "run-1" / "robots" / "987654321" / "model.pt"


def test_digest_ignores_key_order_and_sees_every_byte():
    a = {"w": torch.arange(6, dtype=torch.float32).reshape(2, 3), "b": torch.zeros(3)}
    assert state_dict_digest(a) == state_dict_digest(dict(reversed(list(a.items()))))
    changed = {**a, "b": torch.tensor([0.0, 0.0, 1e-30])}
    assert state_dict_digest(changed) != state_dict_digest(a)
    reshaped = {**a, "w": a["w"].reshape(3, 2)}
    assert state_dict_digest(reshaped) != state_dict_digest(a)


def _receive(settings, node_config: dict[str, object], run_name: str = "run-1") -> tuple[Path, dict[str, object]]:
    """A robot's side of one delivery, without Flower: the file it writes and that file's fields."""
    arrays = ArrayRecord(build_model(settings.model).state_dict())
    LocalGrid(client_app, {})  # a message is built with the task identity a ServerApp has
    message = Message(RecordDict({ARRAYS_KEY: arrays, CONFIG_KEY: ConfigRecord({RUN_NAME: run_name})}),
                      dst_node_id=7, message_type=FINAL_MODEL)
    receipt = receive_final_model(message, settings, node_config, 7).config_records[DELIVERY_KEY]
    return Path(str(receipt[PATH])), load_model(str(receipt[PATH]))[1]


def test_a_delivered_model_records_the_run_config_as_the_robot_trained_with_it(tmp_path):
    settings = load_settings({"output-dir": str(tmp_path), "image-size": 32, "seed": 4, "test-fraction": 0.2,
                              "split": "object-wise"}, check_paths=False)
    # a robot of a partitioned dataset: the run's settings, its split and test fraction included
    _, meta = _receive(settings, {"partition-id": 2, "num-partitions": 7})
    assert meta["config"] == settings.to_run_config() and settings_from_model(meta) == settings
    assert (meta["crop_size"], meta["run"], meta["robot"]) == (224, "run-1", "2")
    # a robot with its own Jacquard folder: its data in the record, and Jacquard's whole images (no crop)
    own = {"data-dir": str(tmp_path / "robot-data"), "dataset": "jacquard", "model-dir": str(tmp_path / "disk")}
    path, meta = _receive(settings, own)
    assert path == (tmp_path / "disk" / "run-1" / "model.pt").resolve()
    trained = settings_from_model(meta)
    assert (trained.dataset, trained.data_dir, trained.data.input_crop_size) == (
        "jacquard", str(tmp_path / "robot-data"), None)
    assert meta["crop_size"] is None and trained.replace(dataset="synthetic", data_dir="") == settings

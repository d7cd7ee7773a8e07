"""The ``device`` setting: its spelling, what it resolves to, and where a run stops when the GPU it
asks for is missing. These machines have no GPU: CUDA is mocked where a test needs one to exist.
"""

from __future__ import annotations

import argparse

import pytest
import torch
from torch.utils.data import DataLoader

import mtf_grasp_app.grasp.training as training_module
from mtf_grasp_app.client_app import app as client_app
from mtf_grasp_app.federation.robot import select_device
from mtf_grasp_app.grasp import devices
from mtf_grasp_app.grasp.devices import DeviceUnavailable, check_device_name, loader_options, resolve_device
from mtf_grasp_app.grasp.models import build_model
from mtf_grasp_app.grasp.optim import make_optimizer
from mtf_grasp_app.grasp.training import grasp_loss, train_local
from mtf_grasp_app.settings import ConfigError, load_settings
from strategies import LocalGrid
from strategies.errors import NotEnoughUpdates
from tests.federation.test_reliability import N, node_configs, node_of, results, run_config, serve
from tests.grasp.test_training import TinyGraspDataset


@pytest.fixture(autouse=True)
def _one_thread(monkeypatch):
    monkeypatch.setenv("MTF_GRASP_THREADS", "1")
    torch.set_num_threads(1)


def fake_cuda(monkeypatch, count: int) -> None:
    """Make torch report ``count`` CUDA devices (0: none) without touching a driver."""
    monkeypatch.setattr(torch.cuda, "is_available", lambda: count > 0)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: count)
    monkeypatch.setattr(torch.cuda, "current_device", lambda: 0)
    monkeypatch.delenv("CUDA_VISIBLE_DEVICES", raising=False)


# ---------------------------------------------------------------------------- spelling and selection
@pytest.mark.parametrize("name, expected", [("auto", "auto"), ("cpu", "cpu"), ("cuda", "cuda"), ("cuda:3", "cuda:3"),
                                            (" CUDA:1 ", "cuda:1"), ("Auto", "auto")])
def test_device_names_are_normalised(name, expected):
    assert check_device_name(name) == expected


@pytest.mark.parametrize("name", ["gpu", "cuda:", "cuda:-1", "cuda:x", "mps", "", "cpu:0", "cuda0"])
def test_other_names_are_refused_with_the_choices(name):
    with pytest.raises(ValueError, match="expected one of auto, cpu, cuda, cuda:N"):
        check_device_name(name)


def test_without_cuda_auto_and_cpu_are_the_cpu_and_cuda_is_refused(monkeypatch):
    fake_cuda(monkeypatch, 0)
    assert resolve_device("auto") == torch.device("cpu")
    assert resolve_device("cpu") == torch.device("cpu")
    for name in ("cuda", "cuda:0", "cuda:1"):
        with pytest.raises(DeviceUnavailable, match=rf"{name} requested, but this machine has no usable CUDA"):
            resolve_device(name)


def test_with_cuda_auto_picks_it_and_an_index_past_the_last_is_refused(monkeypatch):
    fake_cuda(monkeypatch, 2)
    assert resolve_device("auto") == torch.device("cuda", 0)
    assert resolve_device("cuda") == torch.device("cuda", 0)
    assert resolve_device("cuda:1") == torch.device("cuda", 1)
    assert resolve_device("cpu") == torch.device("cpu")  # an explicit cpu wins over a present GPU
    with pytest.raises(DeviceUnavailable, match=r"cuda:2 requested, but torch sees 2 CUDA devices \(cuda:0..cuda:1\)"):
        resolve_device("cuda:2")


def test_a_gpu_hidden_by_ray_says_how_to_give_robots_one(monkeypatch):
    fake_cuda(monkeypatch, 0)
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "")  # what Ray sets for an actor without a GPU share
    with pytest.raises(DeviceUnavailable, match="client-resources-num-gpus.*--gpus-per-robot"):
        resolve_device("cuda")


def test_pinned_memory_only_for_cuda():
    assert loader_options(torch.device("cpu")) == {"pin_memory": False}
    assert loader_options(torch.device("cuda", 0)) == {"pin_memory": True}


def test_devices_module_imports_no_torch_at_import_time():
    # settings imports check_device_name and must stay torch-free (tests/test_layers.py)
    source = devices.__file__
    with open(source) as handle:
        top_level = [line for line in handle if line.startswith(("import ", "from "))]
    assert not [line for line in top_level if "torch" in line]


# ---------------------------------------------------------------------------- settings and node config
def test_run_config_device_is_checked_by_the_settings():
    assert load_settings({}).device == "auto"
    assert load_settings({"device": "cuda:1"}).device == "cuda:1"  # existence is checked where models run
    with pytest.raises(ConfigError) as caught:
        load_settings({"device": "gpu"})
    assert caught.value.key == "device" and "'gpu' is not a device" in str(caught.value)


def test_node_config_device_overrides_the_run_config(monkeypatch):
    fake_cuda(monkeypatch, 1)
    settings = load_settings({"device": "cuda"})
    assert select_device(settings) == torch.device("cuda", 0)
    assert select_device(settings, {"device": "cpu"}) == torch.device("cpu")
    fake_cuda(monkeypatch, 0)
    with pytest.raises(ConfigError, match="run config 'device': cuda requested"):
        select_device(settings, {"partition-id": 0})
    with pytest.raises(ValueError, match="node config 'device': cuda:1 requested"):
        select_device(load_settings({}), {"device": "cuda:1"})
    with pytest.raises(ValueError, match="node config 'device': 'tpu' is not a device"):
        select_device(load_settings({}), {"device": "tpu"})


# ---------------------------------------------------------------------------- a run without the GPU it asks for
def test_cuda_on_a_server_without_it_stops_before_any_message(tiny_synthetic, tmp_path, monkeypatch):
    fake_cuda(monkeypatch, 0)
    config = run_config(tiny_synthetic, tmp_path, "server-cuda", device="cuda")
    grid = LocalGrid(client_app, node_configs(), config)
    with pytest.raises(ConfigError, match="run config 'device': cuda requested, but this machine has no usable CUDA"):
        serve(config, grid)
    assert grid.delivered == []  # not even the ranking query
    assert results(config)["status"] == "failed"


def test_cuda_on_robots_without_it_stops_at_the_ranking_naming_device(tiny_synthetic, tmp_path, monkeypatch):
    fake_cuda(monkeypatch, 0)
    # the server does not evaluate, so only the robots run models: each refuses in its query answer
    config = run_config(tmp_path / "not-on-server", tmp_path, "robot-cuda", device="cuda", evaluation="robots")
    nodes = {node_of(p): {"partition-id": p, "data-dir": str(tiny_synthetic)} for p in range(N)}
    grid = LocalGrid(client_app, nodes, config)
    with pytest.raises(NotEnoughUpdates, match=r"only 0 of 4 robots answered the query.*run config 'device': cuda"):
        serve(config, grid)
    assert {m.metadata.message_type for m in grid.delivered} == {"query"}  # no training message


def test_one_robot_whose_node_config_asks_for_cuda_is_named(tiny_synthetic, tmp_path, monkeypatch):
    fake_cuda(monkeypatch, 0)
    config = run_config(tiny_synthetic, tmp_path, "node-cuda")
    grid = LocalGrid(client_app, node_configs(), config)
    grid.contexts[node_of(2)].node_config["device"] = "cuda"
    with pytest.raises(NotEnoughUpdates, match=r"only 3 of 4 robots.*node config 'device': cuda requested"):
        serve(config, grid)
    assert "train" not in {m.metadata.message_type for m in grid.delivered}


def test_auto_trains_on_the_cpu_here(tiny_synthetic, tmp_path, monkeypatch):
    if torch.cuda.is_available():
        pytest.skip("this machine has a GPU: auto picks it")
    used: list[torch.device] = []
    original = training_module.train_local  # what train_robot calls (it imports it when it runs)

    def recording_train_local(model, *args, **kwargs):
        stats = original(model, *args, **kwargs)
        used.append(next(model.parameters()).device)
        return stats

    monkeypatch.setattr(training_module, "train_local", recording_train_local)
    config = run_config(tiny_synthetic, tmp_path, "auto", device="auto", **{"num-server-rounds": 1})
    serve(config)
    assert results(config)["status"] == "completed"
    assert used and set(used) == {torch.device("cpu")}


# ---------------------------------------------------------------------------- CPU training as it was
def _reference_train(model, dataset, epochs, batch_size, lr, seed, optimizer, momentum):
    """The training loop as it was before devices existed: CPU, unpinned, Python-float loss sum."""
    opt = make_optimizer(model, optimizer, lr, momentum, 0.0)
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=True,
                        generator=torch.Generator().manual_seed(seed), num_workers=0, drop_last=False)
    model.train()
    loss_sum, seen = 0.0, 0
    for _ in range(epochs):
        for x, y in loader:
            opt.zero_grad(set_to_none=True)
            loss = grasp_loss(model(x), y)
            loss.backward()
            opt.step()
            loss_sum += float(loss.detach()) * len(x)
            seen += len(x)
    return loss_sum / seen


@pytest.mark.parametrize("optimizer, momentum", [("adam", 0.0), ("sgd", 0.9)])
@pytest.mark.parametrize("device", [None, "cpu", torch.device("cpu")])
def test_cpu_training_gives_the_same_weights_and_loss_as_before(optimizer, momentum, device):
    data = TinyGraspDataset(10, size=32, seed=1)
    torch.manual_seed(0)
    reference_model = build_model("ggcnn-lite")
    torch.manual_seed(0)
    model = build_model("ggcnn-lite")
    reference_loss = _reference_train(reference_model, data, 2, 4, 1e-3, 5, optimizer, momentum)
    stats = train_local(model, data, epochs=2, batch_size=4, lr=1e-3, seed=5, optimizer=optimizer,
                        momentum=momentum, device=device)
    assert stats.loss == reference_loss  # bit for bit, not approximately
    for (name, expected), actual in zip(reference_model.state_dict().items(), model.state_dict().values(),
                                        strict=True):
        assert torch.equal(expected, actual), name


def test_simulate_passes_gpus_per_robot_as_client_resources(monkeypatch, tmp_path):
    from mtf_grasp_app.commands import simulate
    from mtf_grasp_app.commands.processes import FlowerProcesses

    seen: dict[str, object] = {}

    def fake_flwr_run(env, run_config=None, federation_config=None, log_path=None, **_):
        seen.update(federation_config)
        return 1, "finished:completed"

    monkeypatch.setattr(simulate, "flwr_run", fake_flwr_run)
    monkeypatch.setattr(FlowerProcesses, "superlink", lambda *a, **k: None)
    parser = argparse.ArgumentParser()
    simulate.configure_parser(parser)
    args = parser.parse_args(["--gpus-per-robot", "0.5", "--work-dir", str(tmp_path)])
    assert simulate.run(args) == 0
    assert seen["client-resources-num-gpus"] == 0.5 and seen["client-resources-num-cpus"] == 1
    seen.clear()
    assert simulate.run(parser.parse_args(["--work-dir", str(tmp_path)])) == 0
    assert "client-resources-num-gpus" not in seen  # no GPU share unless asked: Ray then hides GPUs

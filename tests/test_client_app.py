"""The robots' ClientApp, its handlers called directly through an in-process grid."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from flwr.app import ArrayRecord, ConfigRecord, Message, RecordDict
from flwr.serverapp.strategy import FedAvg

from mtf_grasp_app.client_app import app as client_app
from mtf_grasp_app.federation.robot import new_model
from mtf_grasp_app.settings import load_settings
from strategies import FedNova, LocalGrid, MTFGrasp

N = 4


def run_config(data_dir, **extra):
    config = {"data-dir": str(data_dir), "image-size": 32, "batch-size": 4, "num-top": 2,
              "partitioning": "iid", "top-epochs": 1, "low-epochs": 1, "local-epochs": 1, "seed": 3,
              "min-robots": N}
    config.update(extra)
    return config


def grid(data_dir, **extra) -> LocalGrid:
    torch.set_num_threads(1)
    nodes = {100 + 11 * p: {"partition-id": p, "num-partitions": N} for p in range(N)}
    return LocalGrid(client_app, nodes, run_config(data_dir, **extra))


def initial(data_dir) -> ArrayRecord:
    return ArrayRecord(new_model(load_settings(run_config(data_dir))).state_dict())


def test_query_reports_scores_only(tiny_synthetic):
    g = grid(tiny_synthetic)
    node = next(iter(g.contexts))
    msg = Message(RecordDict({"config": ConfigRecord()}), dst_node_id=node, message_type="query")
    (reply,) = g.pull_messages(g.push_messages([msg]))
    metrics = reply.content["metrics"]
    assert set(metrics) == {"num-examples", "dds", "partition-id"}
    train_size = 28 - round(0.1 * 28)  # 10 % held out first
    assert metrics["num-examples"] in (train_size // N, train_size // N + 1)
    assert 1.0 <= metrics["dds"] <= 7.0


def test_train_handler_returns_model_and_steps(tiny_synthetic):
    g = grid(tiny_synthetic)
    node = next(iter(g.contexts))
    arrays = initial(tiny_synthetic)
    msg = Message(RecordDict({"arrays": arrays, "config": ConfigRecord({"local-epochs": 2, "server-round": 1})}),
                  dst_node_id=node, message_type="train")
    (reply,) = g.pull_messages(g.push_messages([msg]))
    assert not reply.has_error(), reply.error.reason if reply.has_error() else ""
    metrics = reply.content["metrics"]
    n = metrics["num-examples"]
    assert metrics["num-steps"] == 2 * -(-n // 4)
    assert metrics["normaliser"] == metrics["num-steps"]
    changed = [k for k in arrays if not np.array_equal(arrays[k].numpy(), reply.content["arrays"][k].numpy())]
    assert changed


def test_group_action_without_seed_is_an_error_reply(tiny_synthetic):
    g = grid(tiny_synthetic)
    node = next(iter(g.contexts))
    msg = Message(RecordDict({"config": ConfigRecord({"local-epochs": 1})}), dst_node_id=node,
                  message_type="train.group")
    (reply,) = g.pull_messages(g.push_messages([msg]))
    assert reply.has_error() and "no seed" in reply.error.reason


@pytest.mark.parametrize("aggregation", ["fedavg", "fednova"])
def test_mtf_round_through_the_real_client_app(tiny_synthetic, aggregation):
    g = grid(tiny_synthetic)
    strategy = MTFGrasp(num_top=2, top_epochs=1, low_epochs=1, aggregation=aggregation, min_nodes=N)
    result = strategy.start(g, initial(tiny_synthetic), num_rounds=1, timeout=120)
    outcome = strategy.history[0]
    assert outcome.num_updates == N and not outcome.to_dict()["failures"]
    assert outcome.logical_bytes == 2 * N * initial(tiny_synthetic).count_bytes()
    kinds = [m.metadata.message_type for m in g.delivered]
    assert kinds.count("train.top") == 2 and kinds.count("train.group") == 2
    assert kinds.count("train.aggregate") == 2 and kinds.count("train") == N - 2
    assert all(np.isfinite(a.numpy()).all() for a in result.arrays.values())


def test_one_group_per_robot_without_top_epochs_is_fedavg(tiny_synthetic):
    # Robots train bit-identically on both paths; only the averaging differs in rounding (this
    # package averages in float64, Flower's FedAvg in float32).
    mtf = MTFGrasp(num_top=N, top_epochs=0, low_epochs=1, min_nodes=N)
    a = mtf.start(grid(tiny_synthetic), initial(tiny_synthetic), num_rounds=1, timeout=120)
    b = FedAvg(min_available_nodes=N).start(grid(tiny_synthetic), initial(tiny_synthetic), num_rounds=1,
                                            train_config=ConfigRecord({"local-epochs": 1}))
    for key in a.arrays:
        np.testing.assert_allclose(a.arrays[key].numpy(), b.arrays[key].numpy(), rtol=1e-5, atol=1e-7)


def test_fednova_on_the_real_client_app(tiny_synthetic):
    result = FedNova(min_available_nodes=N).start(grid(tiny_synthetic), initial(tiny_synthetic), num_rounds=1,
                                                  train_config=ConfigRecord({"local-epochs": 1}))
    assert all(np.isfinite(a.numpy()).all() for a in result.arrays.values())


def test_evaluate_local_model_after_training(tiny_synthetic):
    g = grid(tiny_synthetic)
    strategy = MTFGrasp(num_top=2, top_epochs=1, low_epochs=1, min_nodes=N)
    strategy.start(g, initial(tiny_synthetic), num_rounds=1, timeout=120)
    per_robot = strategy.evaluate_robots(g, timeout=60, config=ConfigRecord({"model": "local"}))
    assert set(per_robot) == {str(p) for p in range(N)}
    assert all(0.0 <= float(m["accuracy"]) <= 1.0 for m in per_robot.values())


def test_robots_with_own_folders_and_no_partition_id_draw_their_own_seeds(tiny_synthetic, tmp_path):
    import shutil

    from mtf_grasp_app.federation.robot import load_robot_data

    settings = load_settings(run_config(tiny_synthetic))
    first, second = (shutil.copytree(tiny_synthetic, tmp_path / name) for name in ("robot-a", "robot-b"))
    a = load_robot_data(settings, {"data-dir": str(first)})
    b = load_robot_data(settings, {"data-dir": str(second)})
    again = load_robot_data(settings, {"data-dir": str(tmp_path / "robot-a" / ".." / "robot-a")})
    numbered = load_robot_data(settings, {"data-dir": str(second), "partition-id": 5})
    assert a.partition_id == b.partition_id == -1
    assert a.seed_id != b.seed_id  # same samples, different folders: different batches
    assert again.seed_id == a.seed_id  # the same folder, however it is spelled
    assert numbered.seed_id == 5


def test_robots_train_on_mirrored_images_when_the_run_config_asks(tiny_synthetic):
    from mtf_grasp_app.federation.robot import load_robot_data

    for mirror in (True, False):
        settings = load_settings({**run_config(tiny_synthetic), "augment-mirror": mirror})
        train_set = load_robot_data(settings, {"partition-id": 0, "num-partitions": N}).train_set(settings, seed=1)
        assert train_set.augment and train_set.mirror is mirror
    assert not load_settings(run_config(tiny_synthetic)).augment_mirror  # the default: quarter turns only


def test_loading_the_client_app_and_answering_query_need_no_torch(tiny_synthetic):
    # A deployed robot starts a process per message: one that only answers `query` must not pay for torch.
    import json
    import subprocess
    import sys
    from pathlib import Path

    code = f"""
import json, sys
from flwr.app import ConfigRecord, Message, RecordDict
from mtf_grasp_app.client_app import app
from strategies import LocalGrid
loaded = "torch" in sys.modules
grid = LocalGrid(app, {{7: {{"partition-id": 1, "num-partitions": {N}}}}}, {run_config(tiny_synthetic)!r})
query = Message(RecordDict({{"config": ConfigRecord()}}), dst_node_id=7, message_type="query")
(reply,) = grid.pull_messages(grid.push_messages([query]))
print(json.dumps({{"loaded": loaded, "answered": "torch" in sys.modules, "error": reply.has_error(),
                  "metrics": sorted(reply.content["metrics"]) if not reply.has_error() else reply.error.reason}}))
"""
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=False,
                          cwd=Path(__file__).resolve().parents[1])
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result == {"loaded": False, "answered": False, "error": False,
                      "metrics": ["dds", "num-examples", "partition-id"]}

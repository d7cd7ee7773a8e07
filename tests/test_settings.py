"""Bad input before training: every case stops the run with a message naming the key or file.

The run config is checked by :func:`mtf_grasp_app.settings.load_settings` (unknown keys, values out
of range, missing folders and files); the dataset by the ServerApp before it asks any robot for
anything; ``num-top`` against the robots that answered, before any training message. Robots with
a single class or without samples get the DDS the paper defines, and a warning.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import pytest

import mtf_grasp_app.federation.robot as robot_module
from mtf_grasp_app.client_app import app as client_app
from mtf_grasp_app.settings import ConfigError, load_settings
from strategies import LocalGrid
from strategies.mtf_grasp import NotEnoughUpdates
from strategies.nodes import query_robots
from strategies.ranking import rank_robots
from tests.federation.test_reliability import N, node_configs, results, run_config, serve


@pytest.fixture(autouse=True)
def _one_thread(monkeypatch):
    monkeypatch.setenv("MTF_GRASP_THREADS", "1")


def message_types(grid: LocalGrid) -> set[str]:
    return {m.metadata.message_type for m in grid.delivered}


# ---------------------------------------------------------------------------- the run config
@pytest.mark.parametrize(
    "changes, key, text",
    [
        ({"beta": 1.5}, "beta", "must be in [0, 1], got 1.5"),
        ({"beta": -0.1}, "beta", "must be in [0, 1], got -0.1"),
        ({"alpha": 1.01}, "alpha", "must be in [0, 1], got 1.01"),
        ({"alpha": -0.5}, "alpha", "must be in [0, 1], got -0.5"),
        ({"num-top": 0}, "num-top", "must be >= 1, got 0"),
        ({"lambda-dds": -0.1}, "lambda-dds", "must be >= 0, got -0.1"),
        ({"lambda-dqs": -1.0}, "lambda-dqs", "must be >= 0, got -1.0"),
        ({"lambda-dds": 0.0, "lambda-dqs": 0.0}, "lambda-dds", "lambda-dds and lambda-dqs cannot both be 0"),
        ({"betta": 0.5}, "betta", "unknown key; known keys: alpha, augment, augment-mirror, batch-size"),
        ({"num-server-rounds": "ten"}, "num-server-rounds", "expected an integer, got 'ten'"),
        ({"strategy": "fedprox"}, "strategy", "'fedprox' is not one of mtf-avg, mtf-nova, fedavg, fednova"),
        ({"min-updates": 0}, "min-updates", "must be >= 1, got 0"),
        ({"phase-timeout": 0.0}, "phase-timeout", "must be > 0, got 0.0"),
        ({"num-top": 8}, "num-top", "must be <= min-robots (7), got 8"),
        ({"lr": float("nan")}, "lr", "expected a finite number, got nan"),
        ({"lambda-dds": float("inf")}, "lambda-dds", "expected a finite number, got inf"),
        ({"node-timeout": float("nan")}, "node-timeout", "expected a finite number, got nan"),
        ({"image-size": 44}, "image-size", "must be a multiple of 8, got 44"),
        ({"model": "equivariant", "image-size": 20}, "image-size", "must be a multiple of 8, got 20"),
        ({"model": "resnet"}, "model",
         "'resnet' is not one of grconvnet-lite, ggcnn-lite, ggcnn, grconvnet, equivariant"),
        ({"fednova-max-extrapolation": 0.9}, "fednova-max-extrapolation", "must be >= 1 (or 0: the FedNova paper's"),
        ({"fednova-max-extrapolation": -1.0}, "fednova-max-extrapolation", "must be >= 1"),
    ],
)
def test_invalid_values_name_their_key(changes: dict[str, Any], key: str, text: str):
    with pytest.raises(ConfigError) as caught:
        load_settings(changes)
    assert caught.value.key == key
    assert str(caught.value).startswith(f"run config '{key}': ")
    assert text in str(caught.value)


def test_every_model_takes_any_multiple_of_8():
    # the equivariant net pools 4 times but pads other even sizes itself
    assert load_settings({"model": "equivariant", "image-size": 40}).image_size == 40


def test_missing_paths_name_key_and_path(tmp_path):
    for key, message in (("data-dir", "folder {} does not exist"), ("categories", "file {} does not exist"),
                         ("resume-from", "checkpoint {} does not exist")):
        missing = tmp_path / f"no-{key}"
        with pytest.raises(ConfigError) as caught:
            load_settings({key: str(missing)})
        assert str(caught.value) == f"run config '{key}': " + message.format(missing)
    with pytest.raises(ConfigError, match="run config 'data-dir': dataset 'cornell' needs data-dir"):
        load_settings({"dataset": "cornell"})


@pytest.mark.parametrize("num_top", [4, 5])
def test_num_top_at_least_the_number_of_robots(num_top):
    with pytest.raises(ConfigError) as caught:
        load_settings({"num-top": num_top}).check_num_robots(4)
    assert str(caught.value) == f"run config 'num-top': must be in [1, 3] with 4 robots, got {num_top}"
    # vanilla strategies do not use num-top, except for the quantity skew's robot tier
    load_settings({"num-top": num_top, "strategy": "fedavg", "partitioning": "iid"}).check_num_robots(4)


# ---------------------------------------------------------------------------- through the ServerApp
def test_unknown_key_stops_the_server_before_any_message(tiny_synthetic, tmp_path):
    config = run_config(tiny_synthetic, tmp_path, "unknown", **{"num-rounds": 3})
    grid = LocalGrid(client_app, node_configs(), {})
    with pytest.raises(ConfigError, match="run config 'num-rounds': unknown key"):
        serve(config, grid)
    assert grid.delivered == []


def test_num_top_not_below_the_robots_stops_before_training(tiny_synthetic, tmp_path):
    config = run_config(tiny_synthetic, tmp_path, "j-n", **{"num-top": N})
    grid = LocalGrid(client_app, node_configs(), config)
    with pytest.raises(ConfigError, match=r"run config 'num-top': must be in \[1, 3\] with 4 robots, got 4"):
        serve(config, grid)
    assert grid.delivered == []  # checked against the connected robots, before they load any data
    assert results(config)["status"] == "failed"


CORNELL_FILES = "(pcdXXXXr.png, pcdXXXXd.tiff or pcdXXXX.txt, pcdXXXXcpos.txt)"


def test_empty_dataset_folder_stops_before_any_message(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    config = run_config(empty, tmp_path, "run")
    grid = LocalGrid(client_app, node_configs(), config)
    with pytest.raises(ConfigError) as caught:
        serve(config, grid)
    assert caught.value.key == "data-dir"
    assert str(caught.value) == (f"run config 'data-dir': no Cornell images (pcdXXXXr.png) found under {empty}: "
                                 f"give data-dir a folder in Cornell's layout {CORNELL_FILES}")
    assert grid.delivered == []
    res = results(config)
    assert res["status"] == "failed" and f"found under {empty}" in res["final"]["error"]


def test_categories_file_missing_samples_names_the_file(tiny_synthetic, tmp_path):
    lines = (tiny_synthetic / "categories.csv").read_text().splitlines()
    partial = tmp_path / "partial.csv"
    partial.write_text("\n".join([lines[0], *lines[4:]]) + "\n")  # pcd0100..pcd0102 left out
    config = run_config(tiny_synthetic, tmp_path, "partial", categories=str(partial))
    grid = LocalGrid(client_app, node_configs(), config)
    with pytest.raises(ConfigError) as caught:
        serve(config, grid)
    assert caught.value.key == "categories"
    assert str(caught.value) == (f"run config 'categories': 3 of 28 sample(s) have no category in {partial}: "
                                 "pcd0100, pcd0101, pcd0102")
    assert grid.delivered == []


def test_robot_with_an_empty_own_folder_stops_the_run_naming_it(tiny_synthetic, tmp_path):
    empty = tmp_path / "robot-3-data"
    empty.mkdir()
    nodes = node_configs()
    nodes[133] = {"data-dir": str(empty), "partition-id": 3}
    config = run_config(tiny_synthetic, tmp_path, "own-empty")
    grid = LocalGrid(client_app, nodes, config)
    with pytest.raises(NotEnoughUpdates) as caught:
        serve(config, grid)
    assert str(caught.value) == (
        f"only 3 of 4 robots answered the query, min-robots=4: DataError: no Cornell images "
        f"(pcdXXXXr.png) found under {empty}: give data-dir a folder in Cornell's layout {CORNELL_FILES} (node 133)")
    assert message_types(grid) == {"query"}


def test_partitioning_that_leaves_robots_without_samples_stops_before_training(tiny_synthetic, tmp_path):
    # beta = 1: every sample goes to the two would-be top-level robots, robots 2 and 3 get none
    config = run_config(tiny_synthetic, tmp_path, "beta-1", beta=1.0)
    grid = LocalGrid(client_app, node_configs(), config)
    with pytest.raises(NotEnoughUpdates) as caught:
        serve(config, grid)
    message = str(caught.value)
    assert message.startswith("only 0 of 4 robots answered the query, min-robots=4: ValueError: ")
    assert "robots [2, 3] receive no samples under partitioning='quantity'" in message
    assert "beta=1.0" in message and message.endswith("(nodes 100, 111, 122, 133)")
    assert message_types(grid) == {"query"}


def test_single_class_robots_score_dds_one_with_a_warning(tiny_synthetic, tmp_path, caplog, monkeypatch):
    robot_module._robot_data.cache_clear()  # load (and warn) afresh
    # alpha = 0 with 7 robots and 7 classes: each class lives on one robot only
    config = run_config(tiny_synthetic, tmp_path, "unused", partitioning="class", alpha=0.0)
    grid = LocalGrid(client_app, node_configs(7), config)
    with caplog.at_level(logging.WARNING):
        reports = query_robots(grid, sorted(grid.contexts), timeout=60)
    assert [r.dds for r in reports] == [1.0] * 7
    for p in range(7):
        assert f"Robot {p} holds a single class (DDS 1.0)" in caplog.text
    ranking = rank_robots(reports, num_top=2)
    assert len(ranking.top_level) == 2  # ranked by sample count, then key (DDS ties)


def test_pyproject_run_config_is_the_settings_defaults():
    # [tool.flwr.app.config] is what `flwr run` accepts; RunSettings is what the app checks: one
    # list of keys with one set of defaults.
    import tomllib

    from mtf_grasp_app.settings import RunSettings

    root = Path(__file__).resolve().parents[1]
    declared = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["flwr"]["app"]["config"]
    assert declared == RunSettings().to_run_config()


@pytest.mark.parametrize("changes, text", [
    ({"strategy": "fednova"}, "fednova needs optimizer = \"sgd\" (FedNova's normaliser is exact"),
    ({"strategy": "mtf-nova", "optimizer": "adam"}, "not for 'adam'"),
])
def test_fednova_with_adam_is_refused_when_a_run_starts(changes, text):
    settings = load_settings(changes)  # a past run's results.json still loads (the report reads them)
    with pytest.raises(ConfigError) as caught:
        settings.check_trainable()
    assert caught.value.key == "optimizer" and text in str(caught.value)


def test_fednova_strategies_run_with_sgd():
    load_settings({"strategy": "fednova", "optimizer": "sgd", "momentum": 0.9}).check_trainable()
    load_settings({"strategy": "mtf-nova", "optimizer": "sgd"}).check_trainable()
    load_settings({"strategy": "mtf-avg", "optimizer": "adam"}).check_trainable()


def test_the_fednova_bound_reaches_the_strategies_as_none_for_zero():
    assert load_settings({}).max_extrapolation == 1.0
    assert load_settings({"fednova-max-extrapolation": 0.0}).max_extrapolation is None
    assert load_settings({"fednova-max-extrapolation": 2}).max_extrapolation == 2.0


# ---------------------------------------------------------------------------- what importing loads
def _modules_loaded_by(module: str) -> set[str]:
    """The modules ``import module`` loads in a fresh interpreter."""
    import subprocess
    import sys

    code = f"import sys, {module}; print(' '.join(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=Path(__file__).resolve().parents[1])
    return set(out.stdout.split())


def test_importing_the_settings_loads_no_reader_generator_cv2_or_torch():
    loaded = _modules_loaded_by("mtf_grasp_app.settings")
    assert not {m for m in loaded if m.split(".")[0] in ("cv2", "torch")}
    # of the data layer only its leaf of names and specs
    assert {m for m in loaded if m.startswith("mtf_grasp_app.data")} == {"mtf_grasp_app.data",
                                                                          "mtf_grasp_app.data.specs"}
    assert {m for m in loaded if m.startswith("mtf_grasp_app.grasp.")} <= {
        "mtf_grasp_app.grasp.devices", "mtf_grasp_app.grasp.models", "mtf_grasp_app.grasp.optim"}


def test_the_fault_drills_read_config_error_without_the_data_layer_or_the_settings():
    loaded = _modules_loaded_by("mtf_grasp_app.federation.faults")
    assert {m for m in loaded if m.startswith("mtf_grasp_app.")} == {
        "mtf_grasp_app.errors", "mtf_grasp_app.federation", "mtf_grasp_app.federation.faults"}


def test_the_settings_leaf_of_the_data_layer_agrees_with_the_modules_that_use_it():
    from mtf_grasp_app.data import loading, partitioning, specs, splits
    from mtf_grasp_app.data.categories import PAPER_CLASS_COUNTS
    from mtf_grasp_app.data.synthetic import DEFAULT_IMAGES
    from mtf_grasp_app.errors import UserError

    assert specs.DEFAULT_IMAGES == DEFAULT_IMAGES == sum(PAPER_CLASS_COUNTS)
    # the old import paths still name the same objects
    assert (loading.DataSpec, loading.DATASETS) == (specs.DataSpec, specs.DATASETS)
    assert (partitioning.PartitionSpec, partitioning.PARTITIONINGS, splits.SPLITS) == (
        specs.PartitionSpec, specs.PARTITIONINGS, specs.SPLITS)
    assert issubclass(ConfigError, UserError) and issubclass(ConfigError, ValueError)  # settings' ConfigError

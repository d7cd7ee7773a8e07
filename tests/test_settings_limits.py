"""Bad run-config input refused before any training, naming the key.

Caps where memory or time grows with a value, ``run-name`` as one plain folder name,
``output-dir`` checked before any robot loads data, NaN/inf refused for every float key, and
``--run-config KEY=VALUE`` values that are not TOML (an unquoted string) named with the fix.
"""

from __future__ import annotations

import os
from dataclasses import fields

import pytest

from mtf_grasp_app.client_app import app as client_app
from mtf_grasp_app.commands.options import read_run_config_args
from mtf_grasp_app.settings import UPPER_BOUNDS, ConfigError, RunSettings, load_settings
from strategies import LocalGrid
from tests.federation.test_reliability import node_configs, run_config, serve

FLOAT_KEYS = [f.name.replace("_", "-") for f in fields(RunSettings) if isinstance(f.default, float)]


def refused(values: dict[str, object], check_paths: bool = False) -> ConfigError:
    with pytest.raises(ConfigError) as caught:
        load_settings(values, check_paths=check_paths)
    return caught.value


@pytest.mark.parametrize("key", FLOAT_KEYS)
@pytest.mark.parametrize("value", [float("nan"), float("inf"), float("-inf")])
def test_every_float_key_refuses_nan_and_inf(key, value):
    error = refused({key: value})
    assert error.key == key and "expected a finite number" in str(error)


@pytest.mark.parametrize("key", sorted(UPPER_BOUNDS))
def test_values_past_their_cap_are_refused_naming_the_key(key):
    cap = UPPER_BOUNDS[key]
    too_big = cap + 8 if isinstance(cap, int) else cap * 2  # + 8 keeps image-size a multiple of 8
    error = refused({key: too_big})
    assert error.key == key and f"must be <= {cap:g}" in str(error)
    assert load_settings({key: cap}, check_paths=False)  # the cap itself is allowed


def test_image_size_65536_names_image_size_not_data_dir():
    error = refused({"image-size": 65536})
    assert error.key == "image-size" and "must be <= 1024, got 65536" in str(error)


@pytest.mark.parametrize(
    "name, problem",
    [
        ("../../../ESCAPED", "contains a path separator"),
        ("a/b", "contains a path separator"),
        ("a\\b", "contains a path separator"),
        ("/tmp/abs", "contains a path separator"),
        ("..", "is not a folder name"),
        (".", "is not a folder name"),
        ("   ", "is blank"),
        (" run ", "has surrounding spaces"),
        ("nul\0byte", "contains a path separator"),
    ],
)
def test_run_name_must_be_a_plain_folder_name(name, problem):
    error = refused({"run-name": name})
    assert error.key == "run-name" and problem in str(error) and "plain folder name" in str(error)


def test_plain_run_names_pass():
    for name in ("mtf-avg-beta0.7", "run_1", "2026-01-01.x"):
        assert load_settings({"run-name": name}, check_paths=False).run_name == name


def test_output_dir_that_is_a_file_is_refused(tmp_path):
    a_file = tmp_path / "results.txt"
    a_file.write_text("x")
    error = refused({"output-dir": str(a_file)}, check_paths=True)
    assert error.key == "output-dir" and f"{a_file} is a file, not a folder" in str(error)
    error = refused({"output-dir": str(a_file / "below")}, check_paths=True)
    assert error.key == "output-dir" and f"cannot be created: {a_file} is a file" in str(error)


def test_output_dir_that_is_not_writable_is_refused(tmp_path, monkeypatch):
    locked = tmp_path / "read-only"
    locked.mkdir()
    locked.chmod(0o500)
    if os.geteuid() == 0:  # root writes into read-only folders: let the check see what a user would
        real_access = os.access
        monkeypatch.setattr("mtf_grasp_app.settings.os.access",
                            lambda path, mode: False if str(path) == str(locked) else real_access(path, mode))
    try:
        error = refused({"output-dir": str(locked / "out")}, check_paths=True)
    finally:
        locked.chmod(0o700)
    assert error.key == "output-dir"
    assert f"{locked / 'out'} (its nearest existing folder {locked}) is not writable" in str(error)


def test_output_dir_is_checked_before_any_robot_loads_data(tiny_synthetic, tmp_path):
    a_file = tmp_path / "out"
    a_file.write_text("x")
    config = run_config(tiny_synthetic, a_file, "r")
    grid = LocalGrid(client_app, node_configs(), config)
    with pytest.raises(ConfigError) as caught:
        serve(config, grid)
    assert caught.value.key == "output-dir"
    assert not grid.delivered  # no robot was asked anything, so none loaded its data


@pytest.mark.parametrize(
    "item, key, text",
    [
        ("strategy=fedavg", "strategy", "a string needs double quotes: strategy=\"fedavg\""),
        ("lr=0.01 model=ggcnn", "model", "model=\"ggcnn\""),
        ("lr=1e", "lr", "is not a TOML value"),
        ("run-name=my run", "run-name", "run-name=\"my\""),
    ],
)
def test_unquoted_run_config_value_gets_the_quoted_form(item, key, text):
    with pytest.raises(ConfigError) as caught:
        read_run_config_args([item])
    assert caught.value.key == key and text in str(caught.value)


def test_run_config_pairs_as_flwr_run_takes_them():
    values = read_run_config_args(['lr=0.01 strategy="fedavg"', 'run-name="a b"', "augment=false"])
    assert values == {"lr": 0.01, "strategy": "fedavg", "run-name": "a b", "augment": False}


def test_run_config_file_errors_name_the_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("strategy = fedavg\n")
    with pytest.raises(ValueError, match=r"bad\.toml: not valid TOML"):
        read_run_config_args([str(bad)])
    latin = tmp_path / "latin.toml"
    latin.write_bytes(b'run-name = "caf\xe9"\n')
    with pytest.raises(ValueError, match=r"latin\.toml: not UTF-8 text"):
        read_run_config_args([str(latin)])

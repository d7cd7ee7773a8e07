"""Run-config paths resolve under the roots the operator set, on the server and on each robot."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from flwr.app import ArrayRecord, ConfigRecord, Context, Message, RecordDict

from mtf_grasp_app import server_app
from mtf_grasp_app.client_app import app as client_app
from mtf_grasp_app.commands.flwr_cli import flower_env
from mtf_grasp_app.errors import ConfigError
from mtf_grasp_app.federation.roots import (
    DATA_ROOT_KEY,
    ROBOT_ROOT_ENV,
    SERVER_ROOT_ENV,
    check_server_paths,
    robot_roots,
    server_roots,
)
from mtf_grasp_app.settings import load_settings
from strategies import LocalGrid


@pytest.fixture
def server_root(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A server whose operator allows ``tmp_path/root`` only; ``tmp_path/outside`` holds a file beside it."""
    root = tmp_path / "root"
    (root / "outputs").mkdir(parents=True)
    (tmp_path / "outside").mkdir()
    (tmp_path / "outside" / "model.pt").write_bytes(b"not a model")
    monkeypatch.setenv(SERVER_ROOT_ENV, str(root))
    return root


def server_main(run_config: dict[str, object]) -> None:
    """The ServerApp's main as a SuperExec calls it (the refusal comes before the grid is used)."""
    context = Context(run_id=1, node_id=0, node_config={}, state=RecordDict(), run_config=run_config)
    server_app.main(None, context)  # type: ignore[arg-type]


@pytest.mark.parametrize("key", ["initial-model", "resume-from"])
def test_server_refuses_a_model_outside_its_root(server_root: Path, key: str):
    outside = str(server_root.parent / "outside" / "model.pt")
    with pytest.raises(ConfigError) as caught:
        server_main({key: outside, "output-dir": str(server_root / "outputs")})
    assert caught.value.key == key
    assert "outside the folders" in str(caught.value)


def test_server_refuses_before_looking_for_the_file(server_root: Path):
    # a missing file outside the root gets the same answer as an existing one: no existence oracle
    missing = str(server_root.parent / "outside" / "no-such.pt")
    with pytest.raises(ConfigError, match="outside the folders") as caught:
        server_main({"initial-model": missing, "output-dir": str(server_root / "outputs")})
    assert caught.value.key == "initial-model"


def test_server_refuses_a_dotdot_escape(server_root: Path):
    escape = str(server_root / "outputs" / ".." / ".." / "outside")
    with pytest.raises(ConfigError) as caught:
        server_main({"output-dir": escape})
    assert caught.value.key == "output-dir"


def test_server_refuses_a_symlink_escape(server_root: Path):
    (server_root / "data").symlink_to(server_root.parent / "outside", target_is_directory=True)
    with pytest.raises(ConfigError) as caught:
        server_main({"dataset": "cornell", "data-dir": str(server_root / "data"),
                     "output-dir": str(server_root / "outputs")})
    assert caught.value.key == "data-dir"
    (server_root / "cats.csv").symlink_to(server_root.parent / "outside" / "model.pt")
    with pytest.raises(ConfigError) as caught:
        server_main({"categories": str(server_root / "cats.csv"), "output-dir": str(server_root / "outputs")})
    assert caught.value.key == "categories"


def test_server_accepts_paths_under_its_root(server_root: Path):
    (server_root / "cornell").mkdir()
    settings = server_app.preflight_settings({"dataset": "cornell", "data-dir": str(server_root / "cornell"),
                                              "output-dir": str(server_root / "outputs" / "new")})
    assert settings.data_dir == str(server_root / "cornell")


def test_server_data_paths_are_not_its_own_when_robots_evaluate(server_root: Path):
    # with evaluation = "robots" the server reads no dataset: data-dir is the robots' business
    settings = load_settings({"evaluation": "robots", "dataset": "cornell", "data-dir": "/elsewhere",
                              "output-dir": str(server_root / "outputs")}, check_paths=False)
    check_server_paths(settings, [server_root])
    with pytest.raises(ConfigError) as caught:
        check_server_paths(settings.replace(evaluation="server"), [server_root])
    assert caught.value.key == "data-dir"


def test_server_root_defaults_to_the_working_folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    monkeypatch.delenv(SERVER_ROOT_ENV)
    monkeypatch.chdir(tmp_path)
    assert server_roots() == (tmp_path.resolve(),)
    check_server_paths(load_settings({}, check_paths=False))  # output-dir "outputs": under the working folder
    with pytest.raises(ConfigError) as caught:
        check_server_paths(load_settings({"output-dir": str(tmp_path.parent)}, check_paths=False))
    assert caught.value.key == "output-dir"


def test_several_server_roots(tmp_path: Path):
    first, second = tmp_path / "a", tmp_path / "b"
    assert server_roots({SERVER_ROOT_ENV: f"{first}{os.pathsep}{second}"}) == (first.resolve(), second.resolve())


def test_local_commands_let_the_operator_name_any_path(monkeypatch: pytest.MonkeyPatch, tmp_path: Path):
    monkeypatch.delenv(SERVER_ROOT_ENV)
    monkeypatch.delenv(ROBOT_ROOT_ENV)
    env = flower_env(tmp_path / "home")
    assert env[SERVER_ROOT_ENV] == env[ROBOT_ROOT_ENV] == os.sep
    monkeypatch.setenv(SERVER_ROOT_ENV, str(tmp_path))
    assert flower_env(tmp_path / "home")[SERVER_ROOT_ENV] == str(tmp_path)  # the operator's own choice is kept


# ------------------------------------------------------------------ a robot


def robot_reply(run_config: dict[str, object], node_config: dict[str, object], message_type: str = "query",
                content: RecordDict | None = None) -> Message:
    grid = LocalGrid(client_app, {7: node_config}, run_config)
    message = Message(content or RecordDict({"config": ConfigRecord()}), dst_node_id=7, message_type=message_type)
    (reply,) = grid.pull_messages(grid.push_messages([message]))
    return reply


@pytest.fixture
def robot_root(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A robot with no root of its own in the environment; its node config names ``tmp_path/root``."""
    monkeypatch.delenv(ROBOT_ROOT_ENV)
    root = tmp_path / "root"
    root.mkdir()
    (tmp_path / "outside").mkdir()
    return root


def test_robot_refuses_run_config_data_outside_its_root(robot_root: Path, tiny_synthetic: Path):
    reply = robot_reply({"data-dir": str(tiny_synthetic)},
                        {"partition-id": 0, "num-partitions": 4, DATA_ROOT_KEY: str(robot_root)})
    assert reply.has_error()
    assert "ConfigError" in reply.error.reason and "'data-dir'" in reply.error.reason


def test_robot_reads_run_config_data_under_its_root(robot_root: Path, tiny_synthetic: Path):
    (robot_root / "tiny").symlink_to(tiny_synthetic, target_is_directory=True)
    # a link inside the root that leads out of it is refused; the same folder named as a root is read
    reply = robot_reply({"data-dir": str(robot_root / "tiny")},
                        {"partition-id": 0, "num-partitions": 4, DATA_ROOT_KEY: str(robot_root)})
    assert reply.has_error() and "'data-dir'" in reply.error.reason
    reply = robot_reply({"data-dir": str(tiny_synthetic)},
                        {"partition-id": 0, "num-partitions": 4, DATA_ROOT_KEY: str(tiny_synthetic.parent)})
    assert not reply.has_error(), reply.error.reason
    assert reply.content["metrics"]["num-examples"] > 0


def test_robot_refuses_a_dotdot_categories_escape(robot_root: Path, tiny_synthetic: Path):
    secret = robot_root.parent / "outside" / "secret.csv"
    secret.write_text("TOPSECRET-robot\n")
    escape = str(tiny_synthetic / ".." / ".." / ".." / secret.relative_to(secret.anchor))
    reply = robot_reply({"categories": escape}, {"data-dir": str(tiny_synthetic)})
    assert reply.has_error()
    assert "'categories'" in reply.error.reason and "TOPSECRET" not in reply.error.reason


def test_robot_own_data_dir_is_a_root(robot_root: Path, tiny_synthetic: Path):
    assert robot_roots({"data-dir": str(tiny_synthetic)}, {})[-1] == tiny_synthetic.resolve()
    reply = robot_reply({"categories": str(tiny_synthetic / "z.txt")}, {"data-dir": str(tiny_synthetic)})
    assert not reply.has_error(), reply.error.reason


def test_robot_root_from_its_environment(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    monkeypatch.setenv(ROBOT_ROOT_ENV, str(tmp_path))
    assert robot_roots({}) == (tmp_path.resolve(),)
    assert robot_roots({DATA_ROOT_KEY: "/srv/data"}) == (Path("/srv/data").resolve(),)  # the node config wins


def test_robot_refuses_to_save_the_final_model_outside_its_root(robot_root: Path, tmp_path: Path):
    outside = tmp_path / "outside"
    content = RecordDict({"arrays": ArrayRecord(), "config": ConfigRecord({"run-name": "r"})})
    reply = robot_reply({"output-dir": str(outside)}, {"partition-id": 0, DATA_ROOT_KEY: str(robot_root)},
                        message_type="evaluate.final", content=content)
    assert reply.has_error() and "'output-dir'" in reply.error.reason
    assert not any(outside.iterdir())


def test_a_robot_error_reply_does_not_quote_a_file_under_its_root(robot_root: Path, tiny_synthetic: Path):
    secret = robot_root / "categories.csv"
    secret.write_text("TOPSECRET-robot,the site's password\npcd0100,tools\n")
    reply = robot_reply({"categories": str(secret)}, {"data-dir": str(tiny_synthetic), DATA_ROOT_KEY: str(robot_root)})
    assert reply.has_error()
    assert str(secret) in reply.error.reason and "TOPSECRET" not in reply.error.reason

"""A real Flower deployment on 127.0.0.1: one ``flower-superlink`` (not ``--simulation``) and seven
``flower-supernode`` processes, the app run with ``flwr run . <connection>``.

Every test stops what it started by PID and checks that no process carrying its FLWR_HOME is
left. Timeouts are generous: each message starts a new ClientApp process (torch import), which
takes many seconds on a loaded 2-core machine.
"""

from __future__ import annotations

import json
import os
import socket
import ssl
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from mtf_grasp_app.commands.deploy_local import (
    LocalDeployment,
    make_node_keys,
    processes_of,
    robot_node_configs,
)
from mtf_grasp_app.commands.processes import free_port
from mtf_grasp_app.grasp.checkpoint import load_model

NUM_ROBOTS = 7
STARTUP_TIMEOUT = 300.0  # seconds for the SuperLink and all SuperNodes to come up
RUN_TIMEOUT = 900.0  # seconds for one flwr run
# Each robot's answer to one message must fit in this, ClientApp start included. 30 s was too
# little at a load average of 13 on 2 cores (healthy robots timed out); a killed SuperNode is
# reported by the SuperLink itself ("Node Unavailable", 2 missed 30 s heartbeats), so a generous
# value does not slow the fault test down much.
PHASE_TIMEOUT = 120.0

QUICK = {
    "num-top": 2,
    "top-epochs": 1,
    "low-epochs": 1,
    "image-size": 32,
    "min-robots": NUM_ROBOTS,
    "node-timeout": 300.0,
    "evaluate-robots": False,
}


def _config(data_dir: Path, out: Path, name: str, **extra: object) -> dict[str, object]:
    return {**QUICK, "data-dir": str(data_dir), "output-dir": str(out), "run-name": name, **extra}


def _assert_all_stopped(deployment: LocalDeployment, started: list[subprocess.Popen], pids: list[int]) -> None:
    """Every process started here has exited, and none of their descendants (all of which carry
    this deployment's FLWR_HOME) is left, whether or not it was running before the run."""
    assert pids  # the processes were there while the deployment ran
    assert [p.args[0] for p in started if p.poll() is None] == []
    assert deployment.pids() == []


def _check_results(results: dict, rounds: int) -> None:
    assert results["status"] == "completed"
    assert [r["round"] for r in results["rounds"]] == list(range(1, rounds + 1))
    # the robots' node configs reached their ClientApps: every partition id reported once
    assert sorted(r["partition-id"] for r in results["ranking"]) == list(range(NUM_ROBOTS))
    assert [r["tier"] for r in results["ranking"]].count("top") == 2
    # evaluated every round, centrally on the server's copy of the dataset (run config data-dir)
    assert results["initial"] is not None
    for entry in results["rounds"]:
        assert 0.0 <= entry["accuracy"] <= 1.0


def _check_start(results: dict, start: Path, config: dict[str, object]) -> None:
    """The run started from ``start``: its record, and the server's first evaluation is of that file's model."""
    import hashlib

    from mtf_grasp_app.federation.run import server_test_set
    from mtf_grasp_app.grasp.training import evaluate
    from mtf_grasp_app.settings import load_settings

    assert results["initial-model"] == {"path": str(start.resolve()),
                                        "sha256": hashlib.sha256(start.read_bytes()).hexdigest()}
    model, _ = load_model(start)
    initial = evaluate(model, server_test_set(load_settings(config, check_paths=False)))
    assert results["initial"]["accuracy"] == initial.accuracy
    assert results["initial"]["loss"] == pytest.approx(initial.loss, rel=1e-5)


# ---------------------------------------------------------------- fast checks of the helpers
def test_node_configs_partition_a_shared_dataset_or_name_own_folders(tmp_path):
    assert robot_node_configs(3) == [{"partition-id": i, "num-partitions": 3} for i in range(3)]
    folders = [tmp_path / "a", tmp_path / "b"]
    for folder in folders:
        folder.mkdir()
    assert robot_node_configs(2, folders) == [{"partition-id": 0, "data-dir": str(folders[0])},
                                              {"partition-id": 1, "data-dir": str(folders[1])}]
    with pytest.raises(ValueError, match="2 robot data folders given for 3 robots"):
        robot_node_configs(3, folders)
    with pytest.raises(FileNotFoundError, match="robot 1: data folder .*missing"):
        robot_node_configs(2, [folders[0], tmp_path / "missing"])


def test_node_keys_are_what_flower_loads(tmp_path):
    from cryptography.hazmat.primitives.serialization import load_ssh_private_key
    from flwr.cli.supernode.register import try_load_public_key

    keys = make_node_keys(tmp_path, ["robot-a", "robot-b"])
    assert [k.private_key.name for k in keys] == ["robot-a", "robot-b"]
    for key in keys:
        assert stat.S_IMODE(key.private_key.stat().st_mode) == 0o600
        assert load_ssh_private_key(key.private_key.read_bytes(), None).curve.name == "secp384r1"
        assert try_load_public_key(key.public_key)  # what `flwr supernode register` reads
    assert keys[0].public_key.read_bytes() != keys[1].public_key.read_bytes()


def test_deployment_rejects_auth_without_tls_and_unknown_isolation(tmp_path):
    configs = robot_node_configs(2)
    with pytest.raises(ValueError, match="needs TLS"):
        LocalDeployment(tmp_path, configs, tls=False, node_auth=True)
    with pytest.raises(ValueError, match="isolation must be one of"):
        LocalDeployment(tmp_path, configs, isolation="thread")
    with pytest.raises(ValueError, match="at least one robot"):
        LocalDeployment(tmp_path, [])


def test_processes_of_finds_processes_by_their_flwr_home(tmp_path):
    home = tmp_path / "home"
    # The child says "ready" once it runs: Popen returns as soon as exec begins, and /proc/PID/environ
    # reads empty until the kernel has set the new program's environment up (a loaded CI machine
    # once read it in that window).
    sleeper = subprocess.Popen(
        [sys.executable, "-c", "import time; print('ready', flush=True); time.sleep(60)"],
        env={**os.environ, "FLWR_HOME": str(home)},
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert sleeper.stdout.readline() == "ready\n"
        assert sleeper.pid in processes_of(home)
        assert sleeper.pid not in processes_of(tmp_path / "other")
    finally:
        sleeper.kill()
        sleeper.wait()
        sleeper.stdout.close()
    assert sleeper.pid not in processes_of(home)


# ---------------------------------------------------------------- real deployments
@pytest.fixture(scope="module")
def robot_folders(tmp_path_factory) -> list[Path]:
    """Seven robots' own data folders (each a small synthetic set, one class over-represented)."""
    from mtf_grasp_app.data.synthetic import generate_synthetic

    base = tmp_path_factory.mktemp("robots")
    return [generate_synthetic(base / f"robot-{i}", seed=100 + i,
                               class_counts=tuple(2 if c == i else 1 for c in range(7)), progress=False)
            for i in range(NUM_ROBOTS)]


def _start_file(path: Path, config: dict[str, object]) -> Path:
    """A model file of the run's network with weights of another seed, for run config initial-model."""
    import torch

    from mtf_grasp_app.grasp.checkpoint import save_model
    from mtf_grasp_app.grasp.models import build_model
    from mtf_grasp_app.settings import load_settings

    settings = load_settings(config, check_paths=False)
    torch.manual_seed(11)
    return save_model(path, build_model(settings.model).state_dict(), settings.to_run_config(),
                      input_crop_size=settings.data.input_crop_size)


@pytest.mark.slow
def test_deployment_insecure_loopback_completes(tiny_synthetic, tmp_path):
    # the ServerApp reads initial-model on its own side and starts the global model from that file
    config = _config(tiny_synthetic, tmp_path / "out", "deploy", **{"num-server-rounds": 1})
    start = _start_file(tmp_path / "start.pt", config)
    deployment = LocalDeployment(tmp_path / "flower", robot_node_configs(NUM_ROBOTS),
                                 startup_timeout=STARTUP_TIMEOUT)
    with deployment:
        names = [name for name, _ in deployment.processes.processes]
        assert names == ["superlink"] + [f"supernode-{i}" for i in range(NUM_ROBOTS)]
        assert deployment.connected_robots() == NUM_ROBOTS
        started = [p for _, p in deployment.processes.processes]
        pids = deployment.pids()
        run_id, status = deployment.run({**config, "initial-model": str(start)}, timeout=RUN_TIMEOUT)
        superlink_command = deployment.processes.processes[0][1].args
    assert status == "finished:completed", f"run {run_id}: see {tmp_path / 'flower'}"
    assert superlink_command[0] == "flower-superlink" and "--simulation" not in superlink_command
    results = json.loads((tmp_path / "out" / "deploy" / "results.json").read_text())
    _check_results(results, rounds=1)
    _check_start(results, start, config)
    theta = results["model-bytes"]
    for entry in results["rounds"]:  # same messages as in simulation: 2 tiers of 7 models up and down
        assert entry["bytes"]["logical"] == 2 * NUM_ROBOTS * theta
        assert entry["bytes"]["physical"] == 3 * NUM_ROBOTS * theta
        assert entry["failures"] == {}
    assert (tmp_path / "out" / "deploy" / "model.pt").is_file()
    # every robot's ClientApp saved the final model and the server checked each file's digest
    delivered = results["final"]["delivered"]
    assert sorted(delivered) == [str(i) for i in range(NUM_ROBOTS)] and results["final"]["delivery-failures"] == {}
    for path in delivered.values():
        assert load_model(path)[1]["run"] == "deploy"
    _assert_all_stopped(deployment, started, pids)


@pytest.mark.slow
def test_deployment_tls_node_auth_own_data_folders(tiny_synthetic, robot_folders, tmp_path):
    # each robot trains on its own folder (node config data-dir); the server evaluates on its
    # own copy of a dataset (run config data-dir)
    deployment = LocalDeployment(tmp_path / "flower", robot_node_configs(NUM_ROBOTS, robot_folders),
                                 tls=True, node_auth=True, startup_timeout=STARTUP_TIMEOUT)
    with deployment:
        assert deployment.certificates is not None
        # the SuperLink's port speaks TLS with a certificate for 127.0.0.1 signed by our CA
        context = ssl.create_default_context(cafile=str(deployment.certificates.ca_cert))
        with (socket.create_connection(("127.0.0.1", deployment.port), timeout=30) as raw,
              context.wrap_socket(raw, server_hostname="127.0.0.1") as tls):
            assert ("IP Address", "127.0.0.1") in tls.getpeercert()["subjectAltName"]
        # a SuperNode whose public key was never registered is refused
        stranger_key = make_node_keys(tmp_path / "stranger", ["stranger"])[0]
        stranger = deployment.processes.supernode(
            "stranger", deployment.address, free_port(), {"partition-id": 99, "num-partitions": 100},
            root_certificates=deployment.certificates.ca_cert, auth_private_key=stranger_key.private_key,
            wait=False)
        assert stranger.wait(timeout=STARTUP_TIMEOUT) != 0
        assert "Failed to activate SuperNode" in (deployment.processes.log_dir / "stranger.log").read_text()
        assert deployment.connected_robots() == NUM_ROBOTS
        started = [p for _, p in deployment.processes.processes]
        pids = deployment.pids()
        run_id, status = deployment.run(_config(tiny_synthetic, tmp_path / "out", "tls", **{"num-server-rounds": 1}),
                                        timeout=RUN_TIMEOUT)
    assert status == "finished:completed", f"run {run_id}: see {tmp_path / 'flower'}"
    results = json.loads((tmp_path / "out" / "tls" / "results.json").read_text())
    _check_results(results, rounds=1)
    # each robot trained on its own folder: 8 images, 1 held out, 7 for training (a share of the
    # server's 25 training images could not give every robot 7)
    assert [r["num-examples"] for r in sorted(results["ranking"], key=lambda r: r["partition-id"])] == [7] * NUM_ROBOTS
    _assert_all_stopped(deployment, started, pids)


@pytest.mark.slow
def test_deployment_survives_a_killed_low_level_robot(tiny_synthetic, tmp_path):
    out = tmp_path / "out"
    results_path = out / "fault" / "results.json"
    killed: dict[str, int] = {}

    def kill_after_round_one(deployment: LocalDeployment, stop: threading.Event) -> None:
        while not stop.is_set():
            try:
                results = json.loads(results_path.read_text())
            except (OSError, ValueError):
                results = {}
            if results.get("rounds"):
                low = sorted(r["partition-id"] for r in results["ranking"] if r["tier"] == "low")
                killed["robot"] = low[-1]
                deployment.kill_robot(low[-1])
                return
            time.sleep(0.2)

    deployment = LocalDeployment(tmp_path / "flower", robot_node_configs(NUM_ROBOTS),
                                 startup_timeout=STARTUP_TIMEOUT)
    stop = threading.Event()
    with deployment:
        started = [p for _, p in deployment.processes.processes]
        pids = deployment.pids()
        watcher = threading.Thread(target=kill_after_round_one, args=(deployment, stop), daemon=True)
        watcher.start()
        try:
            run_id, status = deployment.run(
                _config(tiny_synthetic, out, "fault", **{"num-server-rounds": 2, "phase-timeout": PHASE_TIMEOUT}),
                timeout=RUN_TIMEOUT)
        finally:
            stop.set()
            watcher.join(timeout=10)
        assert "robot" in killed, "round 1 never appeared in results.json"
        victim = dict(deployment.processes.processes)[f"supernode-{killed['robot']}"]
        assert victim.poll() is not None  # that SuperNode really died, before the run ended
    assert status == "finished:completed", f"run {run_id}: see {tmp_path / 'flower'}"
    results = json.loads(results_path.read_text())
    assert results["status"] == "completed"
    assert [r["round"] for r in results["rounds"]] == [1, 2]
    reason = results["rounds"][1]["failures"][str(killed["robot"])]
    # the SuperLink answers for a node that stopped sending heartbeats; else the phase timeout
    assert "Node Unavailable" in reason or reason == f"no reply within {PHASE_TIMEOUT:.0f}s"
    assert str(killed["robot"]) not in {k for g in results["rounds"][1]["groups"] for k in g["updates"]}
    _assert_all_stopped(deployment, started, pids)

"""Flower's simulation engine on an existing Ray cluster.

Fast: the address (``--ray-address``, ``RAY_ADDRESS``), Flower's rule for how many robots fit,
the refusals before anything starts. Slow: a two-node Ray cluster on loopback, started and
stopped here (by the processes carrying its marker, never ``ray stop``, which stops every Ray
process of the machine), runs ``mtf-grasp simulate`` with 7 robots; each node's own Ray logs show
robots trained there.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from datetime import datetime
from pathlib import Path

import pytest

from mtf_grasp_app.commands.processes import free_port, processes_of, stop_processes_of
from mtf_grasp_app.commands.ray_cluster import RayCluster, RayClusterError, RayNode, cluster_address
from mtf_grasp_app.commands.simulate import simulate


def test_the_address_is_the_flag_else_ray_address_else_none():
    env = {"RAY_ADDRESS": "10.0.0.5:6379"}
    assert cluster_address("10.0.0.9:6380", env) == "10.0.0.9:6380"
    assert cluster_address(None, env) == "10.0.0.5:6379"
    assert cluster_address(None, {}) is None
    assert cluster_address(None, {"RAY_ADDRESS": "local"}) is None
    assert cluster_address("", env) is None  # --ray-address '' : Flower's own local Ray despite RAY_ADDRESS


@pytest.mark.parametrize(("address", "message"), [
    ("auto", "would join any Ray instance"),
    ("ray://10.0.0.5:10001", "Ray Client addresses are not supported"),
    ("10.0.0.5", "is not HOST:PORT"),
    ("10.0.0.5:99999", "is not HOST:PORT"),
    (":6379", "is not HOST:PORT"),
])
def test_addresses_ray_would_misread_are_refused(address, message):
    with pytest.raises(RayClusterError, match=message):
        cluster_address(address, {})
    with pytest.raises(RayClusterError, match=f"RAY_ADDRESS={re.escape(address)}"):
        cluster_address(None, {"RAY_ADDRESS": address})


NODES = [
    {"NodeID": "a", "Resources": {"CPU": 2.0}},
    {"NodeID": "b", "Resources": {"CPU": 5.0, "GPU": 1.0}},
    {"NodeID": "c", "Resources": {}},  # a node that left: Flower skips it
    {"NodeID": "d", "Resources": {"CPU": 8.0, "GPU": 4.0}},
]


@pytest.mark.parametrize(("cpus", "gpus"), [(1, 0.0), (2, 0.0), (3, 0.0), (4, 0.0), (9, 0.0), (1, 0.5), (2, 1.0)])
def test_robot_slots_follow_flowers_own_pool_size(monkeypatch, cpus, gpus):
    from flwr.simulation.ray_transport import ray_actor

    monkeypatch.setattr(ray_actor.ray, "nodes", lambda: NODES)
    resources = {"num_cpus": cpus, "num_gpus": gpus}
    cluster = RayCluster("h:1", tuple(RayNode(n["NodeID"], "h", n["Resources"].get("CPU", 0.0),
                                              n["Resources"].get("GPU", 0.0)) for n in NODES))
    if cluster.robot_slots(cpus, gpus) == 0:  # Flower stops such a run; so does the check, before it starts
        with pytest.raises(ValueError, match="ActorPool is empty"):
            ray_actor.pool_size_from_resources(resources)
        with pytest.raises(RayClusterError, match="no node has room for one robot"):
            cluster.check_fits(cpus, gpus)
    else:
        assert cluster.robot_slots(cpus, gpus) == ray_actor.pool_size_from_resources(resources)


def test_a_cluster_without_room_for_one_robot_is_refused_naming_its_nodes():
    cluster = RayCluster("10.0.0.5:6379", (RayNode("a", "10.0.0.5", 1.0, 0.0), RayNode("b", "10.0.0.6", 1.0, 0.0)))
    assert cluster.check_fits(1) == 2
    assert cluster.describe(1) == "Ray cluster at 10.0.0.5:6379: 2 node(s), 2 CPU(s); 1 CPU(s) per robot: " \
                                  "2 robot(s) at once"
    with pytest.raises(RayClusterError, match=r"no node has room for one robot \(2 CPU\(s\) per robot; nodes: "
                                              r"1 CPU/0 GPU, 1 CPU/0 GPU\); lower --cpus-per-robot"):
        cluster.check_fits(2)
    with pytest.raises(RayClusterError, match="1 GPU per robot"):
        cluster.check_fits(1, 1.0)


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_an_unreachable_cluster_is_refused_before_any_flower_process(tmp_path):
    address = f"127.0.0.1:{_closed_port()}"
    started = time.monotonic()
    with pytest.raises(RayClusterError, match=f"no Ray cluster answers at {address}"):
        simulate({"output-dir": str(tmp_path), "run-name": "r"}, work_dir=tmp_path / "flower", ray_address=address)
    assert time.monotonic() - started < 30  # not Ray's own minutes of retrying
    assert not (tmp_path / "flower" / "superlink.log").exists()
    assert not (tmp_path / "r").exists()


def test_simulate_command_exits_2_with_the_reason(tmp_path, monkeypatch, capsys):
    from mtf_grasp_app.commands import main

    monkeypatch.setenv("RAY_ADDRESS", f"127.0.0.1:{_closed_port()}")
    assert main(["simulate", "--run-config", f'output-dir="{tmp_path}"', "--work-dir", str(tmp_path / "w")]) == 2
    assert "mtf-grasp simulate: no Ray cluster answers at 127.0.0.1:" in capsys.readouterr().err


def test_free_port_never_hands_out_a_port_twice():
    ports = [free_port() for _ in range(300)]
    assert len(set(ports)) == len(ports)


# ---------------------------------------------------------------------------------------------
# A real two-node Ray cluster on loopback

RAY = str(Path(sys.executable).with_name("ray"))
MTF_GRASP = str(Path(sys.executable).with_name("mtf-grasp"))
START_TIMEOUT = 180.0  # seconds for one `ray start` on a loaded 2-core machine


@contextlib.contextmanager
def loopback_ray_cluster(num_nodes: int = 2, cpus_per_node: int = 1) -> Iterator[tuple[str, list[Path]]]:
    """Start a head and ``num_nodes - 1`` worker nodes on 127.0.0.1; yield the address and each node's temp dir.

    Every node has a temp dir of its own (short: Ray's socket paths must fit 107 bytes), so its
    logs show what ran on it, and ``RAY_TMPDIR`` points there: no other ``ray.init()`` on this
    machine finds this cluster. Every Ray process started carries ``FLWR_HOME=<base>/cluster``
    in its environment (inherited from ``ray start``): the ``finally`` stops exactly those, even
    when a start failed half-way.
    """
    base = Path(tempfile.mkdtemp(prefix="mtfrc", dir="/tmp"))
    marker = base / "cluster"
    node_dirs = [base / f"n{i}" for i in range(num_nodes)]
    address = f"127.0.0.1:{free_port()}"
    try:
        for i, node_dir in enumerate(node_dirs):
            node_dir.mkdir()
            env = {**os.environ, "FLWR_HOME": str(marker), "RAY_TMPDIR": str(node_dir), "OMP_NUM_THREADS": "1"}
            env.pop("RAY_ADDRESS", None)
            common = ["--node-ip-address", "127.0.0.1", "--num-cpus", str(cpus_per_node), "--temp-dir", str(node_dir),
                      "--disable-usage-stats", "--object-store-memory", str(100 * 1024 * 1024),
                      "--dashboard-agent-listen-port", str(free_port())]
            if i == 0:
                command = [RAY, "start", "--head", "--port", address.rsplit(":", 1)[1], "--include-dashboard", "false",
                           "--ray-client-server-port", str(free_port()), *common]
            else:
                command = [RAY, "start", "--address", address, *common]
            with open(base / f"start-{i}.log", "w") as log_file:
                result = subprocess.run(command, env=env, stdout=log_file, stderr=subprocess.STDOUT,
                                        timeout=START_TIMEOUT, check=False)
            assert result.returncode == 0, (base / f"start-{i}.log").read_text()[-3000:]
        yield address, node_dirs
    finally:
        stop_processes_of(marker, timeout=10)  # some of Ray's processes sit out SIGTERM: then SIGKILL
        deadline = time.monotonic() + 30
        while (left := processes_of(marker)) and time.monotonic() < deadline:
            time.sleep(0.5)  # a SIGKILLed process takes a moment to go
        shutil.rmtree(base, ignore_errors=True)
        assert left == [], f"Ray processes of the test cluster left running: {left}"


def _robots_trained_on(node_dir: Path) -> set[int]:
    """Robots whose training a ClientApp actor of this node logged (Ray's worker logs of that node)."""
    robots: set[int] = set()
    for path in node_dir.glob("session_*/logs/worker-*.err"):
        text = path.read_text(errors="replace")
        if ":actor_name:ClientAppActor" in text:
            robots |= {int(r) for r in re.findall(r"Robot (\d+) train(?:\.top|\.group)? round", text)}
    return robots


def _live_actors(marker: Path) -> list[int]:
    found = []
    for pid in processes_of(marker):
        with contextlib.suppress(OSError):
            if b"ClientAppActor" in Path(f"/proc/{pid}/cmdline").read_bytes():
                found.append(pid)
    return found


@pytest.mark.slow
def test_simulation_on_a_two_node_loopback_cluster(tiny_synthetic, tmp_path):
    # node-timeout: the seven robots answer the ranking query two at a time, each actor starting cold;
    # on a loaded machine that took more than the default 120 s (a CI run beside two training jobs)
    run_config = (f'data-dir="{tiny_synthetic}" output-dir="{tmp_path}" run-name="ray" num-server-rounds=1 '
                  'top-epochs=1 low-epochs=1 local-epochs=1 image-size=32 evaluate-robots=false node-timeout=600.0')
    with loopback_ray_cluster(num_nodes=2, cpus_per_node=1) as (address, node_dirs):
        env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
        result = subprocess.run([MTF_GRASP, "simulate", "--ray-address", address,
                                 "--num-robots", "7", "--run-config", run_config, "--work-dir", str(tmp_path / "w")],
                                capture_output=True, text=True, env=env, timeout=900, check=False)
        output = result.stdout + result.stderr
        assert result.returncode == 0, output[-4000:]
        assert f"Ray cluster at {address}: 2 node(s), 2 CPU(s); 1 CPU(s) per robot: 2 robot(s) at once" in output
        results = json.loads((tmp_path / "ray" / "results.json").read_text())
        assert results["status"] == "completed" and [r["round"] for r in results["rounds"]] == [1]
        # both nodes trained robots: each node's own Ray logs name the robots its actor trained
        per_node = [_robots_trained_on(d) for d in node_dirs]
        assert all(per_node), f"robots trained per node: {per_node}"
        assert set().union(*per_node) == set(range(7))
        # the run's own processes are gone; its actors on the cluster ended with its Ray job
        assert processes_of(tmp_path / "w" / "flwr-home") == []
        marker = node_dirs[0].parent / "cluster"
        deadline = time.monotonic() + 60
        while _live_actors(marker) and time.monotonic() < deadline:
            time.sleep(1)
        assert _live_actors(marker) == []


@pytest.mark.slow
def test_experiments_run_two_cells_at_once_on_a_cluster(tiny_synthetic, tmp_path):
    profile = (f'data-dir="{tiny_synthetic}" num-server-rounds=1 top-epochs=1 low-epochs=1 local-epochs=1 '
               'image-size=32 evaluate-robots=false')
    with loopback_ray_cluster(num_nodes=1, cpus_per_node=2) as (address, _):
        env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
        result = subprocess.run([MTF_GRASP, "experiments", "--grid", "robots", "--out", str(tmp_path / "grid"),
                                 "--cells", "quantity-b0.5-*", "--parallel", "2", "--ray-address", address,
                                 "--num-robots", "4",  # one actor per cell: fewer robots keep the test short
                                 "--profile", "none", "--run-config", profile],
                                capture_output=True, text=True, env=env, timeout=900, check=False)
    output = result.stdout + result.stderr
    assert result.returncode == 0, output[-4000:]
    assert "2 of 2 cells completed" in output
    # each cell's robots reserved 2 CPUs, so the two cells' pools (1 actor each) fit the 2-CPU cluster together
    assert output.count(f"Ray cluster at {address}: 1 node(s), 2 CPU(s); 2 CPU(s) per robot: 1 robot(s) at once") == 3
    records = [json.loads(p.read_text()) for p in sorted((tmp_path / "grid").glob("*/cell.json"))]
    assert [(r["parallel"], r["cpus-per-robot"]) for r in records] == [(2, 2), (2, 2)]
    assert all(json.loads((tmp_path / "grid" / r["cell"] / "results.json").read_text())["status"] == "completed"
               for r in records)
    # the two cells ran at the same time: each started (finished-at - seconds) before the other finished
    ends = [datetime.strptime(r["finished-at"], "%Y-%m-%dT%H:%M:%S%z").timestamp() for r in records]
    starts = [end - r["seconds"] for end, r in zip(ends, records, strict=True)]
    assert starts[0] < ends[1] - 1 and starts[1] < ends[0] - 1, (starts, ends)

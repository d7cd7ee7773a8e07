"""Flower's simulation engine on an existing Ray cluster: the address, a reachability check, the cluster's size.

Flower 1.42's simulation engine (``flwr-simulation``, ``RayBackend.init_ray``) calls ``ray.init()``
without an address, and the federation config has no address key (its simulation settings are
the number of SuperNodes, the CPUs/GPUs per ClientApp, the backend and ``init-args`` num-cpus,
num-gpus, logging level, log-to-driver). Ray's ``ray.init()`` reads ``RAY_ADDRESS``: so a run
joins a cluster when ``RAY_ADDRESS`` reaches ``flwr-simulation`` (the SuperLink passes its
environment on to its SuperExec and from there to ``flwr-simulation``). Flower then sizes its
actor pool to the whole cluster: per node ``floor(node CPUs / CPUs per robot)`` actors (and no
more than its GPUs allow when robots need GPUs), summed over the nodes
(``flwr.simulation.ray_transport.ray_actor.pool_size_from_resources``); Ray places each actor on
a node with room for it.

:func:`cluster_address` picks the address (``--ray-address``, else ``RAY_ADDRESS``) and
:func:`probe` checks that a Ray driver can join it from this machine before Flower starts,
reporting the cluster's nodes, CPUs and GPUs (``python -m mtf_grasp_app.commands.ray_cluster
ADDRESS`` is that probe's child process).
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from mtf_grasp_app.errors import UserError

__all__ = ["RAY_ADDRESS_ENV", "RayCluster", "RayClusterError", "RayNode", "cluster_address", "probe"]

#: Ray's own variable naming the cluster that ``ray.init()`` joins.
RAY_ADDRESS_ENV = "RAY_ADDRESS"
#: Seconds to wait for the head's GCS port to accept a TCP connection.
CONNECT_TIMEOUT = 5.0
#: Seconds a probe (import ray, join, read the nodes) may take.
PROBE_TIMEOUT = 90.0


class RayClusterError(UserError, RuntimeError):
    """The Ray cluster cannot be used: a bad address, nobody answering, or too small for one robot."""


@dataclass(frozen=True)
class RayNode:
    """One live node of a Ray cluster and the resources it declared (``ray start --num-cpus``)."""

    node_id: str
    address: str
    cpus: float
    gpus: float

    def robot_slots(self, cpus_per_robot: int, gpus_per_robot: float = 0.0) -> int:
        """How many robots' actors fit on this node, by Flower's own rule."""
        slots = int(self.cpus / cpus_per_robot)
        if gpus_per_robot > 0:
            slots = min(slots, int(self.gpus / gpus_per_robot)) if self.gpus else 0
        return slots


@dataclass(frozen=True)
class RayCluster:
    """What a driver that joined the cluster at ``address`` saw."""

    address: str
    nodes: tuple[RayNode, ...]

    @property
    def cpus(self) -> float:
        """CPUs of all live nodes together."""
        return sum(n.cpus for n in self.nodes)

    @property
    def gpus(self) -> float:
        """GPUs of all live nodes together."""
        return sum(n.gpus for n in self.nodes)

    def robot_slots(self, cpus_per_robot: int, gpus_per_robot: float = 0.0) -> int:
        """Actors in Flower's pool (robots that train at once), summed node by node."""
        return sum(n.robot_slots(cpus_per_robot, gpus_per_robot) for n in self.nodes)

    def check_fits(self, cpus_per_robot: int, gpus_per_robot: float = 0.0,
                   remedy: str = "lower --cpus-per-robot or add bigger nodes") -> int:
        """The number of robot slots; :class:`RayClusterError` (ending in ``remedy``) when no node has room for one."""
        slots = self.robot_slots(cpus_per_robot, gpus_per_robot)
        if slots < 1:
            need = f"{cpus_per_robot} CPU(s)" + (f" and {gpus_per_robot:g} GPU" if gpus_per_robot else "")
            have = ", ".join(f"{n.cpus:g} CPU/{n.gpus:g} GPU" for n in self.nodes) or "no live node"
            raise RayClusterError(f"Ray cluster at {self.address}: no node has room for one robot ({need} per "
                                  f"robot; nodes: {have}); {remedy}")
        return slots

    def describe(self, cpus_per_robot: int, gpus_per_robot: float = 0.0) -> str:
        """One log line: the cluster, its size and how many robots train at once."""
        gpus = f", {self.gpus:g} GPU(s)" if self.gpus else ""
        per_robot = f"{cpus_per_robot} CPU(s)" + (f" + {gpus_per_robot:g} GPU" if gpus_per_robot else "")
        return (f"Ray cluster at {self.address}: {len(self.nodes)} node(s), {self.cpus:g} CPU(s){gpus}; "
                f"{per_robot} per robot: {self.robot_slots(cpus_per_robot, gpus_per_robot)} robot(s) at once")


def cluster_address(address: str | None, environ: Mapping[str, str] | None = None) -> str | None:
    """The Ray cluster a run joins: ``address``, else ``RAY_ADDRESS``; None for Flower's own local Ray.

    ``""`` and ``"local"`` mean no cluster (Ray's own meaning of ``local``).

    Raises
    ------
    RayClusterError
        ``auto`` (Ray would join whichever Ray instance it finds on this machine, another user's
        included), a Ray Client address (``ray://``, not what Flower's engine is run with here), or
        an address that is not ``HOST:PORT``.
    """
    environ = os.environ if environ is None else environ
    source = "--ray-address"
    if address is None:
        address, source = environ.get(RAY_ADDRESS_ENV), RAY_ADDRESS_ENV
    address = (address or "").strip()
    if address in ("", "local"):
        return None
    if address == "auto":
        raise RayClusterError(f"{source}=auto would join any Ray instance found on this machine; give the "
                              f"head node's HOST:PORT (the one `ray start --head` printed)")
    if address.startswith("ray://"):
        raise RayClusterError(f"{source}={address}: Ray Client addresses are not supported; run mtf-grasp on a "
                              f"node of the cluster and give the head's GCS address HOST:PORT")
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise RayClusterError(f"{source}={address} is not HOST:PORT (e.g. 10.0.0.5:6379)")
    return address


def probe(address: str, env: Mapping[str, str] | None = None, timeout: float = PROBE_TIMEOUT) -> RayCluster:
    """Join the cluster at ``address`` as a Ray driver would, read its live nodes, leave again.

    First a plain TCP connection to the head's port (Ray itself retries an unreachable GCS for
    minutes), then a child process (``env``: the one Flower's processes get) that calls
    ``ray.init(address=...)``: a driver must run on a node of the cluster, with the cluster's Ray
    and Python versions, and this finds out.

    Raises
    ------
    RayClusterError
        Nothing answers at the address within :data:`CONNECT_TIMEOUT`, or joining fails or takes
        longer than ``timeout``; the message carries Ray's own words.
    """
    host, _, port = address.rpartition(":")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=CONNECT_TIMEOUT):
            pass
    except OSError as error:
        raise RayClusterError(f"no Ray cluster answers at {address} ({error}); start one with `ray start --head` "
                              f"or fix --ray-address / {RAY_ADDRESS_ENV} (docs/ray-cluster.md)") from None
    child_env = {k: v for k, v in (os.environ if env is None else env).items() if k != RAY_ADDRESS_ENV}
    try:
        result = subprocess.run([sys.executable, "-m", __name__, address], capture_output=True, text=True,
                                env=child_env, timeout=timeout, check=False)
    except subprocess.TimeoutExpired:
        raise RayClusterError(f"joining the Ray cluster at {address} took over {timeout:.0f}s; is this machine a "
                              f"node of it (`ray start --address {address}`)?") from None
    lines = result.stdout.strip().splitlines()
    if result.returncode != 0 or not lines:
        said = (result.stderr or result.stdout).strip().splitlines()
        raise RayClusterError(f"could not join the Ray cluster at {address}: "
                              + ("\n".join(said[-8:]) or f"exit status {result.returncode}"))
    found = json.loads(lines[-1])
    nodes = tuple(RayNode(n["node-id"], n["address"], float(n["cpus"]), float(n["gpus"])) for n in found["nodes"])
    return RayCluster(address, nodes)


def _describe_live_nodes(address: str) -> dict[str, list[dict[str, object]]]:
    import ray  # here only: the commands never import Ray themselves

    ray.init(address=address, include_dashboard=False, logging_level="ERROR", log_to_driver=False)
    try:
        nodes = [{"node-id": n["NodeID"], "address": n["NodeManagerAddress"],
                  "cpus": n["Resources"].get("CPU", 0.0), "gpus": n["Resources"].get("GPU", 0.0)}
                 for n in ray.nodes() if n.get("Alive")]
    finally:
        ray.shutdown()
    return {"nodes": nodes}


def main(argv: Sequence[str] | None = None) -> int:
    """The probe's child: print the live nodes of the cluster at ``argv[0]`` as one JSON line."""
    (address,) = sys.argv[1:] if argv is None else argv
    print(json.dumps(_describe_live_nodes(address)))
    return 0


if __name__ == "__main__":
    sys.exit(main())

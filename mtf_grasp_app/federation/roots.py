"""Where the paths a run config names may point, on the server and on each robot.

Whoever submits a run with ``flwr run`` chooses its run config, but the files it names are opened by
the ServerApp and the ClientApps on machines the submitter does not own. Each of those paths must
resolve, ``..`` and symbolic links followed, under a root the machine's operator chose; otherwise the
run is refused with a :class:`~mtf_grasp_app.errors.ConfigError` naming the key, before the file is
looked at (so not even whether it exists travels back).

* The server (the ServerApp's pre-flight, :func:`check_server_paths`) reads ``resume-from``,
  ``initial-model``, ``output-dir`` and, with ``evaluation = "server"``, ``data-dir`` and
  ``categories``. Its roots: the environment variable :data:`SERVER_ROOT_ENV` where the ServerApp
  runs (one folder, or several joined by ``os.pathsep``), else the ServerApp's working folder.
* A robot (the ClientApp's handlers, :func:`check_robot_paths`) reads the run config's ``data-dir``
  and ``categories`` where its node config names no ``data-dir`` (or no ``categories``) of its own,
  and writes the delivered model under ``output-dir`` where its node config names no ``model-dir``.
  Its roots: the node config's own ``data-dir``, plus the node config's :data:`DATA_ROOT_KEY`, else
  the environment variable :data:`ROBOT_ROOT_ENV` where its SuperNode runs, else the ClientApp's
  working folder.

``mtf-grasp simulate`` and ``deploy-local`` run every process on the operator's own machine for the
operator's own runs, so they set both variables to the file system's root (unless already set): every
path the operator can read stays usable there. See docs/security.md.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

from mtf_grasp_app.errors import ConfigError
from mtf_grasp_app.settings import RunSettings

__all__ = ["DATA_ROOT_KEY", "ROBOT_ROOT_ENV", "SERVER_ROOT_ENV", "check_robot_paths", "check_server_paths",
           "check_under_roots", "robot_roots", "server_roots"]

#: Environment variable of the folders the ServerApp may read and write run-config paths under.
SERVER_ROOT_ENV = "MTF_GRASP_SERVER_ROOT"
#: Environment variable of the folders a robot may read run-config paths under (node config
#: :data:`DATA_ROOT_KEY` wins).
ROBOT_ROOT_ENV = "MTF_GRASP_ROBOT_ROOT"
#: Node-config key of the folders a robot may read run-config paths under.
DATA_ROOT_KEY = "data-root"


def _split_roots(value: str) -> list[Path]:
    return [Path(part).expanduser().resolve() for part in value.split(os.pathsep) if part.strip()]


def server_roots(environ: Mapping[str, str] | None = None) -> tuple[Path, ...]:
    """The server's roots: :data:`SERVER_ROOT_ENV`'s folders, else the working folder (resolved)."""
    value = (os.environ if environ is None else environ).get(SERVER_ROOT_ENV, "")
    return tuple(_split_roots(value)) or (Path.cwd().resolve(),)


def robot_roots(node_config: Mapping[str, object], environ: Mapping[str, str] | None = None) -> tuple[Path, ...]:
    """A robot's roots: its own ``data-dir``, and :data:`DATA_ROOT_KEY`, else :data:`ROBOT_ROOT_ENV`, else cwd."""
    env = os.environ if environ is None else environ
    chosen = str(node_config.get(DATA_ROOT_KEY, "") or env.get(ROBOT_ROOT_ENV, ""))
    roots = _split_roots(chosen) or [Path.cwd().resolve()]
    own = node_config.get("data-dir")
    if own:
        roots.append(Path(str(own)).expanduser().resolve())
    return tuple(roots)


def check_under_roots(key: str, value: str, roots: Sequence[Path], where: str) -> None:
    """Stop with a ConfigError naming ``key`` unless path ``value`` resolves under one of ``roots``.

    The path is resolved as the code that opens it would see it (``~`` expanded, relative to the
    working folder, every symbolic link and ``..`` followed), so a link or a ``..`` out of a root is
    caught. An empty value names no file and passes.

    Parameters
    ----------
    where : str
        Whose roots these are, for the message (e.g. ``"the server"``).
    """
    if not value:
        return
    resolved = Path(value).expanduser().resolve()
    if any(resolved.is_relative_to(root) for root in roots):
        return
    listed = ", ".join(str(root) for root in roots)
    raise ConfigError(key, f"{value} lies outside the folders {where} may use ({listed}); name a path under "
                           "one of them, or ask that machine's operator to add its folder (docs/security.md)")


def check_server_paths(settings: RunSettings, roots: Sequence[Path] | None = None) -> None:
    """Stop with a ConfigError naming the key of the first server-side path outside the server's roots.

    Called by the ServerApp before any file the run config names is opened or even looked for.
    """
    roots = server_roots() if roots is None else tuple(roots)
    where = f"the server ({SERVER_ROOT_ENV}, else its working folder)"
    keys = ["resume-from", "initial-model", "output-dir"]
    if settings.evaluation == "server":
        keys += ["data-dir", "categories"]
    for key in keys:
        check_under_roots(key, str(getattr(settings, key.replace("-", "_"))), roots, where)


def robot_run_config_paths(settings: RunSettings, node_config: Mapping[str, object]) -> dict[str, str]:
    """The run-config paths this robot would open: the keys its node config does not name itself.

    The rules of :func:`mtf_grasp_app.federation.robot.load_robot_data` (data) and
    :func:`mtf_grasp_app.federation.delivery.delivered_model_path` (the delivered model).
    """
    paths = {}
    if "data-dir" not in node_config:
        paths["data-dir"] = settings.data_dir
    if "categories" not in node_config:
        paths["categories"] = settings.categories
    if "model-dir" not in node_config:
        paths["output-dir"] = settings.output_dir
    return paths


def check_robot_paths(settings: RunSettings, node_config: Mapping[str, object],
                      keys: Sequence[str] = ("data-dir", "categories")) -> None:
    """Stop with a ConfigError naming the key of the first run-config path (of ``keys``) outside the robot's roots.

    Called by the ClientApp's handlers before the robot opens anything the run config names:
    ``data-dir`` and ``categories`` where it loads data, ``output-dir`` where it saves the final model.
    """
    roots = robot_roots(node_config)
    where = f"this robot (node config {DATA_ROOT_KEY} or data-dir, else {ROBOT_ROOT_ENV}, else its working folder)"
    for key, value in robot_run_config_paths(settings, node_config).items():
        if key in keys:
            check_under_roots(key, value, roots, where)

"""The final model on every robot: sent by the ServerApp after the last round, saved by each robot.

The paper: "After the set amount of rounds, the final model is sent to all the robots, which can
be used for inference." After the last round (and the final evaluation) the ServerApp sends one
:data:`FINAL_MODEL` message per robot of the run, carrying the final global model, the run's
folder name and a digest of the weights. Each robot writes the model in the project's one model
format (:func:`mtf_grasp_app.grasp.checkpoint.save_model`, the file ``mtf-grasp predict
--checkpoint`` reads) with the run config as this robot trained with it (its node config's
``data-dir``, ``dataset`` and ``categories`` where it names its own folder), reads it back, and
answers with its path and the digest of what it read. A robot counts as delivered only when that
digest is the server's.

Where a robot writes it (:func:`delivered_model_path`):

* node config ``model-dir`` set (deployment: each robot's own disk, e.g. ``/var/lib/mtf-grasp/models``
  or a container's ``/models`` volume): ``<model-dir>/<run-name>/model.pt``;
* otherwise ``<output-dir>/<run-name>/robots/<robot>/model.pt`` with the run config's ``output-dir``
  read on the robot, ``<robot>`` its partition id (else its node id). In a simulation and in
  ``mtf-grasp deploy-local`` the robots share the server's file system, so every robot's copy lands
  in the run's own folder.

``results.json``'s ``final`` records ``delivered`` (robot -> path on that robot) and
``delivery-failures`` (robot -> why not: its error, a wrong digest, or no reply within
``phase-timeout``). A failed delivery never fails the run: the server's ``model.pt`` is written
before it.

Message type and keys follow :mod:`strategies.protocol`'s conventions (a Flower category plus an
action, kebab-case keys); they live here while that module is being reworked.
"""

from __future__ import annotations

import hashlib
import logging
import time
from collections.abc import Mapping
from pathlib import Path

from flwr.app import ArrayRecord, ConfigRecord, Message, MetricRecord, RecordDict
from flwr.common import log

from mtf_grasp_app.federation.arrays import torch_state_dict
from mtf_grasp_app.grasp.checkpoint import MODEL_FILE, load_model, load_torch_file, save_model
from mtf_grasp_app.settings import RunSettings, load_settings, settings_from_model
from strategies.nodes import send_and_receive
from strategies.protocol import ARRAYS_KEY, CONFIG_KEY, METRICS_KEY, SERVER_ROUND
from strategies.ranking import natural_key
from strategies.replies import error_reason

__all__ = ["DELIVERY_KEY", "DIGEST", "FINAL_MODEL", "MODEL_DIR", "PATH", "RUN_NAME", "deliver_final_model",
           "delivered_model_path", "receive_final_model", "state_dict_digest"]

#: Message type of the delivery: Flower routes it to ``@app.evaluate("final")`` (no training).
FINAL_MODEL = "evaluate.final"
#: Config keys of the message: the run's folder name and the digest of the weights sent.
RUN_NAME = "run-name"
DIGEST = "digest"
#: Record key of the robot's answer (a ConfigRecord with ``path`` and ``digest``).
DELIVERY_KEY = "delivery"
PATH = "path"
#: Node-config key of the folder a robot keeps delivered models in.
MODEL_DIR = "model-dir"


def state_dict_digest(state_dict: Mapping[str, object]) -> str:
    """SHA-256 over a state dict's names, dtypes, shapes and bytes, in sorted name order.

    The same weights give the same digest whether they come from an ArrayRecord on the server or
    from the file a robot wrote, whatever order their keys are in.
    """
    digest = hashlib.sha256()
    for name in sorted(state_dict):
        tensor = state_dict[name].detach().cpu().contiguous()  # type: ignore[attr-defined]
        digest.update(f"{name}|{tensor.dtype}|{tuple(tensor.shape)}|".encode())
        digest.update(tensor.numpy().tobytes())
    return digest.hexdigest()


# ---------------------------------------------------------------------------- the server's side
def deliver_final_model(grid, keys: Mapping[int, str], arrays: ArrayRecord, run_name: str,
                        settings: RunSettings) -> dict[str, object]:
    """Send the final model to every robot in ``keys`` (node id -> robot key) and wait for them.

    Waits at most ``phase-timeout`` seconds. Never raises for a robot's failure: it is recorded.

    Returns
    -------
    dict
        ``delivered`` (robot -> path on that robot), ``delivery-failures`` (robot -> reason) and
        ``delivery-seconds``; keys in robot order.
    """
    started = time.monotonic()
    digest = state_dict_digest(torch_state_dict(arrays))
    config = ConfigRecord({RUN_NAME: run_name, DIGEST: digest, SERVER_ROUND: settings.num_server_rounds})
    messages = [Message(RecordDict({ARRAYS_KEY: arrays, CONFIG_KEY: config}), dst_node_id=node_id,
                        message_type=FINAL_MODEL) for node_id in keys]
    failures = {key: f"no reply within {settings.phase_timeout:.0f}s" for key in keys.values()}
    delivered: dict[str, str] = {}
    try:
        replies = send_and_receive(grid, messages, settings.phase_timeout)
    except Exception as err:  # the SuperLink went away, say: the run itself is done and recorded
        log(logging.WARNING, "Final model delivery failed: %s", err)
        replies = []
        failures = dict.fromkeys(keys.values(), f"not sent: {type(err).__name__}: {err}")
    for reply in replies:
        key = keys.get(reply.metadata.src_node_id)
        if key is None:
            continue
        reason, path = _read_receipt(reply, digest)
        if path is None:
            failures[key] = reason
        else:
            delivered[key] = path
            del failures[key]
    for key, reason in failures.items():
        log(logging.WARNING, "Final model not delivered to robot %s: %s", key, reason)
    log(logging.INFO, "Final model delivered to %d of %d robots", len(delivered), len(keys))
    return {
        "delivered": dict(sorted(delivered.items(), key=lambda kv: natural_key(kv[0]))),
        "delivery-failures": dict(sorted(failures.items(), key=lambda kv: natural_key(kv[0]))),
        "delivery-seconds": round(time.monotonic() - started, 3),
    }


def _read_receipt(reply: Message, digest: str) -> tuple[str, str | None]:
    """(why not, None) or ("", the path on the robot) from a robot's answer."""
    if reply.has_error():
        return f"error reply: {error_reason(reply)}", None
    receipt = reply.content.config_records.get(DELIVERY_KEY)
    if receipt is None or not isinstance(receipt.get(PATH), str) or not isinstance(receipt.get(DIGEST), str):
        return f"the reply lacks a '{DELIVERY_KEY}' record with '{PATH}' and '{DIGEST}'", None
    if receipt[DIGEST] != digest:
        return f"the model saved at {receipt[PATH]} is not the one sent (digest {str(receipt[DIGEST])[:12]}…)", None
    return "", str(receipt[PATH])


# ---------------------------------------------------------------------------- a robot's side
def _robot_key(node_config: Mapping[str, object], node_id: int) -> str:
    partition_id = node_config.get("partition-id")
    return str(int(partition_id)) if isinstance(partition_id, int) and partition_id >= 0 else str(node_id)


def delivered_model_path(settings: RunSettings, node_config: Mapping[str, object], node_id: int,
                         run_name: str) -> Path:
    """Where this robot keeps the final model of run ``run_name`` (see the module docstring).

    Raises
    ------
    ValueError
        ``run_name`` is not one plain folder name (it comes from the server).
    """
    if not run_name or run_name in (".", "..") or Path(run_name).name != run_name or "\\" in run_name:
        raise ValueError(f"the server sent run name {run_name!r}, not a plain folder name")
    if MODEL_DIR in node_config:
        return Path(str(node_config[MODEL_DIR])).expanduser() / run_name / MODEL_FILE
    return Path(settings.output_dir).expanduser() / run_name / "robots" / _robot_key(node_config, node_id) / MODEL_FILE


def _robot_settings(settings: RunSettings, node_config: Mapping[str, object]) -> RunSettings:
    """The run's settings with this robot's own data where its node config names a folder.

    The rule of :func:`mtf_grasp_app.federation.robot.load_robot_data`: a node config ``data-dir``
    brings its ``dataset`` and ``categories`` (else the run's). The model file records these, so its
    input crop is this robot's (None for Jacquard's whole images), since ``predict`` on this robot
    reads this robot's camera images, and ``evaluate`` rebuilds this robot's held-out split.
    """
    if "data-dir" not in node_config:
        return settings
    own = {key: str(node_config[key]) for key in ("data-dir", "dataset", "categories") if key in node_config}
    return load_settings({**settings.to_run_config(), **own}, check_paths=False)


def receive_final_model(message: Message, settings: RunSettings, node_config: Mapping[str, object],
                        node_id: int) -> RecordDict:
    """Save the delivered model on this robot, read it back, and return the receipt to reply with.

    Raises
    ------
    ValueError
        No model or run name in the message, or the file written cannot be rebuilt.
    OSError
        The folder cannot be written; the message names it.
    """
    if ARRAYS_KEY not in message.content:
        raise ValueError(f"{FINAL_MODEL} message without '{ARRAYS_KEY}'")
    config = message.content.config_records.get(CONFIG_KEY, ConfigRecord())
    run_name = str(config.get(RUN_NAME, ""))
    path = delivered_model_path(settings, node_config, node_id, run_name)
    state_dict = torch_state_dict(message.content[ARRAYS_KEY])
    trained = _robot_settings(settings, node_config)
    save_model(path, state_dict, trained.to_run_config(), input_crop_size=trained.data.input_crop_size,
               run=run_name, robot=_robot_key(node_config, node_id))
    _, meta = load_model(path)  # what `mtf-grasp predict --checkpoint` does first: it must rebuild the network
    if settings_from_model(meta) != trained:  # what `mtf-grasp evaluate` reads back
        raise ValueError(f"{path}: the run config read back is not the one written")
    saved = state_dict_digest(load_torch_file(path, "model file")["state_dict"])
    log(logging.INFO, "Final model saved to %s", path)
    return RecordDict({
        DELIVERY_KEY: ConfigRecord({PATH: str(path.resolve()), DIGEST: saved}),
        METRICS_KEY: MetricRecord({"bytes": path.stat().st_size}),
    })

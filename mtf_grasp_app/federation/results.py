"""Results of a run: ``results.json``, the final model and per-round checkpoints.

``output-dir/<run name>/`` holds

* ``results.json`` — rewritten (atomically) after every round, so an interrupted run keeps every
  finished round: ``config`` (the fused run config), ``initial-model`` (``path`` and ``sha256`` of the
  model file the run started from, run config ``initial-model``; None from scratch), ``status``, ``ranking``,
  ``initial`` (the starting model's evaluation),
  ``rounds`` (``round``, ``accuracy``, ``loss``, ``seconds``, ``bytes`` {``logical``,
  ``physical``}, ``updates``, ``failures``, ``groups``, ``timeline``: one row per training job with
  ``partition-id``, ``phase``, ``worker``, ``start``, ``end``, ``seconds``), ``final`` (``accuracy``, ``loss``,
  ``test-images`` where the server evaluates, ``per-robot-accuracy``), ``model-bytes`` (|θ|) and ``model-parameters``;
* ``checkpoint.pt`` — the global model after the last finished round with the strategy's state
  (ranking) and the results so far; ``resume-from`` continues from it. It holds only tensors and
  plain values (the results as a JSON string), so it loads with ``weights_only=True``;
* ``model.pt`` — the final global model in the one model-file format of
  :mod:`mtf_grasp_app.grasp.checkpoint` (with the run config whole), loadable by ``mtf-grasp predict``.

No other state is needed to resume: every random draw of training derives from
(``seed``, round, robot, phase) (see :func:`mtf_grasp_app.federation.robot.derive_seed`).

The run folder is trusted only as far as it is checked: :func:`claim_run_folder` locks it for
one ServerApp at a time (``.lock``), refuses to write a new run over an earlier run's results,
and refuses a resume whose run config differs from the checkpoint's in a key that changes
training (:data:`RESUMABLE_KEYS` lists the keys that may change). :func:`mark_unfinished` lets
the command that started a run record it ``interrupted`` or ``failed`` when the ServerApp died
before it could say so itself.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import logging
import os
import socket
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

from flwr.app import ArrayRecord
from flwr.common import log

from mtf_grasp_app.federation.arrays import torch_state_dict
from mtf_grasp_app.federation.initial_model import model_file_fields
from mtf_grasp_app.federation.processes import pid_alive
from mtf_grasp_app.grasp.checkpoint import MODEL_FILE, atomic_write, load_torch_file, save_model, save_torch_file
from mtf_grasp_app.settings import ConfigError, RunSettings, recorded_settings

__all__ = ["LOCK_FILE", "RESUMABLE_KEYS", "RunFolderBusy", "RunFolderLock", "RunRecorder", "check_resume_config",
           "claim_run_folder", "clear_stale_lock", "load_checkpoint", "mark_unfinished", "run_directory"]

#: Layout of checkpoint.pt: 2 keeps the results as a JSON string (1 pickled them as a dict).
CHECKPOINT_VERSION = 2
#: Versions :func:`load_checkpoint` reads; version 1 files load when their results are plain values.
_READABLE_VERSIONS = (1, 2)
CHECKPOINT_FILE = "checkpoint.pt"
RESULTS_FILE = "results.json"
#: The lock file of a run folder in use: it holds the owner's pid and host.
LOCK_FILE = ".lock"
#: Files whose presence means a run folder holds an earlier run's results.
_RESULT_FILES = (RESULTS_FILE, CHECKPOINT_FILE, MODEL_FILE)

#: Run-config keys a resumed run may change. They say where results go, how long to wait, how
#: many rounds to run (the count may grow), which fault drill to play, whether the robots' own
#: models are evaluated at the end and on which device the server computes (a resume on another
#: machine): none changes what a finished round trained. Every other
#: key (model, image-size, strategy, seed, partitioning, beta, alpha, num-top, the lambdas,
#: epochs, lr, optimizer, dataset, data-dir, split, evaluation, ... and any key added later)
#: must equal the checkpoint's, else one results.json would mix two configurations.
RESUMABLE_KEYS = frozenset({
    "num-server-rounds", "node-timeout", "phase-timeout", "output-dir", "run-name", "resume-from",
    "min-robots", "min-updates", "evaluate-robots", "inject-fault", "device",
})


def run_directory(settings: RunSettings) -> Path:
    """The run folder: ``resume-from``'s folder when resuming, else ``output-dir/<run-name>``.

    The default name tells strategy, partitioning and seed.
    """
    if settings.resume_from:
        resume_path = Path(settings.resume_from).expanduser()
        return resume_path if resume_path.is_dir() else resume_path.parent
    name = settings.run_name or (
        f"{settings.strategy}-{settings.dataset}-{settings.partitioning}"
        f"{_skew(settings)}-seed{settings.seed}-{time.strftime('%Y%m%d-%H%M%S')}"
    )
    return Path(settings.output_dir).expanduser() / name


def _skew(settings: RunSettings) -> str:
    if settings.partitioning == "quantity":
        return f"-beta{settings.beta:g}"
    if settings.partitioning == "class":
        return f"-alpha{settings.alpha:g}"
    return ""


class RunRecorder:
    """Collects a run's figures and writes them as they come."""

    def __init__(self, run_dir: Path, settings: RunSettings, model_bytes: int, model_parameters: int,
                 initial_model: Mapping[str, str] | None = None) -> None:
        self.run_dir = run_dir
        self.settings = settings
        self.data: dict[str, Any] = {
            "config": settings.to_run_config(),
            "initial-model": None if initial_model is None else dict(initial_model),
            "status": "running",
            "ranking": [],
            "initial": None,
            "rounds": [],
            "final": None,
            "model-bytes": model_bytes,
            "model-parameters": model_parameters,
        }

    @property
    def results_path(self) -> Path:
        """``results.json``."""
        return self.run_dir / RESULTS_FILE

    def restore(self, previous: dict[str, Any]) -> None:
        """Carry over the finished rounds of an interrupted run."""
        for key in ("initial-model", "ranking", "initial", "rounds"):
            self.data[key] = previous.get(key, self.data[key])
        self.data["resumed-after-round"] = previous["rounds"][-1]["round"] if previous.get("rounds") else 0

    def set_ranking(self, rows: list[dict[str, Any]]) -> None:
        """Record the robots' scores, tiers and groups."""
        self.data["ranking"] = rows
        self.save()

    def add_round(self, entry: dict[str, Any]) -> None:
        """Record one finished round and write ``results.json``."""
        self.data["rounds"].append(entry)
        self.save()

    def finish(self, final: dict[str, Any], status: str = "completed") -> None:
        """Record the final evaluation and the run's status."""
        self.data["final"] = final
        self.data["status"] = status
        self.save()

    def save(self) -> None:
        """Write ``results.json`` atomically."""
        text = json.dumps(self.data, indent=2, sort_keys=False)
        atomic_write(self.results_path, lambda tmp: Path(tmp).write_text(text + "\n"))

    def save_checkpoint(self, server_round: int, arrays: ArrayRecord) -> Path:
        """Write ``checkpoint.pt``: the global model after ``server_round`` and the results so far."""
        payload = {
            "version": CHECKPOINT_VERSION,
            "round": int(server_round),
            "state_dict": torch_state_dict(arrays),
            # a JSON string, not the dict: a weights-only load accepts it whatever values it holds
            "results": json.dumps(self.data),
        }
        return save_torch_file(self.run_dir / CHECKPOINT_FILE, payload)

    def save_model(self, arrays: ArrayRecord) -> Path:
        """Write the final global model with the run config, loadable by ``mtf-grasp predict``."""
        return save_model(self.run_dir / MODEL_FILE, torch_state_dict(arrays), self.settings.to_run_config(),
                          input_crop_size=self.settings.data.input_crop_size,
                          **model_file_fields(self.data.get("initial-model")))


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read a checkpoint written by :meth:`RunRecorder.save_checkpoint` (a file or its run folder).

    Returns
    -------
    dict
        ``version``, ``round``, ``state_dict`` and ``results`` (the results dict).

    Raises
    ------
    FileNotFoundError
        No checkpoint there.
    ValueError
        A corrupt file, one holding anything but tensors and plain values, or one of another
        layout; the message names the file.
    """
    path = Path(path).expanduser()
    if path.is_dir():
        path = path / CHECKPOINT_FILE
    payload = load_torch_file(path, "checkpoint")
    if not isinstance(payload, dict) or payload.get("version") not in _READABLE_VERSIONS:
        raise ValueError(f"resume-from: {path} is not a checkpoint of this version of mtf-grasp")
    results = payload.get("results")
    if isinstance(results, str):
        try:
            results = json.loads(results)
        except json.JSONDecodeError as error:
            raise ValueError(f"resume-from: {path}: its results are not valid JSON ({error})") from error
    if not isinstance(results, dict) or "state_dict" not in payload or "round" not in payload:
        raise ValueError(f"resume-from: {path} is not a checkpoint of this version of mtf-grasp")
    return {**payload, "results": results}


def check_resume_config(checkpoint: Mapping[str, Any], settings: RunSettings) -> None:
    """Refuse a resume that would change what the checkpoint's finished rounds trained.

    Parameters
    ----------
    checkpoint : mapping
        What :func:`load_checkpoint` returned; its results carry the run config it was made with.
    settings : RunSettings
        The resumed run's settings.

    Raises
    ------
    ConfigError
        On ``resume-from``, naming every key outside :data:`RESUMABLE_KEYS` whose value differs
        (stored and new value), or a ``num-server-rounds`` below the checkpoint's round.
    """
    source = settings.resume_from
    stored = checkpoint["results"].get("config")
    if not isinstance(stored, dict):
        log(logging.WARNING, "resume-from %s: the checkpoint records no run config; it cannot be checked "
            "against this run's", source)
        return
    # a key the stored config lacks had its value of then (recorded_settings); the built-in set's labels matter
    # only where the run reads the built-in set
    try:
        trained = recorded_settings(stored).to_run_config()
    except ConfigError as error:
        raise ConfigError("resume-from", f"{source}: its recorded {error}") from None
    current = settings.to_run_config()
    if settings.data.builtin_version is None:
        del current["synthetic-version"]
    differing = [
        f"{key} (checkpoint {trained[key]!r}, now {value!r})"
        for key, value in current.items()
        if key not in RESUMABLE_KEYS and trained[key] != value
    ]
    if differing:
        raise ConfigError("resume-from", f"{source} was trained with another configuration: "
                                         f"{'; '.join(differing)}; resume with the checkpoint's values, or start "
                                         "a new run (another run-name, no resume-from)")
    finished = int(checkpoint["round"])
    if settings.num_server_rounds < finished:
        raise ConfigError("resume-from", f"{source} holds round {finished}, more than num-server-rounds = "
                                         f"{settings.num_server_rounds}; resume with num-server-rounds >= {finished}")


class RunFolderBusy(RuntimeError):
    """Another live process holds the run folder's lock."""


def _lock_owner(text: str) -> tuple[int | None, str]:
    """``(pid, host)`` from a lock file's ``"<pid> <host>"`` line (None when unreadable)."""
    parts = text.split()
    pid = int(parts[0]) if parts and parts[0].isdigit() else None
    return pid, parts[1] if len(parts) > 1 else ""


class RunFolderLock:
    """An exclusive lock on a run folder: ``<run folder>/.lock``, held with ``fcntl.flock``.

    The kernel drops an flock when its holder dies, so a crashed run never blocks the folder;
    the lock file it leaves (its pid inside) only makes the next owner warn that it takes it
    over. The lock file is removed on release.

    Raises
    ------
    RunFolderBusy
        From :meth:`acquire`, when a live process holds the lock; the message names the folder,
        the lock file and the owner.
    """

    def __init__(self, run_dir: Path) -> None:
        self.run_dir = Path(run_dir)
        self.path = self.run_dir / LOCK_FILE
        self._fd: int | None = None

    def acquire(self) -> RunFolderLock:
        """Take the lock (creating the folder), or raise :class:`RunFolderBusy`."""
        self.run_dir.mkdir(parents=True, exist_ok=True)
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as error:
                os.close(fd)
                if error.errno not in (errno.EAGAIN, errno.EACCES):
                    raise
                pid, host = _lock_owner(self._read())
                owner = f"process {pid}" + (f" on {host}" if host else "") if pid else "another process"
                raise RunFolderBusy(
                    f"run folder {self.run_dir} is in use by {owner} (lock file {self.path}); wait for that "
                    "run to end, or choose another run-name"
                ) from None
            # the previous owner may have removed the file between our open and our flock:
            # then we hold a lock on a file nobody else will open; start again
            try:
                same_file = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same_file = False
            if same_file:
                break
            os.close(fd)
        previous = os.read(fd, 256).decode(errors="replace")
        pid, host = _lock_owner(previous)
        if pid is not None and pid != os.getpid():
            state = "no longer running" if not pid_alive(pid) else "not holding it"
            log(logging.WARNING, "Run folder %s: stale lock of process %d%s (%s) taken over", self.run_dir, pid,
                f" on {host}" if host else "", state)
        os.lseek(fd, 0, os.SEEK_SET)
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()} {socket.gethostname()}\n".encode())
        os.fsync(fd)
        self._fd = fd
        return self

    def _read(self) -> str:
        try:
            return self.path.read_text(errors="replace")
        except OSError:
            return ""

    def release(self) -> None:
        """Remove the lock file and drop the lock (nothing when not held)."""
        if self._fd is None:
            return
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path)
        os.close(self._fd)  # closing drops the flock
        self._fd = None

    def __enter__(self) -> RunFolderLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


def clear_stale_lock(run_dir: Path) -> bool:
    """Remove a run folder's lock file that no live process holds; True when one was removed."""
    lock = RunFolderLock(run_dir)
    if not lock.path.is_file():
        return False
    try:
        fd = os.open(lock.path, os.O_RDWR)
    except FileNotFoundError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        return False  # held by a live process
    with contextlib.suppress(FileNotFoundError):
        os.unlink(lock.path)
    os.close(fd)
    return True


def _refuse_overwrite(run_dir: Path) -> None:
    """A new run never writes over an earlier run's results."""
    found = [name for name in _RESULT_FILES if (run_dir / name).exists()]
    if found:
        raise ConfigError("run-name", f"run folder {run_dir} already holds an earlier run ({', '.join(found)}); "
                                      f"continue it with resume-from = \"{run_dir}\", or choose another run-name "
                                      "(or output-dir)")


@contextlib.contextmanager
def claim_run_folder(settings: RunSettings, checkpoint: Mapping[str, Any] | None) -> Iterator[Path]:
    """The run folder, checked and locked for this ServerApp for the ``with`` block.

    A resume is checked against its checkpoint (:func:`check_resume_config`); a new run may not
    use a folder that holds an earlier run's results. Nothing is written into the folder unless
    every check passes.

    Raises
    ------
    ConfigError
        A resume that changes training, or a new run over an existing one.
    RunFolderBusy
        Another live run holds the folder.
    """
    if checkpoint is not None:
        check_resume_config(checkpoint, settings)
    run_dir = run_directory(settings)
    with RunFolderLock(run_dir):
        if checkpoint is None:
            _refuse_overwrite(run_dir)
        yield run_dir


def mark_unfinished(run_dir: Path, status: str, reason: str) -> bool:
    """Record ``status`` (``interrupted`` or ``failed``) in a run left ``running``; drop its stale lock.

    A run's results.json still says ``running`` when its ServerApp died without a word.

    Returns
    -------
    bool
        True when results.json was changed (never when a live process still holds the folder).
    """
    results_path = Path(run_dir) / RESULTS_FILE
    if (Path(run_dir) / LOCK_FILE).exists() and not clear_stale_lock(Path(run_dir)):
        return False  # a live ServerApp still owns the folder and will record its own end
    try:
        data = json.loads(results_path.read_text())
    except (OSError, json.JSONDecodeError):
        return False
    if not isinstance(data, dict) or data.get("status") != "running":
        return False
    data["status"] = status
    data["final"] = data.get("final") or {"error": reason}
    text = json.dumps(data, indent=2, sort_keys=False)
    atomic_write(results_path, lambda tmp: Path(tmp).write_text(text + "\n"))
    return True

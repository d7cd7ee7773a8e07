"""A run's folder and its end: fixed before Flower starts, recorded when the ServerApp could not, an exit status.

The ServerApp runs in another process (and folder) and names its run folder itself, so a command
fixes ``output-dir`` as an absolute path and the default ``run-name`` before it starts Flower
(:func:`fix_run_folder`), and checks there what the ServerApp would refuse, so that a mistake stops
in a second, not after Flower started. When the ServerApp dies without recording its end,
results.json is marked ``interrupted`` (a signal) or ``failed`` (:func:`recording_the_end`);
:func:`run_and_report` turns the outcome into the command's exit status.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path

from flwr.common import log

from mtf_grasp_app.commands.flwr_cli import FlowerRunError
from mtf_grasp_app.commands.processes import Interrupted, cleaning_up
from mtf_grasp_app.federation.initial_model import load_initial_model
from mtf_grasp_app.federation.results import mark_unfinished, run_directory
from mtf_grasp_app.settings import load_settings

__all__ = ["fix_run_folder", "recording_the_end", "run_and_report"]


def fix_run_folder(run_config: Mapping[str, object], num_robots: int | None = None) -> tuple[dict[str, object], Path]:
    """The run config with an absolute ``output-dir`` and an explicit ``run-name``, and the run folder.

    The ServerApp runs in another process (and folder), and a generated name holds the time it
    is made: fixing both here lets the command find the run folder afterwards (to record an
    interruption). The values are checked here too, as the ServerApp checks them on this machine,
    so a bad one stops before Flower starts instead of inside Flower half a minute later: every
    value, the files the server reads (``data-dir``, ``categories``, ``resume-from``, ``initial-model``), whether a new
    run may train with them, and with ``num_robots`` whether ``num-top`` fits the fleet.

    Raises
    ------
    ConfigError
        A run-config key or value that the ServerApp would refuse.
    """
    values = dict(run_config)
    values["output-dir"] = str(Path(str(values.get("output-dir", "outputs"))).expanduser().resolve())
    settings = load_settings(values)
    settings.check_trainable()
    if settings.initial_model and not settings.resume_from:
        load_initial_model(settings)  # a wrong network, size or file is refused before Flower starts
    if num_robots is not None:
        settings.check_num_robots(num_robots)
    if not settings.resume_from and not settings.run_name:
        values["run-name"] = run_directory(settings).name
    return values, run_directory(load_settings(values, check_paths=False))


@contextlib.contextmanager
def recording_the_end(run_dir: Path) -> Iterator[dict[str, str]]:
    """Mark the run ``interrupted`` or ``failed`` in results.json unless it ends well.

    That is when the ``with`` block ends by a signal or an error, or with a Flower status other
    than ``finished:completed`` (set ``outcome["status"]``), and the ServerApp did not record
    its end itself.
    """
    outcome: dict[str, str] = {}
    try:
        yield outcome
    except Interrupted as interrupted:
        with cleaning_up():
            if mark_unfinished(run_dir, "interrupted", f"interrupted: the command was {interrupted}"):
                log(logging.WARNING, "Marked %s interrupted", run_dir / "results.json")
        raise
    except BaseException as error:
        with cleaning_up():
            mark_unfinished(run_dir, "failed", f"{type(error).__name__}: {error}")
        raise
    status = outcome.get("status", "")
    if status != "finished:completed":
        mark_unfinished(run_dir, "failed", f"the run ended with Flower status {status or 'unknown'}")


def run_and_report(start: Callable[[], tuple[str, Path]]) -> int:
    """Run ``start`` (a simulation or a deployment) and turn its outcome into the command's exit status.

    0 when the run finished completed; 1 for another final status or a :class:`FlowerRunError`;
    128 + the signal number when a signal stopped it (every process it started is stopped and
    results.json says interrupted). A run config or a Ray cluster refused before Flower started
    is a user error, which ``mtf-grasp`` reports as one line with exit status 2.
    """
    try:
        status, work_dir = start()
    except Interrupted as interrupted:
        print(f"run {interrupted}: every process it started is stopped")
        return 128 + interrupted.signum
    except FlowerRunError as error:
        print(f"run failed: {error}")
        return 1
    print(f"run status: {status} (Flower logs: {work_dir})")
    return 0 if status == "finished:completed" else 1

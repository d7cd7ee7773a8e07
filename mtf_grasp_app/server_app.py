"""The ServerApp: settings, pre-flight checks, the chosen strategy, and a record of everything.

Strategies (run config ``strategy``): ``mtf-avg`` / ``mtf-nova`` (:class:`strategies.MTFGrasp`
with FedAvg / FedNova at both tiers), ``fedavg`` (Flower's own FedAvg) and ``fednova``
(:class:`strategies.FedNova`). All four use the same ClientApp. The runners and the pre-flight
checks live in :mod:`mtf_grasp_app.federation.run`.

The global model starts from ``resume-from``'s checkpoint, else from ``initial-model``'s model file
(:mod:`mtf_grasp_app.federation.initial_model`), else from fresh weights seeded by ``seed``.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from flwr.app import ArrayRecord, Context
from flwr.common import log
from flwr.serverapp import Grid, ServerApp

from mtf_grasp_app.federation.delivery import deliver_final_model
from mtf_grasp_app.federation.initial_model import InitialModel, load_initial_model
from mtf_grasp_app.federation.logs import use_flower_console
from mtf_grasp_app.federation.results import RunRecorder, claim_run_folder, load_checkpoint
from mtf_grasp_app.federation.robot import new_model
from mtf_grasp_app.federation.roots import check_server_paths
from mtf_grasp_app.federation.run import ServerRun, final_evaluation, preflight, run_mtf, run_vanilla
from mtf_grasp_app.grasp.models import count_parameters
from mtf_grasp_app.settings import RunSettings, load_settings
from strategies.metering import MeteredGrid

use_flower_console()
app = ServerApp()


@app.main()
def main(grid: Grid, context: Context) -> None:
    """Run one federated experiment as the run config describes."""
    settings = preflight_settings(context.run_config)
    checkpoint = load_checkpoint(settings.resume_from) if settings.resume_from else None
    # a resume continues from its checkpoint; its results keep the record of where the run first started
    initial = load_initial_model(settings) if checkpoint is None else None
    # checked (resume config, no overwrite) and locked before anything is written into it
    with claim_run_folder(settings, checkpoint) as run_dir:
        _run(grid, settings, checkpoint, initial, run_dir)


def preflight_settings(run_config: Mapping[str, object]) -> RunSettings:
    """The run's settings, every path the server would open checked against the server's roots first.

    The roots come first, so a path outside them is refused before anything looks for its file, and
    not even whether it exists travels back to the submitter (:mod:`mtf_grasp_app.federation.roots`).

    Raises
    ------
    ConfigError
        Naming the key: an invalid value, a path outside the server's roots, a missing file.
    """
    check_server_paths(load_settings(run_config, check_paths=False))
    return load_settings(run_config)


def _initial_arrays(settings: RunSettings, checkpoint: dict[str, Any] | None,
                   initial: InitialModel | None) -> tuple[ArrayRecord, int]:
    """The global model the run starts from, and its parameter count."""
    model = new_model(settings)
    if checkpoint is not None:
        model.load_state_dict(checkpoint["state_dict"])
    elif initial is not None:
        model.load_state_dict(initial.state_dict)
    return ArrayRecord(model.state_dict()), count_parameters(model)


def _run(grid: Grid, settings: RunSettings, checkpoint: dict[str, Any] | None, initial: InitialModel | None,
         run_dir: Path) -> None:
    """The run itself, in a run folder this process holds."""
    arrays, parameters = _initial_arrays(settings, checkpoint, initial)
    recorder = RunRecorder(run_dir, settings, arrays.count_bytes(), parameters,
                           None if initial is None else initial.record())
    first_round = 1
    if checkpoint is not None:
        recorder.restore(checkpoint["results"])
        first_round = int(checkpoint["round"]) + 1
        log(logging.INFO, "Resuming %s after round %d", run_dir, first_round - 1)
    log(logging.INFO, "Run folder: %s (strategy %s, %s, %s partitioning)", run_dir, settings.strategy,
        settings.model, settings.partitioning)
    if initial is not None:
        log(logging.INFO, "Starting from %s (sha256 %s)", initial.path, initial.sha256[:12])

    metered = MeteredGrid(grid)
    try:
        test_set, reports = preflight(settings, metered)
        run = ServerRun(settings, metered, recorder, test_set)
        if settings.is_mtf:
            final_arrays = run_mtf(run, arrays, reports, first_round, checkpoint)
        else:
            final_arrays = run_vanilla(run, arrays, reports, first_round)
        recorder.save_model(final_arrays)
        final = final_evaluation(run, final_arrays)
        final.update(deliver_final_model(run.grid, run.keys, final_arrays, run_dir.name, settings))
    except Exception as err:
        recorder.finish({"error": f"{type(err).__name__}: {err}"}, status="failed")
        log(logging.ERROR, "Run failed: %s (finished rounds are kept in %s)", err, recorder.results_path)
        raise
    except (KeyboardInterrupt, SystemExit) as err:  # SIGINT, or Flower's SIGTERM handler's sys.exit
        recorder.finish({"error": f"interrupted ({type(err).__name__})"}, status="interrupted")
        log(logging.WARNING, "Run interrupted (finished rounds are kept in %s)", recorder.results_path)
        raise
    recorder.finish(final)
    log(logging.INFO, "Final accuracy %.4f; results in %s", final["accuracy"], recorder.results_path)

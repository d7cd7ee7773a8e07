"""The ServerApp: settings, pre-flight checks, the chosen strategy, and a record of everything.

Strategies (run config ``strategy``): ``mtf-avg`` / ``mtf-nova`` (:class:`strategies.MTFGrasp`
with FedAvg / FedNova at both tiers), ``fedavg`` (Flower's own FedAvg) and ``fednova``
(:class:`strategies.FedNova`). All four use the same ClientApp. The runners and the pre-flight
checks live in :mod:`mtf_grasp_app.federation.run`.
"""

from __future__ import annotations

import logging
from pathlib import Path

from flwr.app import ArrayRecord, Context
from flwr.common import log
from flwr.serverapp import Grid, ServerApp

from mtf_grasp_app.federation.delivery import deliver_final_model
from mtf_grasp_app.federation.logs import use_flower_console
from mtf_grasp_app.federation.results import RunRecorder, load_checkpoint, run_directory
from mtf_grasp_app.federation.robot import new_model
from mtf_grasp_app.federation.run import ServerRun, final_evaluation, preflight, run_mtf, run_vanilla
from mtf_grasp_app.grasp.models import count_parameters
from mtf_grasp_app.settings import load_settings
from strategies.metering import MeteredGrid

use_flower_console()
app = ServerApp()


@app.main()
def main(grid: Grid, context: Context) -> None:
    """Run one federated experiment as the run config describes."""
    settings = load_settings(context.run_config)
    checkpoint = load_checkpoint(settings.resume_from) if settings.resume_from else None
    if checkpoint is not None:
        resume_path = Path(settings.resume_from).expanduser()
        run_dir = resume_path if resume_path.is_dir() else resume_path.parent
    else:
        run_dir = run_directory(settings)
    model = new_model(settings)
    if checkpoint is not None:
        model.load_state_dict(checkpoint["state_dict"])
    arrays = ArrayRecord(model.state_dict())
    recorder = RunRecorder(run_dir, settings, arrays.count_bytes(), count_parameters(model))
    first_round = 1
    if checkpoint is not None:
        recorder.restore(checkpoint["results"])
        first_round = int(checkpoint["round"]) + 1
        log(logging.INFO, "Resuming %s after round %d", run_dir, first_round - 1)
    log(logging.INFO, "Run folder: %s (strategy %s, %s, %s partitioning)", run_dir, settings.strategy,
        settings.model, settings.partitioning)

    metered = MeteredGrid(grid)
    try:
        test_set, reports = preflight(settings, metered)
        run = ServerRun(settings, metered, recorder, test_set)
        if settings.is_mtf:
            final_arrays = run_mtf(run, arrays, reports, first_round, checkpoint)
        else:
            final_arrays = run_vanilla(run, arrays, reports, first_round)
    except Exception as err:
        recorder.finish({"error": f"{type(err).__name__}: {err}"}, status="failed")
        log(logging.ERROR, "Run failed: %s (finished rounds are kept in %s)", err, recorder.results_path)
        raise
    recorder.save_model(final_arrays)
    final = final_evaluation(run, final_arrays)
    final.update(deliver_final_model(run.grid, run.keys, final_arrays, run_dir.name, settings))
    recorder.finish(final)
    log(logging.INFO, "Final accuracy %.4f; results in %s", final["accuracy"], recorder.results_path)

"""The watchdog that stops a run's processes when the command that started them dies without a word.

A command killed with SIGKILL (``kill -9``, the OOM killer, a CI time-out that kills) runs no
cleanup, and Flower's processes outlive it: the SuperLink runs in a session of its own, its
SuperExec in another, and ``flwr-simulation`` starts Ray's GCS, raylet and workers itself, so no
signal to the command's process group or parent-death signal of its children reaches them all.
What they all share is the command's ``FLWR_HOME`` in their environment.

:class:`~mtf_grasp_app.commands.processes.FlowerProcesses` starts this watchdog, in a session of
its own and without ``FLWR_HOME``, before it starts any Flower process, and keeps the write end
of a pipe to the watchdog's stdin. It reads one line at a time:

``run-dir PATH``
    a run folder to mark ``interrupted`` should the command die;
``done``
    the command stopped its processes itself: the watchdog exits, doing nothing.

End of file without ``done`` means the command died (the kernel closes the pipe of a killed
process): the watchdog stops every process carrying ``FLWR_HOME`` (SIGTERM, then SIGKILL), marks
each run folder it was given ``interrupted`` and drops its stale lock, so that ``resume-from``
continues the run. Run as ``python -m mtf_grasp_app.commands.watchdog FLWR_HOME``.
"""

from __future__ import annotations

import sys
from pathlib import Path

from mtf_grasp_app.commands.processes import WATCHDOG_DONE, WATCHDOG_RUN_DIR, stop_processes_of

__all__ = ["STOP_TIMEOUT", "main"]

#: Seconds the run's processes get to end on SIGTERM before SIGKILL.
STOP_TIMEOUT = 10.0


def main(argv: list[str] | None = None) -> int:
    """Wait for the command's word or death; on its death stop ``argv[0]``'s processes and mark its runs."""
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m mtf_grasp_app.commands.watchdog FLWR_HOME", file=sys.stderr)
        return 2
    home = Path(args[0])
    run_dirs: list[Path] = []
    for line in sys.stdin:
        line = line.rstrip("\n")
        if line == WATCHDOG_DONE:
            return 0
        if line.startswith(WATCHDOG_RUN_DIR):
            run_dirs.append(Path(line[len(WATCHDOG_RUN_DIR):]))
    print(f"the command died: stopping the processes of {home}", flush=True)
    killed = stop_processes_of(home, STOP_TIMEOUT)
    print(f"stopped ({len(killed)} killed after {STOP_TIMEOUT:.0f}s)", flush=True)
    if run_dirs:
        # imported only when needed: it loads torch, which an idle watchdog does without
        from mtf_grasp_app.federation.results import mark_unfinished

        for run_dir in run_dirs:
            if mark_unfinished(run_dir, "interrupted", "interrupted: the command that started the run died"):
                print(f"marked {run_dir / 'results.json'} interrupted", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

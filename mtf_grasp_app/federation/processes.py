"""Whether a process still runs: shared by the run-folder lock and the commands' process cleanup."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["pid_alive"]


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` exists and has not exited (a zombie has exited)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # alive, someone else's
    if not Path("/proc/self/stat").exists():
        return True  # no /proc (not Linux): kill(pid, 0) is all we know
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False  # it exited between the two looks

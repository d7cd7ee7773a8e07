"""How many torch threads one trainer uses when several share the machine's few cores.

Simulated robots train side by side in one machine; each letting torch take every core would
oversubscribe the CPU many times over. :func:`configure_threads` gives each trainer its share.
"""

from __future__ import annotations

import os

import torch

__all__ = ["THREADS_ENV", "configure_threads"]

#: Environment variable that fixes the number of torch threads per trainer.
THREADS_ENV = "MTF_GRASP_THREADS"

_interop_threads_set = False


def _available_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))  # respects container / taskset limits
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def _threads_from_environment() -> int | None:
    env_value = os.environ.get(THREADS_ENV, "").strip()
    if not env_value:
        return None
    try:
        num_threads = int(env_value)
    except ValueError:
        raise ValueError(f"{THREADS_ENV} must be a positive integer, got {env_value!r}") from None
    if num_threads < 1:
        raise ValueError(f"{THREADS_ENV} must be a positive integer, got {env_value!r}")
    return num_threads


def configure_threads(num_threads: int | None = None, concurrent_trainers: int = 1) -> int:
    """Set torch's intra-op (and, once, inter-op) thread counts for one trainer.

    Parameters
    ----------
    num_threads : int or None
        Threads to use. None: the ``MTF_GRASP_THREADS`` environment variable if set, else
        ``max(1, cpu_count // concurrent_trainers)``.
    concurrent_trainers : int
        How many trainers share the machine's cores at the same time (e.g. simulated robots).

    Returns
    -------
    int
        The number of intra-op threads now in use.
    """
    if concurrent_trainers < 1:
        raise ValueError(f"concurrent_trainers must be >= 1, got {concurrent_trainers}")
    if num_threads is None:
        num_threads = _threads_from_environment()
        if num_threads is None:
            num_threads = max(1, _available_cpus() // concurrent_trainers)
    if num_threads < 1:
        raise ValueError(f"num_threads must be >= 1, got {num_threads}")
    torch.set_num_threads(num_threads)
    global _interop_threads_set
    if not _interop_threads_set:
        # torch allows this only before the first inter-op parallel work; later calls raise
        try:
            torch.set_num_interop_threads(num_threads)
        except RuntimeError:
            pass
        _interop_threads_set = True
    return torch.get_num_threads()

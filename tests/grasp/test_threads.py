"""Tests of the per-trainer thread count (mtf_grasp_app.grasp.threads)."""

from __future__ import annotations

import pytest

from mtf_grasp_app.grasp import threads
from mtf_grasp_app.grasp.threads import THREADS_ENV, configure_threads


def test_configure_threads(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(THREADS_ENV, raising=False)
    monkeypatch.setattr(threads, "_available_cpus", lambda: 8)
    assert configure_threads(concurrent_trainers=4) == 2
    assert configure_threads(concurrent_trainers=16) == 1
    assert configure_threads(1) == 1
    monkeypatch.setenv(THREADS_ENV, "3")
    assert configure_threads(concurrent_trainers=8) == 3
    monkeypatch.setenv(THREADS_ENV, "many")
    with pytest.raises(ValueError, match="MTF_GRASP_THREADS"):
        configure_threads()
    monkeypatch.setenv(THREADS_ENV, "0")
    with pytest.raises(ValueError, match="positive integer"):
        configure_threads()
    with pytest.raises(ValueError, match="concurrent_trainers"):
        configure_threads(concurrent_trainers=0)

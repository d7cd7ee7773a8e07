"""The suite's own SIGTERM handling (tests/conftest.py)."""

from __future__ import annotations

import signal

import pytest


def test_sigterm_is_an_interrupt_so_running_tests_stop_their_processes():
    # Without conftest's handler this signal ends the whole pytest process.
    with pytest.raises(KeyboardInterrupt, match="SIGTERM"):
        signal.raise_signal(signal.SIGTERM)

"""Shared pytest fixtures: where the real sample data lies; SIGTERM as an interrupt."""

from __future__ import annotations

import os
import signal
from collections.abc import Iterator
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]


def _interrupt(signum: int, frame: object) -> None:
    # Not the commands' Interrupted: tests/strategies run with this file where mtf_grasp_app is absent
    # (scripts/check-strategies-alone.sh).
    raise KeyboardInterrupt(f"stopped by {signal.Signals(signum).name}")


def pytest_sessionstart(session: pytest.Session) -> None:
    # A CI runner stops a job with SIGTERM, which ends Python at once and leaves a running test's
    # SuperLink, SuperNodes or Ray cluster behind; as a KeyboardInterrupt, the test's ``with`` blocks
    # and fixtures stop them first, as on Ctrl-C.
    signal.signal(signal.SIGTERM, _interrupt)


@pytest.fixture(scope="session", autouse=True)
def _operator_roots() -> Iterator[None]:
    # Every test is the operator of the machines it runs apps on, as `mtf-grasp simulate` is: the paths a
    # run config names may lie anywhere (mtf_grasp_app/federation/roots.py). Session-wide, so module-scoped
    # fixtures that run apps see it too; tests of the roots set their own with monkeypatch.
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("MTF_GRASP_SERVER_ROOT", os.sep)
        patch.setenv("MTF_GRASP_ROBOT_ROOT", os.sep)
        yield


def shared_data_dir() -> Path:
    """Folder of genuine Cornell/Jacquard samples (never copied into the project).

    ``MTF_GRASP_SHARED_DATA`` overrides the default ``<repo>/../shared/data``.
    """
    return Path(os.environ.get("MTF_GRASP_SHARED_DATA", REPO_ROOT.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def cornell_dir() -> Path:
    path = shared_data_dir() / "cornell"
    if not path.is_dir():
        pytest.skip(f"real Cornell samples not found at {path}")
    return path


@pytest.fixture(scope="session")
def jacquard_dir() -> Path:
    path = shared_data_dir() / "jacquard"
    if not path.is_dir():
        pytest.skip(f"real Jacquard samples not found at {path}")
    return path


def shared_real_dir() -> Path:
    """Folder of more genuine Cornell/Jacquard images (never copied into the project; tests copy into tmp dirs).

    ``MTF_GRASP_SHARED_REAL`` overrides the default ``<repo>/../shared/real``.
    """
    return Path(os.environ.get("MTF_GRASP_SHARED_REAL", REPO_ROOT.parent / "shared" / "real"))


@pytest.fixture(scope="session")
def real_cornell_dir() -> Path:
    """``shared/real/cornell``: 49 genuine Cornell images in ``01/`` (skips when absent)."""
    path = shared_real_dir() / "cornell"
    if not (path / "01").is_dir():
        pytest.skip(f"real Cornell images not found at {path}")
    return path


# Small class counts keep tests fast; 4 views per class, 7 classes.
TINY_CLASS_COUNTS = (4, 4, 4, 4, 4, 4, 4)


@pytest.fixture(scope="session")
def tiny_synthetic(tmp_path_factory) -> Path:
    """A 28-image synthetic dataset in Cornell layout, generated once per test session."""
    from mtf_grasp_app.data.synthetic import generate_synthetic

    out = tmp_path_factory.mktemp("synthetic") / "tiny"
    generate_synthetic(out, seed=0, class_counts=TINY_CLASS_COUNTS, progress=False)
    return out


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path_factory, monkeypatch):
    """Keep every test's preprocessing cache out of the user's home."""
    monkeypatch.setenv("MTF_GRASP_CACHE", str(tmp_path_factory.getbasetemp() / "cache"))

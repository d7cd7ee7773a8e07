"""Where the project keeps generated data on disk."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["cache_dir"]


def cache_dir() -> Path:
    """Root of the project's cache (synthetic dataset, preprocessed samples).

    ``MTF_GRASP_CACHE`` overrides the default ``~/.cache/mtf-grasp``.
    """
    root = os.environ.get("MTF_GRASP_CACHE")
    return Path(root).expanduser() if root else Path.home() / ".cache" / "mtf-grasp"

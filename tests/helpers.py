"""Small builders shared by tests."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from mtf_grasp_app.data.loading import DataSpec
from mtf_grasp_app.settings import RunSettings


def data_spec(dataset: str = "synthetic", data_dir: str | Path | None = None, categories: str | Path | None = None,
              **changes: object) -> DataSpec:
    """The run's default :class:`DataSpec` with some fields changed (paths may be Paths or None)."""
    return dataclasses.replace(RunSettings().data, dataset=dataset, data_dir=str(data_dir or ""),
                               categories=str(categories or ""), **changes)

"""Flower's ``ArrayRecord`` as a PyTorch ``state_dict``, with torch loaded on first use."""

from __future__ import annotations

from collections import OrderedDict
from typing import TYPE_CHECKING

from flwr.app import ArrayRecord

if TYPE_CHECKING:
    import torch

__all__ = ["torch_state_dict"]


def torch_state_dict(arrays: ArrayRecord) -> OrderedDict[str, torch.Tensor]:
    """Return ``arrays`` as a ``state_dict`` of tensors.

    ``ArrayRecord.to_torch_state_dict`` refuses to run unless torch is already imported; the ClientApp
    loads torch only for the messages that need it, so this loads it here.
    """
    import torch  # noqa: F401

    return arrays.to_torch_state_dict()

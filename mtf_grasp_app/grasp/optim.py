"""The local optimisers a trainer may use, listed without importing torch.

The run settings validate ``optimizer`` against :data:`OPTIMIZERS`; only
:func:`make_optimizer` needs torch, and imports it when called.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch
    from torch import nn

__all__ = ["OPTIMIZERS", "make_optimizer"]

logger = logging.getLogger(__name__)

#: Local optimisers :func:`make_optimizer` knows.
OPTIMIZERS = ("adam", "sgd")


def make_optimizer(
    model: nn.Module, optimizer: str, lr: float, momentum: float = 0.0, weight_decay: float = 0.0
) -> torch.optim.Optimizer:
    """A fresh optimiser over ``model``'s parameters.

    Parameters
    ----------
    model : nn.Module
        Whose parameters it updates.
    optimizer : str
        One of :data:`OPTIMIZERS`.
    lr : float
        Learning rate.
    momentum : float
        SGD momentum; Adam ignores it (with a warning) as it uses its own betas.
    weight_decay : float
        L2 penalty.

    Returns
    -------
    torch.optim.Optimizer

    Raises
    ------
    ValueError
        For an unknown optimiser name (the message lists the valid ones).
    """
    import torch

    if optimizer == "adam":
        if momentum != 0.0:
            logger.warning("momentum=%s is ignored by Adam (it uses its own betas)", momentum)
        return torch.optim.Adam(model.parameters(), lr=lr, weight_decay=weight_decay)
    if optimizer == "sgd":
        return torch.optim.SGD(model.parameters(), lr=lr, momentum=momentum, weight_decay=weight_decay)
    raise ValueError(f"unknown optimizer {optimizer!r}; choose one of {', '.join(OPTIMIZERS)}")

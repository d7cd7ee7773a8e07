"""Pieces every grasp network shares: the four output heads and the input check."""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["GraspHeads", "check_input"]


class GraspHeads(nn.Module):
    """Four 1-channel 1×1 convolutions (quality, cos 2θ, sin 2θ, width) stacked as 4 channels.

    Parameters
    ----------
    in_channels : int
        Channels of the feature map the heads read.
    """

    def __init__(self, in_channels: int) -> None:
        super().__init__()
        self.quality = nn.Conv2d(in_channels, 1, kernel_size=1)
        self.cos = nn.Conv2d(in_channels, 1, kernel_size=1)
        self.sin = nn.Conv2d(in_channels, 1, kernel_size=1)
        self.width = nn.Conv2d(in_channels, 1, kernel_size=1)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """Raw maps ``(B, 4, H, W)`` from features ``(B, C, H, W)``."""
        return torch.cat(
            [self.quality(features), self.cos(features), self.sin(features), self.width(features)], dim=1
        )


def check_input(x: torch.Tensor, in_channels: int, multiple: int) -> None:
    """Raise ValueError unless ``x`` is ``(B, in_channels, H, W)`` with ``H`` and ``W`` divisible by ``multiple``.

    A clear message here beats a shape error deep inside a transposed convolution.
    """
    if x.ndim != 4 or x.shape[1] != in_channels:
        raise ValueError(f"expected input (B, {in_channels}, S, S), got {tuple(x.shape)}")
    if x.shape[2] % multiple or x.shape[3] % multiple:
        raise ValueError(f"input height and width must be divisible by {multiple}, got {tuple(x.shape[2:])}")

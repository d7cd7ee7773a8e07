"""Pieces every grasp network shares: the four output heads, the input check and input standardisation."""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["GraspHeads", "StandardisedInput", "check_input", "standardise_channels"]

#: Variance floor of :func:`standardise_channels`: a channel flatter than 1e-3 (1 mm of depth, 0.1 %
#: of RGB range) is divided by 1e-3, so a blank image stays finite and near zero.
STANDARDISE_EPS = 1e-6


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


def standardise_channels(x: torch.Tensor, eps: float = STANDARDISE_EPS) -> torch.Tensor:
    """Each channel of each image shifted to mean 0 and scaled to standard deviation 1.

    ``(x - mean) / sqrt(var + eps)`` over the ``H × W`` pixels of every ``(image, channel)`` of
    ``x`` ``(B, C, H, W)`` (the biased variance, as instance normalisation without parameters).
    """
    mean = x.mean(dim=(2, 3), keepdim=True)
    var = x.var(dim=(2, 3), keepdim=True, unbiased=False)
    return (x - mean) / torch.sqrt(var + eps)


class StandardisedInput(nn.Module):
    """A grasp network that standardises each input channel per image before it runs.

    Why: the inputs keep the field's scale (depth in metres minus its mean, standard deviation ≈ 0.016
    on the synthetic set; RGB / 255 minus its mean, ≈ 0.13), while He initialisation assumes unit
    variance. Plain or momentum SGD then moves the first layer's depth weights ~(0.016)² as fast as
    unit-scale inputs would and starts on a long "predict nothing" plateau (docs/experiments.md,
    "SGD's plateau"); Adam's per-weight steps hide it. Standardising has no parameters, so the
    weights (and their ``state_dict`` keys, under ``network.``) are the wrapped network's.

    Parameters
    ----------
    network : nn.Module
        The grasp network that reads the standardised input.
    """

    def __init__(self, network: nn.Module) -> None:
        super().__init__()
        self.network = network

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The wrapped network's raw maps of the standardised ``x`` ``(B, C, H, W)``."""
        return self.network(standardise_channels(x))

"""GR-ConvNet-class generative residual grasp networks.

* ``"grconvnet"``: the published width, base 32 channels (~1.9 M parameters);
* ``"grconvnet-lite"``: the same layers at a quarter of the width, base 8 channels (121,676
  parameters), the CPU default: at its default 48 px input it costs what ggcnn-lite costs at 96 px
  per image and is the most accurate network this CPU trains in ten minutes (docs/models.md,
  "Why grconvnet-lite at 48 px").

Written from the published description (see docs/models.md), not from the reference code.
"""

from __future__ import annotations

import torch
from torch import nn

from mtf_grasp_app.grasp.models.common import GraspHeads, check_input

__all__ = ["GRCONVNET_LITE_CHANNELS", "GRConvNet", "ResidualBlock", "grconvnet_lite"]

#: Base width of ``"grconvnet-lite"`` (the published network: 32).
GRCONVNET_LITE_CHANNELS = 8


class ResidualBlock(nn.Module):
    """Two 3×3 convolutions with batch norm and an identity shortcut."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1)
        self.bn1 = nn.BatchNorm2d(channels)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1)
        self.bn2 = nn.BatchNorm2d(channels)
        self.relu = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x`` plus the two-convolution residual, same shape."""
        out = self.relu(self.bn1(self.conv1(x)))
        return x + self.bn2(self.conv2(out))


def _conv_bn_relu(conv: nn.Module, channels: int) -> nn.Sequential:
    return nn.Sequential(conv, nn.BatchNorm2d(channels), nn.ReLU(inplace=True))


class GRConvNet(nn.Module):
    """Generative residual convolutional grasp network (GR-ConvNet class).

    conv 9×9 (C) → conv 4×4 stride 2 (2C) → conv 4×4 stride 2 (4C) → 5 residual blocks (4C) →
    transposed conv 4×4 stride 2 (2C) → transposed conv 4×4 stride 2 (C) → conv 9×9 (C) →
    four 1×1 heads (optional dropout before them). Batch norm and ReLU after every body layer.

    Parameters
    ----------
    in_channels : int
        Input channels (4 = depth + RGB).
    channels : int
        Base width ``C`` (32 in the published network).
    num_residual : int
        Residual blocks at 1/4 resolution.
    dropout : float
        Dropout probability before the heads (0 = none).
    """

    def __init__(
        self, in_channels: int = 4, channels: int = 32, num_residual: int = 5, dropout: float = 0.0
    ) -> None:
        super().__init__()
        c = channels
        self.in_channels = in_channels
        self.down = nn.Sequential(
            _conv_bn_relu(nn.Conv2d(in_channels, c, 9, padding=4), c),
            _conv_bn_relu(nn.Conv2d(c, 2 * c, 4, stride=2, padding=1), 2 * c),
            _conv_bn_relu(nn.Conv2d(2 * c, 4 * c, 4, stride=2, padding=1), 4 * c),
        )
        self.residual = nn.Sequential(*[ResidualBlock(4 * c) for _ in range(num_residual)])
        self.up = nn.Sequential(
            _conv_bn_relu(nn.ConvTranspose2d(4 * c, 2 * c, 4, stride=2, padding=1), 2 * c),
            _conv_bn_relu(nn.ConvTranspose2d(2 * c, c, 4, stride=2, padding=1), c),
            _conv_bn_relu(nn.Conv2d(c, c, 9, padding=4), c),
        )
        self.dropout = nn.Dropout2d(dropout) if dropout > 0 else nn.Identity()
        self.heads = GraspHeads(c)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Raw maps ``(B, 4, H, W)`` of an input ``(B, in_channels, H, W)``, ``H``, ``W`` divisible by 4."""
        check_input(x, self.in_channels, 4)
        return self.heads(self.dropout(self.up(self.residual(self.down(x)))))


def grconvnet_lite(in_channels: int = 4, dropout: float = 0.0) -> GRConvNet:
    """``"grconvnet-lite"``: a :class:`GRConvNet` with base width :data:`GRCONVNET_LITE_CHANNELS`."""
    return GRConvNet(in_channels=in_channels, channels=GRCONVNET_LITE_CHANNELS, dropout=dropout)

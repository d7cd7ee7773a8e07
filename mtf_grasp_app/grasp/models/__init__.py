"""Grasp networks: input ``(B, 4, S, S)`` RGB-D (channel 0 depth) -> raw maps ``(B, 4, S, S)``
(quality, cos 2θ, sin 2θ, normalised width) for any ``S`` divisible by 8.

Written from the published descriptions (see docs/models.md), not from the reference code:

* ``"ggcnn-lite"``: the CPU default, ``"ggcnn"`` with 16 instead of 32 filters in its outer
  layers (16/16/8 down, 8/16/16 up) and 5×5 instead of 9×9 outer kernels: the outer
  full-resolution transposed convolution, three quarters of ggcnn's cost, shrinks ~6×; 19,476
  parameters. Its speed and accuracy against ggcnn are in docs/models.md.
* ``"ggcnn"``: GG-CNN-class, 3 strided convolutions (9×9/5×5/3×3, 32/16/8 filters) and 3
  transposed convolutions back to full size, four 1×1 output heads; ~70 k parameters with RGB-D
  input. Strides 2/2/2 (the original 3/2/2 only fits sizes divisible by 12).
* ``"grconvnet"``: GR-ConvNet-class generative residual network, 9×9 conv, two stride-2 4×4
  convs, 5 residual blocks, transposed convs back up, four output heads; ~1.9 M parameters.
* ``"equivariant"``: ``mtf_grasp_app.grasp.models.equivariant.EquivariantGraspNet``, imported only when asked for.

Adding a model is one line in :data:`MODEL_REGISTRY`.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable

import torch
from torch import nn

__all__ = [
    "GGCNN",
    "GGCNN_LITE_FILTERS",
    "GGCNN_LITE_KERNELS",
    "ggcnn_lite",
    "GRConvNet",
    "ResidualBlock",
    "MODEL_REGISTRY",
    "MODEL_NAMES",
    "build_model",
    "count_parameters",
]


class GraspHeads(nn.Module):
    """Four 1-channel 1×1 convolutions (quality, cos 2θ, sin 2θ, width) stacked as 4 channels."""

    def __init__(self, in_channels: int) -> None:
        super().__init__()
        self.quality = nn.Conv2d(in_channels, 1, kernel_size=1)
        self.cos = nn.Conv2d(in_channels, 1, kernel_size=1)
        self.sin = nn.Conv2d(in_channels, 1, kernel_size=1)
        self.width = nn.Conv2d(in_channels, 1, kernel_size=1)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return torch.cat(
            [self.quality(features), self.cos(features), self.sin(features), self.width(features)], dim=1
        )


def _check_input(x: torch.Tensor, in_channels: int, multiple: int) -> None:
    if x.ndim != 4 or x.shape[1] != in_channels:
        raise ValueError(f"expected input (B, {in_channels}, S, S), got {tuple(x.shape)}")
    if x.shape[2] % multiple or x.shape[3] % multiple:
        raise ValueError(f"input height and width must be divisible by {multiple}, got {tuple(x.shape[2:])}")


class GGCNN(nn.Module):
    """Small fully convolutional GG-CNN-class grasp network.

    Encoder: conv 9×9 (32) → 5×5 (16) → 3×3 (8), each stride 2 with "same" padding and ReLU.
    Decoder: transposed conv 3×3 (8) → 5×5 (16) → 9×9 (32), each doubling the size, ReLU.
    Heads: four 1×1 convolutions. Output size = input size for sizes divisible by 8.

    Parameters
    ----------
    in_channels : int
        Input channels (4 = depth + RGB).
    filters : tuple of 6 ints
        Channels of the six layers.
    kernels : tuple of 3 ints
        Odd kernel sizes of the encoder (mirrored by the decoder).
    """

    def __init__(
        self,
        in_channels: int = 4,
        filters: tuple[int, int, int, int, int, int] = (32, 16, 8, 8, 16, 32),
        kernels: tuple[int, int, int] = (9, 5, 3),
    ) -> None:
        super().__init__()
        if len(filters) != 6 or len(kernels) != 3 or any(k % 2 == 0 for k in kernels):
            raise ValueError(f"GGCNN needs 6 filter counts and 3 odd kernels, got {filters}, {kernels}")
        self.in_channels = in_channels
        k1, k2, k3 = kernels
        f = filters
        self.encoder = nn.Sequential(
            nn.Conv2d(in_channels, f[0], k1, stride=2, padding=k1 // 2),
            nn.ReLU(inplace=True),
            nn.Conv2d(f[0], f[1], k2, stride=2, padding=k2 // 2),
            nn.ReLU(inplace=True),
            nn.Conv2d(f[1], f[2], k3, stride=2, padding=k3 // 2),
            nn.ReLU(inplace=True),
        )
        # (n - 1)·2 − 2·(k // 2) + k + 1 = 2n for odd k: each transposed conv exactly doubles the size
        self.decoder = nn.Sequential(
            nn.ConvTranspose2d(f[2], f[3], k3, stride=2, padding=k3 // 2, output_padding=1),
            nn.ReLU(inplace=True),
            nn.ConvTranspose2d(f[3], f[4], k2, stride=2, padding=k2 // 2, output_padding=1),
            nn.ReLU(inplace=True),
            nn.ConvTranspose2d(f[4], f[5], k1, stride=2, padding=k1 // 2, output_padding=1),
            nn.ReLU(inplace=True),
        )
        self.heads = GraspHeads(f[5])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        _check_input(x, self.in_channels, 8)
        return self.heads(self.decoder(self.encoder(x)))


#: Filters and kernels of ``"ggcnn-lite"``: ggcnn's outer layers narrowed and their kernels shrunk.
GGCNN_LITE_FILTERS = (16, 16, 8, 8, 16, 16)
GGCNN_LITE_KERNELS = (5, 5, 3)


def ggcnn_lite(in_channels: int = 4) -> GGCNN:
    """The CPU default: a :class:`GGCNN` with :data:`GGCNN_LITE_FILTERS` and :data:`GGCNN_LITE_KERNELS`."""
    return GGCNN(in_channels=in_channels, filters=GGCNN_LITE_FILTERS, kernels=GGCNN_LITE_KERNELS)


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
        _check_input(x, self.in_channels, 4)
        return self.heads(self.dropout(self.up(self.residual(self.down(x)))))


def _build_equivariant(**kwargs: object) -> nn.Module:
    # imported lazily: the module belongs to another engineer and may be absent
    try:
        module = importlib.import_module("mtf_grasp_app.grasp.models.equivariant")
    except ModuleNotFoundError as error:
        if error.name != "mtf_grasp_app.grasp.models.equivariant":
            raise
        raise ValueError(
            "model 'equivariant' needs mtf_grasp_app/grasp/models/equivariant.py (EquivariantGraspNet), which is missing"
        ) from error
    return module.EquivariantGraspNet(**kwargs)


#: model name -> factory taking the model's keyword arguments
MODEL_REGISTRY: dict[str, Callable[..., nn.Module]] = {
    "ggcnn-lite": ggcnn_lite,
    "ggcnn": GGCNN,
    "grconvnet": GRConvNet,
    "equivariant": _build_equivariant,
}

#: Valid names for :func:`build_model`, the CPU default first.
MODEL_NAMES: tuple[str, ...] = tuple(MODEL_REGISTRY)


def build_model(name: str, **kwargs: object) -> nn.Module:
    """Build a grasp network by name.

    Parameters
    ----------
    name : str
        One of :data:`MODEL_NAMES`.
    **kwargs
        Passed to the model's constructor (e.g. ``in_channels``, ``channels``).

    Returns
    -------
    nn.Module
        Freshly initialised (seed torch first for reproducible weights).

    Raises
    ------
    ValueError
        For an unknown name (the message lists the valid ones).
    """
    try:
        factory = MODEL_REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown model {name!r}; valid names: {', '.join(MODEL_NAMES)}") from None
    return factory(**kwargs)


def count_parameters(model: nn.Module, trainable_only: bool = True) -> int:
    """Number of (trainable) parameters of ``model``."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad or not trainable_only)

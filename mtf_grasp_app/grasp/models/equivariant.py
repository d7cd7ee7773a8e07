"""D4-equivariant grasp network in plain PyTorch (the paper's grasp model, ``model = "equivariant"``).

MTF-Grasp trains the sample-efficient SE(2)-equivariant grasp network of Zhu et al. (2022). This
module implements the dihedral group D4 (four 90° rotations, optionally after a mirror) with exact
kernel rotations and flips, so no interpolation and no third-party equivariance library is needed
(``e2cnn`` breaks on NumPy 2, ``escnn`` needs ``py3nj``).

Conventions
-----------
Group elements
    ``g = (k, m)`` with index ``4 * m + k`` (``k`` in 0..3 quarter turns, ``m`` in {0, 1} mirror)
    stands for ``R**k F**m``: first the mirror ``F``, then ``k`` rotations ``R``. On an image tensor
    ``F`` is ``torch.flip(x, dims=(-1,))`` (left-right mirror: column ``x -> S-1-x``) and ``R`` is
    ``torch.rot90(x, 1, dims=(-2, -1))``. ``F R F = R**-1``, hence
    ``(k1, m1)(k2, m2) = (k1 + (-1)**m1 * k2, m1 + m2)``.
Direction of ``torch.rot90``
    With ``dims=(-2, -1)`` (rows, then columns) and ``k = 1`` the pixel at column ``x``, row ``y``
    of an ``S x S`` image moves to column ``y``, row ``S-1-x``: the image turns **counter-clockwise
    on screen**, the same sense as the grasp angle of :mod:`mtf_grasp_app.grasp.geometry`. A grasp at angle
    θ therefore becomes a grasp at θ + 90° (mod 180°), and ``(cos 2θ, sin 2θ)`` negates. A
    left-right mirror maps θ to −θ: ``cos 2θ`` is kept and ``sin 2θ`` negates.
Feature layout
    A tensor of ``C`` *regular fields* has shape ``(B, C * 8, H, W)``; channel ``c * 8 + g`` is the
    response of field ``c`` to the filter transformed by group element ``g``. The group ``h`` acts on
    it by ``[h f](g, x) = f(h^-1 g, h^-1 x)``: the spatial transform plus a permutation of each
    field's 8 channels (:func:`transform_regular`). Concatenating regular fields along the channel
    axis keeps this layout, so U-Net skip connections are plain ``torch.cat``.
Output
    :class:`EquivariantGraspNet` follows the project's model interface: input ``(B, 4, S, S)``
    (depth, R, G, B), raw output maps ``(B, 4, S, S)``: quality, cos 2θ, sin 2θ, width. Quality and
    width are invariant (projection onto the trivial representation = mean group pooling); cos 2θ
    and sin 2θ are projections onto the 1-D representations ``(-1)**k`` and ``(-1)**(k + m)``, so
    ``net(T_g x) = rho(g) T_g net(x)`` exactly (up to float rounding) for every group element.

Spatial pooling and the rotation centre
    ``torch.rot90`` and ``torch.flip`` turn an ``S x S`` image about its centre ``(S-1)/2``, a
    half-integer for even ``S``. 2x2 max pooling with stride 2 groups pixels ``{2i, 2i+1}``, whose
    centres ``2i + 0.5`` are placed symmetrically about ``(S-1)/2`` exactly when ``S`` is even, so
    it commutes with the group. A stride-2 convolution instead samples pixels ``0, 2, ..., S-2``,
    whose centre ``(S-2)/2`` is off by half a pixel: it is *not* equivariant for even ``S``. The net
    pools 4 times, so it needs sides divisible by 16; other even sides are zero-padded symmetrically
    (which keeps the centre) and the output is cropped back.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

__all__ = [
    "GROUP_ORDER",
    "IRREPS",
    "compose",
    "inverse",
    "transform_image",
    "transform_regular",
    "LiftingConv2d",
    "GroupConv2d",
    "RegularBatchNorm",
    "RegularReLU",
    "GroupPool",
    "IrrepProjection",
    "RegularMaxPool2d",
    "RegularUpsample",
    "RegularResBlock",
    "EquivariantGraspNet",
    "OUTPUT_IRREPS",
    "transform_output",
    "equivariance_error",
]

#: Number of elements of D4 (4 rotations x optional mirror).
GROUP_ORDER = 8


def _element(index: int) -> tuple[int, int]:
    if not 0 <= index < GROUP_ORDER:
        raise ValueError(f"D4 element index must be in 0..7, got {index}")
    return index % 4, index // 4


def compose(a: int, b: int) -> int:
    """Index of the product ``a b`` of two D4 elements (apply ``b`` first, then ``a``)."""
    ka, ma = _element(a)
    kb, mb = _element(b)
    k = (ka + (-kb if ma else kb)) % 4
    return 4 * ((ma + mb) % 2) + k


def inverse(a: int) -> int:
    """Index of the inverse of a D4 element."""
    k, m = _element(a)
    # Mirrors are their own inverses (F R^k F R^k = R^-k R^k); rotations invert their turn.
    return a if m else (-k) % 4


#: Characters of D4's 1-D representations, indexed by element ``4 * m + k``.
IRREPS: dict[str, tuple[int, ...]] = {
    "trivial": tuple(1 for _ in range(GROUP_ORDER)),
    "rotation_sign": tuple((-1) ** (g % 4) for g in range(GROUP_ORDER)),  # cos 2θ
    "flip_sign": tuple((-1) ** (g // 4) for g in range(GROUP_ORDER)),
    "rotation_flip_sign": tuple((-1) ** (g % 4 + g // 4) for g in range(GROUP_ORDER)),  # sin 2θ
}

#: How each output map of :class:`EquivariantGraspNet` transforms: quality, cos 2θ, sin 2θ, width.
OUTPUT_IRREPS: tuple[str, str, str, str] = ("trivial", "rotation_sign", "rotation_flip_sign", "trivial")

# _PERMUTATIONS[h][g] = index of h^-1 g: where channel g of a regular field is read from after h.
_PERMUTATIONS: tuple[tuple[int, ...], ...] = tuple(
    tuple(compose(inverse(h), g) for g in range(GROUP_ORDER)) for h in range(GROUP_ORDER)
)


def transform_image(x: torch.Tensor, element: int) -> torch.Tensor:
    """Apply the spatial action of a D4 element to the last two (row, column) dimensions.

    Parameters
    ----------
    x : torch.Tensor
        Any tensor ``(..., H, W)``; ``H == W`` unless ``element`` is a mirror or the identity.
    element : int
        Group element index ``4 * m + k``: mirror left-right if ``m``, then ``k`` quarter turns
        counter-clockwise on screen.

    Returns
    -------
    torch.Tensor
        The transformed tensor.
    """
    k, m = _element(element)
    if m:
        x = torch.flip(x, dims=(-1,))
    if k:
        x = torch.rot90(x, k, dims=(-2, -1))
    return x


def _permutation(element: int, device: torch.device) -> torch.Tensor:
    return torch.tensor(_PERMUTATIONS[element], device=device)


def transform_regular(x: torch.Tensor, element: int) -> torch.Tensor:
    """Apply a D4 element to regular fields: spatial transform and group-channel permutation.

    Parameters
    ----------
    x : torch.Tensor
        Regular fields ``(B, C * 8, H, W)`` in this module's layout.
    element : int
        Group element index.

    Returns
    -------
    torch.Tensor
        ``[h x](g, p) = x(h^-1 g, h^-1 p)``, same shape as ``x``.
    """
    if x.ndim != 4 or x.shape[1] % GROUP_ORDER:
        raise ValueError(
            f"regular fields must be (B, C * {GROUP_ORDER}, H, W), got shape {tuple(x.shape)}"
        )
    batch, channels, height, width = x.shape
    grouped = x.reshape(batch, channels // GROUP_ORDER, GROUP_ORDER, height, width)
    permuted = grouped.index_select(2, _permutation(element, x.device))
    return transform_image(permuted.reshape(batch, channels, height, width), element)


def _check_fields(name: str, value: int) -> int:
    if int(value) != value or value <= 0:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def _check_kernel(kernel_size: int) -> int:
    # An odd kernel has a centre pixel, the point its rot90/flip turns about.
    if int(kernel_size) != kernel_size or kernel_size <= 0 or kernel_size % 2 == 0:
        raise ValueError(f"kernel_size must be a positive odd integer, got {kernel_size!r}")
    return int(kernel_size)


class LiftingConv2d(nn.Module):
    """Convolution from trivial fields (plain image channels) to regular D4 fields.

    One learned kernel per (output field, input channel); the 8 output channels of a field use
    the kernel transformed by each group element (exact rot90/flip), so rotating or mirroring the
    input transforms the output spatially and permutes each field's group channels.

    Parameters
    ----------
    in_channels : int
        Number of trivial input channels (e.g. 4 for RGB-D).
    out_fields : int
        Number of regular output fields (``out_fields * 8`` channels).
    kernel_size : int
        Odd kernel side; "same" zero padding.
    bias : bool
        One bias per output field, shared by its 8 channels.
    """

    def __init__(self, in_channels: int, out_fields: int, kernel_size: int = 3, bias: bool = True):
        super().__init__()
        self.in_channels = _check_fields("in_channels", in_channels)
        self.out_fields = _check_fields("out_fields", out_fields)
        self.kernel_size = _check_kernel(kernel_size)
        self.weight = nn.Parameter(torch.empty(out_fields, in_channels, kernel_size, kernel_size))
        self.bias = nn.Parameter(torch.zeros(out_fields)) if bias else None
        # Kaiming-normal for ReLU with the fan-in each output channel sees.
        nn.init.normal_(self.weight, std=math.sqrt(2.0 / (in_channels * kernel_size**2)))

    def expanded_weight(self) -> torch.Tensor:
        """Full convolution weight ``(out_fields * 8, in_channels, k, k)``."""
        rotated = [transform_image(self.weight, g) for g in range(GROUP_ORDER)]
        return torch.stack(rotated, dim=1).reshape(
            self.out_fields * GROUP_ORDER, self.in_channels, self.kernel_size, self.kernel_size
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Regular fields ``(B, C_out * 8, H, W)`` of an image ``(B, C_in, H, W)``."""
        bias = None if self.bias is None else self.bias.repeat_interleave(GROUP_ORDER)
        return F.conv2d(x, self.expanded_weight(), bias, padding=self.kernel_size // 2)

    def extra_repr(self) -> str:
        """The layer's settings, shown by ``print(module)``."""
        return f"{self.in_channels} -> {self.out_fields} regular fields, kernel={self.kernel_size}"


class GroupConv2d(nn.Module):
    """Convolution between regular D4 fields.

    One learned kernel ``(out_fields, in_fields, 8, k, k)``; the filter of output group channel
    ``g`` is that kernel with its spatial part transformed by ``g`` and its input group axis
    permuted by ``g`` (``W_g[h] = T_g psi[g^-1 h]``), which makes the layer commute with the group.

    Parameters
    ----------
    in_fields, out_fields : int
        Regular fields in and out (``* 8`` channels each).
    kernel_size : int
        Odd kernel side; "same" zero padding.
    bias : bool
        One bias per output field, shared by its 8 channels.
    """

    def __init__(self, in_fields: int, out_fields: int, kernel_size: int = 3, bias: bool = True):
        super().__init__()
        self.in_fields = _check_fields("in_fields", in_fields)
        self.out_fields = _check_fields("out_fields", out_fields)
        self.kernel_size = _check_kernel(kernel_size)
        self.weight = nn.Parameter(
            torch.empty(out_fields, in_fields, GROUP_ORDER, kernel_size, kernel_size)
        )
        self.bias = nn.Parameter(torch.zeros(out_fields)) if bias else None
        fan_in = in_fields * GROUP_ORDER * kernel_size**2
        nn.init.normal_(self.weight, std=math.sqrt(2.0 / fan_in))

    def expanded_weight(self) -> torch.Tensor:
        """Full convolution weight ``(out_fields * 8, in_fields * 8, k, k)``."""
        # W_g[h] = T_g psi[g^-1 h]: the kernel's input group axis (dim 2) moves like a field.
        transformed = [
            transform_image(self.weight.index_select(2, _permutation(g, self.weight.device)), g)
            for g in range(GROUP_ORDER)
        ]
        return torch.stack(transformed, dim=1).reshape(
            self.out_fields * GROUP_ORDER,
            self.in_fields * GROUP_ORDER,
            self.kernel_size,
            self.kernel_size,
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Regular fields ``(B, C_out * 8, H, W)`` of regular fields ``(B, C_in * 8, H, W)``."""
        bias = None if self.bias is None else self.bias.repeat_interleave(GROUP_ORDER)
        return F.conv2d(x, self.expanded_weight(), bias, padding=self.kernel_size // 2)

    def extra_repr(self) -> str:
        """The layer's settings, shown by ``print(module)``."""
        return (
            f"{self.in_fields} -> {self.out_fields} regular fields, kernel={self.kernel_size}"
        )


class RegularBatchNorm(nn.Module):
    """Batch normalisation of regular fields, equivariant by sharing across the group axis.

    Each field has one mean, one variance, one scale and one shift for all 8 of its channels
    (statistics over batch, group and space), so permuting the group channels or turning the image
    changes nothing. Unlike ``nn.BatchNorm*`` it keeps no integer ``num_batches_tracked`` buffer:
    every state-dict entry is float32, as Flower's ArrayRecords carry them.

    Parameters
    ----------
    fields : int
        Number of regular fields.
    eps : float
        Added to the variance.
    momentum : float
        Weight of the current batch in the running statistics.
    """

    def __init__(self, fields: int, eps: float = 1e-5, momentum: float = 0.1):
        super().__init__()
        self.fields = _check_fields("fields", fields)
        if not 0.0 < momentum <= 1.0:
            raise ValueError(f"momentum must be in (0, 1], got {momentum}")
        self.eps = float(eps)
        self.momentum = float(momentum)
        self.weight = nn.Parameter(torch.ones(fields))
        self.bias = nn.Parameter(torch.zeros(fields))
        self.register_buffer("running_mean", torch.zeros(fields))
        self.register_buffer("running_var", torch.ones(fields))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Normalise each field with statistics shared by its 8 channels."""
        batch, channels, height, width = x.shape
        if channels != self.fields * GROUP_ORDER:
            raise ValueError(
                f"RegularBatchNorm({self.fields}) expects {self.fields * GROUP_ORDER} channels, "
                f"got {channels}"
            )
        grouped = x.reshape(batch, self.fields, GROUP_ORDER * height * width)
        normed = F.batch_norm(
            grouped,
            self.running_mean,
            self.running_var,
            self.weight,
            self.bias,
            training=self.training,
            momentum=self.momentum,
            eps=self.eps,
        )
        return normed.reshape(batch, channels, height, width)

    def extra_repr(self) -> str:
        """The layer's settings, shown by ``print(module)``."""
        return f"{self.fields} fields, eps={self.eps}, momentum={self.momentum}"


class RegularReLU(nn.ReLU):
    """ReLU on regular fields: pointwise, so it commutes with channel permutations and turns."""


class GroupPool(nn.Module):
    """Pool each regular field over its 8 group channels: an invariant (trivial) map per field.

    Parameters
    ----------
    mode : {"max", "mean"}
        ``"mean"`` is the projection onto the trivial representation.
    """

    def __init__(self, mode: str = "max"):
        super().__init__()
        if mode not in ("max", "mean"):
            raise ValueError(f"GroupPool mode must be 'max' or 'mean', got {mode!r}")
        self.mode = mode

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """One invariant channel per field: the max or the mean (``mode``) over its 8 channels."""
        batch, channels, height, width = x.shape
        if channels % GROUP_ORDER:
            raise ValueError(f"regular fields need a multiple of 8 channels, got {channels}")
        grouped = x.reshape(batch, channels // GROUP_ORDER, GROUP_ORDER, height, width)
        return grouped.amax(dim=2) if self.mode == "max" else grouped.mean(dim=2)

    def extra_repr(self) -> str:
        """The layer's settings, shown by ``print(module)``."""
        return f"mode={self.mode}"


class IrrepProjection(nn.Module):
    """Project each regular field onto a 1-D representation of D4: one scalar map per field.

    For character ``chi`` the map ``p(x) = mean_g chi(g) f(g, x)`` satisfies
    ``p[h f] = chi(h) T_h p[f]``: invariant for ``"trivial"``, sign-flipping under quarter turns
    for ``"rotation_sign"`` (like cos 2θ), under quarter turns and mirrors for
    ``"rotation_flip_sign"`` (like sin 2θ). A bias shared by a field's channels cancels in every
    non-trivial projection, so the layer before may keep its bias.

    Parameters
    ----------
    irreps : sequence of str
        One name from :data:`IRREPS` per input field.
    """

    def __init__(self, irreps: Sequence[str]):
        super().__init__()
        unknown = [name for name in irreps if name not in IRREPS]
        if unknown or not irreps:
            raise ValueError(f"irreps must be non-empty names from {sorted(IRREPS)}, got {irreps!r}")
        self.irreps = tuple(irreps)
        characters = torch.tensor([IRREPS[name] for name in self.irreps], dtype=torch.float32)
        # Not persistent: a fixed constant, kept out of the state dict.
        self.register_buffer("characters", characters / GROUP_ORDER, persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Project each field onto its representation: one channel per field."""
        batch, channels, height, width = x.shape
        fields = len(self.irreps)
        if channels != fields * GROUP_ORDER:
            raise ValueError(f"IrrepProjection expects {fields * GROUP_ORDER} channels, got {channels}")
        grouped = x.reshape(batch, fields, GROUP_ORDER, height, width)
        weights = self.characters.to(x.dtype).view(1, fields, GROUP_ORDER, 1, 1)
        return (grouped * weights).sum(dim=2)

    def extra_repr(self) -> str:
        """The layer's settings, shown by ``print(module)``."""
        return f"irreps={self.irreps}"


class RegularMaxPool2d(nn.Module):
    """2x2 spatial max pooling, stride 2, equivariant for even sides (see the module docstring).

    Raises ``ValueError`` on an odd side, where the pooling grid would be off-centre.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """2x2 max pooling with stride 2 (equivariant for even sides)."""
        height, width = x.shape[-2:]
        if height % 2 or width % 2:
            raise ValueError(
                f"equivariant 2x2 pooling needs even sides, got {height}x{width}: an odd side "
                "puts the pooling grid off the rotation centre"
            )
        return F.max_pool2d(x, kernel_size=2, stride=2)


class RegularUpsample(nn.Module):
    """Spatial x2 upsampling, nearest or bilinear (``align_corners=False``), both equivariant.

    Both place output pixel ``i`` at input coordinate ``(i + 0.5) / 2 - 0.5``, symmetric about the
    centre, and act on every channel alike, so they commute with turns, mirrors and permutations.
    """

    def __init__(self, mode: str = "bilinear"):
        super().__init__()
        if mode not in ("nearest", "bilinear"):
            raise ValueError(f"upsampling mode must be 'nearest' or 'bilinear', got {mode!r}")
        self.mode = mode

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The fields at twice the height and width (``mode`` interpolation)."""
        if self.mode == "nearest":
            return F.interpolate(x, scale_factor=2, mode="nearest")
        return F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)

    def extra_repr(self) -> str:
        """The layer's settings, shown by ``print(module)``."""
        return f"mode={self.mode}"


class RegularResBlock(nn.Module):
    """Residual block on regular fields: conv-BN-ReLU-conv-BN plus shortcut, then ReLU.

    The shortcut is the identity when the field counts match, else a 1x1 group convolution with
    batch normalisation.

    Parameters
    ----------
    in_fields, out_fields : int
        Regular fields in and out.
    kernel_size : int
        Odd kernel side of the two main convolutions.
    """

    def __init__(self, in_fields: int, out_fields: int, kernel_size: int = 3):
        super().__init__()
        self.conv1 = GroupConv2d(in_fields, out_fields, kernel_size, bias=False)
        self.bn1 = RegularBatchNorm(out_fields)
        self.conv2 = GroupConv2d(out_fields, out_fields, kernel_size, bias=False)
        self.bn2 = RegularBatchNorm(out_fields)
        self.relu = RegularReLU()
        self.shortcut: nn.Module
        if in_fields == out_fields:
            self.shortcut = nn.Identity()
        else:
            self.shortcut = nn.Sequential(
                GroupConv2d(in_fields, out_fields, 1, bias=False), RegularBatchNorm(out_fields)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The shortcut of ``x`` plus its two group convolutions, then ReLU."""
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + self.shortcut(x))


class EquivariantGraspNet(nn.Module):
    """D4-equivariant residual U-Net predicting the four per-pixel grasp maps.

    Layout (``L = len(base_fields)`` levels, ``F_i = base_fields[i]`` regular fields):

    * lifting convolution ``in_channels -> F_0`` + BN + ReLU, then a residual block at full size;
    * encoder: for ``i = 1..L-1`` max-pool x2 and a residual block ``F_{i-1} -> F_i``;
    * bottleneck: max-pool x2 and a residual block ``F_{L-1} -> bottleneck_fields``, so the net
      pools ``L`` times (4 with the defaults, as in the paper);
    * decoder: for ``i = L-1..0`` upsample x2, concatenate the encoder's level-``i`` fields (skip
      connection) and a residual block ``-> F_i``;
    * head: a 1x1 group convolution ``F_0 -> 4`` fields, each projected onto its 1-D representation
      (:data:`OUTPUT_IRREPS`): quality and width invariant (mean group pooling), cos 2θ and sin 2θ
      with the signs a grasp angle takes under quarter turns and mirrors.

    The default ``(4, 8, 16, 32)`` costs about as much CPU time per training step as the
    GR-ConvNet-class model at 96 px (~0.64 M parameters); the paper's network is
    ``base_fields=(16, 32, 64, 128)`` (see :meth:`paper`). Input sides must be even; sides not
    divisible by ``2**L`` are zero-padded symmetrically and the output is cropped back, which keeps
    the equivariance exact.

    Parameters
    ----------
    in_channels : int
        Input channels (4: depth, R, G, B).
    base_fields : sequence of int
        Regular fields per encoder level, full size first.
    bottleneck_fields : int or None
        Fields at the coarsest level; ``None`` = ``base_fields[-1]``.
    kernel_size : int
        Odd kernel side of all 3x3-type convolutions.
    upsample_mode : {"bilinear", "nearest"}
        Decoder upsampling.
    """

    def __init__(
        self,
        in_channels: int = 4,
        base_fields: Sequence[int] = (4, 8, 16, 32),
        bottleneck_fields: int | None = None,
        kernel_size: int = 3,
        upsample_mode: str = "bilinear",
    ):
        super().__init__()
        fields = [_check_fields("base_fields entry", f) for f in base_fields]
        if not fields:
            raise ValueError("base_fields must list at least one level")
        bottleneck = fields[-1] if bottleneck_fields is None else bottleneck_fields
        bottleneck = _check_fields("bottleneck_fields", bottleneck)
        self.in_channels = _check_fields("in_channels", in_channels)
        self.base_fields = tuple(fields)
        self.bottleneck_fields = bottleneck
        self.levels = len(fields)

        self.lift = nn.Sequential(
            LiftingConv2d(in_channels, fields[0], kernel_size, bias=False),
            RegularBatchNorm(fields[0]),
            RegularReLU(),
        )
        self.pool = RegularMaxPool2d()
        self.upsample = RegularUpsample(upsample_mode)
        encoder = [RegularResBlock(fields[0], fields[0], kernel_size)]
        encoder += [
            RegularResBlock(fields[i - 1], fields[i], kernel_size) for i in range(1, self.levels)
        ]
        self.encoder = nn.ModuleList(encoder)
        self.bottleneck = RegularResBlock(fields[-1], bottleneck, kernel_size)
        decoder = []
        below = bottleneck
        for i in reversed(range(self.levels)):
            decoder.append(RegularResBlock(below + fields[i], fields[i], kernel_size))
            below = fields[i]
        self.decoder = nn.ModuleList(decoder)
        self.head = GroupConv2d(fields[0], len(OUTPUT_IRREPS), kernel_size=1, bias=True)
        self.project = IrrepProjection(OUTPUT_IRREPS)

    @classmethod
    def paper(cls, in_channels: int = 4) -> EquivariantGraspNet:
        """The paper's size: 16/32/64/128 regular fields, 4 pooling levels."""
        return cls(in_channels=in_channels, base_fields=(16, 32, 64, 128))

    def _padding(self, size: int) -> int:
        multiple = 2**self.levels
        if size % 2:
            raise ValueError(
                f"EquivariantGraspNet needs even input sides, got {size}: an odd side cannot be "
                f"padded symmetrically to a multiple of {multiple}"
            )
        return (-size % multiple) // 2

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Raw maps ``(B, 4, H, W)`` of an input ``(B, in_channels, H, W)`` with even sides."""
        if x.ndim != 4 or x.shape[1] != self.in_channels:
            raise ValueError(
                f"EquivariantGraspNet expects input (B, {self.in_channels}, S, S), "
                f"got {tuple(x.shape)}"
            )
        height, width = x.shape[-2:]
        pad_h, pad_w = self._padding(height), self._padding(width)
        if pad_h or pad_w:
            x = F.pad(x, (pad_w, pad_w, pad_h, pad_h))

        features = self.encoder[0](self.lift(x))
        skips = [features]
        for block in self.encoder[1:]:
            features = block(self.pool(features))
            skips.append(features)
        features = self.bottleneck(self.pool(features))
        for block, skip in zip(self.decoder, reversed(skips), strict=True):
            features = block(torch.cat([self.upsample(features), skip], dim=1))
        out = self.project(self.head(features))

        if pad_h or pad_w:
            out = out[..., pad_h : pad_h + height, pad_w : pad_w + width]
        return out


def transform_output(maps: torch.Tensor, element: int) -> torch.Tensor:
    """How grasp maps ``(B, 4, S, S)`` must change when the input is transformed by ``element``.

    Spatial transform of all four maps, and the sign of each map's representation
    (:data:`OUTPUT_IRREPS`): cos 2θ flips sign under odd quarter turns, sin 2θ under odd quarter
    turns and under mirrors.
    """
    signs = torch.tensor(
        [IRREPS[name][element] for name in OUTPUT_IRREPS], dtype=maps.dtype, device=maps.device
    )
    return transform_image(maps, element) * signs.view(1, -1, 1, 1)


@torch.no_grad()
def equivariance_error(model: nn.Module, x: torch.Tensor) -> float:
    """Largest relative deviation ``|net(T_g x) - rho(g) T_g net(x)| / max|net(x)|`` over D4.

    Parameters
    ----------
    model : nn.Module
        A grasp model following the project's interface (run in its current train/eval mode;
        in training mode the batch statistics of each call are used).
    x : torch.Tensor
        Square input batch ``(B, C, S, S)``.

    Returns
    -------
    float
        0 for an exactly equivariant model, up to float rounding.
    """
    reference = model(x)
    scale = reference.abs().max().clamp_min(1e-12)
    worst = 0.0
    for element in range(1, GROUP_ORDER):
        moved = model(transform_image(x, element))
        expected = transform_output(reference, element)
        worst = max(worst, float(((moved - expected).abs().max() / scale).item()))
    return worst

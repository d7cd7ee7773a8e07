"""D4 equivariance of every layer of mtf_grasp_app.grasp.models.equivariant and of the whole grasp network."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import nn

from mtf_grasp_app.grasp.geometry import Grasp, wrap_angle
from mtf_grasp_app.grasp.models.equivariant import (
    GROUP_ORDER,
    IRREPS,
    EquivariantGraspNet,
    GroupConv2d,
    GroupPool,
    IrrepProjection,
    LiftingConv2d,
    RegularBatchNorm,
    RegularMaxPool2d,
    RegularReLU,
    RegularResBlock,
    RegularUpsample,
    compose,
    equivariance_error,
    inverse,
    transform_image,
    transform_output,
    transform_regular,
)

ELEMENTS = list(range(GROUP_ORDER))
ROT90 = 1  # element index 4*m + k with k = 1, m = 0
HFLIP = 4  # k = 0, m = 1
SMALL_FIELDS = (2, 2, 4, 4)


@pytest.fixture(autouse=True)
def _seed_and_one_thread():
    # one thread: these small convolutions gain nothing from more, and the CI cores are shared
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    yield
    torch.set_num_threads(before)


def assert_close(actual: torch.Tensor, expected: torch.Tensor, rel: float = 1e-4) -> None:
    """Max-abs error within ``rel`` of the expected tensor's largest magnitude."""
    assert actual.shape == expected.shape
    actual, expected = actual.detach(), expected.detach()
    scale = float(expected.abs().max())
    assert scale > 0, "degenerate comparison against an all-zero tensor"
    error = float((actual - expected).abs().max())
    assert error <= rel * scale, f"max error {error:.3g} > {rel:g} x {scale:.3g}"


def randomise_(module: nn.Module) -> nn.Module:
    """Give every parameter and running statistic a generic value (no zero biases, no unit BN)."""
    with torch.no_grad():
        for param in module.parameters():
            param.normal_(0.0, 0.5)
        for name, buffer in module.named_buffers():
            if name.endswith("running_mean"):
                buffer.normal_(0.0, 0.5)
            elif name.endswith("running_var"):
                buffer.uniform_(0.5, 2.0)
    return module


def regular_input(fields: int, size: int = 12, batch: int = 2) -> torch.Tensor:
    return torch.randn(batch, fields * GROUP_ORDER, size, size)


# --- the group and its action on tensors ---------------------------------------------------


def test_group_law_matches_tensor_operations() -> None:
    image = torch.randn(3, 7, 7)
    for a in ELEMENTS:
        assert compose(a, inverse(a)) == 0
        assert compose(inverse(a), a) == 0
        for b in ELEMENTS:
            both = transform_image(transform_image(image, b), a)
            assert torch.equal(both, transform_image(image, compose(a, b)))


def test_group_elements_are_distinct() -> None:
    image = torch.arange(16.0).reshape(4, 4)
    seen = {tuple(transform_image(image, g).flatten().tolist()) for g in ELEMENTS}
    assert len(seen) == GROUP_ORDER


def test_transform_regular_is_a_group_action() -> None:
    x = regular_input(3, size=5)
    for a in ELEMENTS:
        for b in ELEMENTS:
            both = transform_regular(transform_regular(x, b), a)
            assert torch.equal(both, transform_regular(x, compose(a, b)))


def test_irreps_are_homomorphisms() -> None:
    for name, chi in IRREPS.items():
        for a in ELEMENTS:
            for b in ELEMENTS:
                assert chi[compose(a, b)] == chi[a] * chi[b], name


def test_rot90_turns_counter_clockwise_on_screen_like_the_grasp_angle() -> None:
    size = 16
    image = torch.zeros(size, size)
    image[2, 5] = 1.0  # row 2, column 5
    turned = transform_image(image, ROT90)
    assert torch.equal(turned, torch.rot90(image, 1, dims=(-2, -1)))
    assert torch.equal(transform_image(image, HFLIP), torch.flip(image, dims=(-1,)))
    # column x, row y -> column y, row S-1-x: the right edge moves to the top, counter-clockwise
    assert turned[size - 1 - 5, 2] == 1.0 and turned.sum() == 1.0

    grasp = Grasp(x=6.0, y=9.0, angle=0.3, length=6.0, width=2.0)
    corners = grasp.corners()
    rotated = np.stack([corners[:, 1], size - 1 - corners[:, 0]], axis=1)
    turned_grasp = Grasp.from_corners(rotated)
    assert turned_grasp.angle == pytest.approx(wrap_angle(0.3 + math.pi / 2), abs=1e-9)
    assert math.cos(2 * turned_grasp.angle) == pytest.approx(-math.cos(0.6), abs=1e-9)
    assert math.sin(2 * turned_grasp.angle) == pytest.approx(-math.sin(0.6), abs=1e-9)

    mirrored = np.stack([size - 1 - corners[:, 0], corners[:, 1]], axis=1)
    mirrored_grasp = Grasp.from_corners(mirrored)
    assert mirrored_grasp.angle == pytest.approx(-0.3, abs=1e-9)
    assert IRREPS["rotation_sign"][ROT90] == -1 and IRREPS["rotation_sign"][HFLIP] == 1
    assert IRREPS["rotation_flip_sign"][ROT90] == -1 and IRREPS["rotation_flip_sign"][HFLIP] == -1


# --- each layer ---------------------------------------------------------------------------


@pytest.mark.parametrize("kernel_size", [3, 5])
def test_lifting_conv_is_equivariant(kernel_size: int) -> None:
    layer = randomise_(LiftingConv2d(4, 3, kernel_size))
    x = torch.randn(2, 4, 10, 10)
    out = layer(x)
    assert out.shape == (2, 3 * GROUP_ORDER, 10, 10)
    for g in ELEMENTS:
        assert_close(layer(transform_image(x, g)), transform_regular(out, g))


@pytest.mark.parametrize("kernel_size", [1, 3])
def test_group_conv_is_equivariant(kernel_size: int) -> None:
    layer = randomise_(GroupConv2d(3, 2, kernel_size))
    x = regular_input(3, size=9)
    out = layer(x)
    assert out.shape == (2, 2 * GROUP_ORDER, 9, 9)
    for g in ELEMENTS:
        assert_close(layer(transform_regular(x, g)), transform_regular(out, g))


def test_group_conv_without_group_permutation_would_not_be_equivariant() -> None:
    # The permutation of the input group axis is what makes the layer equivariant.
    layer = randomise_(GroupConv2d(2, 2, 3))
    x = regular_input(2, size=8)
    weight = layer.expanded_weight().detach()
    spatial_only = torch.stack(
        [transform_image(layer.weight.detach(), g) for g in ELEMENTS], dim=1
    ).reshape_as(weight)
    plain = nn.functional.conv2d(x, spatial_only, padding=1)
    moved = nn.functional.conv2d(transform_regular(x, ROT90), spatial_only, padding=1)
    assert float((moved - transform_regular(plain, ROT90)).abs().max()) > 0.1


def test_batch_norm_shares_statistics_and_is_equivariant() -> None:
    layer = randomise_(RegularBatchNorm(3))
    x = regular_input(3) * 3.0 + 1.0
    before = layer.running_mean.clone()
    out = layer(x)  # training mode: batch statistics over batch, group and space
    assert not torch.equal(layer.running_mean, before)
    for g in ELEMENTS:
        assert_close(layer(transform_regular(x, g)), transform_regular(out, g))
    # The statistics are per field, so one field's 8 channels share them.
    normed = RegularBatchNorm(3)(x).reshape(2, 3, GROUP_ORDER, 12, 12)
    per_field_mean = normed.mean(dim=(0, 2, 3, 4))
    assert torch.allclose(per_field_mean, torch.zeros(3), atol=1e-5)
    assert not torch.allclose(normed.mean(dim=(0, 3, 4)), torch.zeros(3, GROUP_ORDER), atol=1e-2)

    layer.eval()
    out = layer(x)
    for g in ELEMENTS:
        assert_close(layer(transform_regular(x, g)), transform_regular(out, g))


def test_batch_norm_state_is_float32_only() -> None:
    state = RegularBatchNorm(2).state_dict()
    assert sorted(state) == ["bias", "running_mean", "running_var", "weight"]
    assert all(value.dtype == torch.float32 for value in state.values())


def test_relu_is_equivariant() -> None:
    x = regular_input(2)
    out = RegularReLU()(x)
    for g in ELEMENTS:
        assert torch.equal(RegularReLU()(transform_regular(x, g)), transform_regular(out, g))


@pytest.mark.parametrize("mode", ["max", "mean"])
def test_group_pool_is_invariant(mode: str) -> None:
    pool = GroupPool(mode)
    x = regular_input(3)
    out = pool(x)
    assert out.shape == (2, 3, 12, 12)
    for g in ELEMENTS:
        assert_close(pool(transform_regular(x, g)), transform_image(out, g))


@pytest.mark.parametrize("irrep", sorted(IRREPS))
def test_irrep_projection_transforms_with_its_character(irrep: str) -> None:
    project = IrrepProjection([irrep, "trivial"])
    x = regular_input(2)
    out = project(x)
    assert out.shape == (2, 2, 12, 12)
    for g in ELEMENTS:
        expected = transform_image(out, g) * torch.tensor([IRREPS[irrep][g], 1.0]).view(1, 2, 1, 1)
        assert_close(project(transform_regular(x, g)), expected)


def test_irrep_projection_cancels_a_shared_field_bias() -> None:
    project = IrrepProjection(["rotation_sign", "rotation_flip_sign", "flip_sign", "trivial"])
    constant = torch.full((1, 4 * GROUP_ORDER, 3, 3), 2.5)
    out = project(constant)
    assert torch.allclose(out[:, :3], torch.zeros(1, 3, 3, 3))
    assert torch.allclose(out[:, 3], torch.full((1, 3, 3), 2.5))


def test_max_pool_is_equivariant_on_even_sizes() -> None:
    pool = RegularMaxPool2d()
    for size in (6, 16):
        x = regular_input(2, size=size)
        out = pool(x)
        assert out.shape[-2:] == (size // 2, size // 2)
        for g in ELEMENTS:
            assert torch.equal(pool(transform_regular(x, g)), transform_regular(out, g))


def test_max_pool_rejects_odd_sizes() -> None:
    with pytest.raises(ValueError, match="even sides"):
        RegularMaxPool2d()(regular_input(1, size=7))


def test_stride_two_subsampling_is_off_centre_for_even_sizes() -> None:
    # Why the net pools 2x2 blocks instead of striding: pixels 0, 2, ..., S-2 are not symmetric
    # about the rotation centre (S-1)/2 of an even image, so striding breaks equivariance.
    x = torch.randn(1, 1, 8, 8)
    strided = x[..., ::2, ::2]
    moved = transform_image(x, HFLIP)[..., ::2, ::2]
    assert float((moved - transform_image(strided, HFLIP)).abs().max()) > 0.1


@pytest.mark.parametrize("mode", ["nearest", "bilinear"])
def test_upsample_is_equivariant(mode: str) -> None:
    up = RegularUpsample(mode)
    x = regular_input(2, size=5)
    out = up(x)
    assert out.shape[-2:] == (10, 10)
    for g in ELEMENTS:
        assert_close(up(transform_regular(x, g)), transform_regular(out, g))


def test_residual_block_is_equivariant_in_train_and_eval_mode() -> None:
    block = randomise_(RegularResBlock(2, 3))
    x = regular_input(2, size=8)
    for training in (True, False):
        block.train(training)
        out = block(x)
        for g in ELEMENTS:
            assert_close(block(transform_regular(x, g)), transform_regular(out, g))


# --- the grasp network ----------------------------------------------------------------------


def small_net() -> EquivariantGraspNet:
    return randomise_(EquivariantGraspNet(base_fields=SMALL_FIELDS)).eval()


def test_default_constructor_follows_the_model_interface() -> None:
    net = EquivariantGraspNet()
    assert net.base_fields == (4, 8, 16, 32) and net.levels == 4
    out = net.eval()(torch.randn(2, 4, 32, 32))
    assert out.shape == (2, 4, 32, 32) and out.dtype == torch.float32


def test_rot90_turns_maps_and_decoded_angle_by_ninety_degrees() -> None:
    net = small_net()
    x = torch.randn(2, 4, 32, 32)
    with torch.no_grad():
        out = net(x)
        moved = net(torch.rot90(x, 1, dims=(-2, -1)))
    turned = torch.rot90(out, 1, dims=(-2, -1))
    assert_close(moved[:, [0, 3]], turned[:, [0, 3]])  # quality, width: invariant maps
    assert_close(moved[:, 1:3], -turned[:, 1:3])  # (cos 2θ, sin 2θ) negates

    angle = torch.atan2(turned[:, 2], turned[:, 1]) / 2
    moved_angle = torch.atan2(moved[:, 2], moved[:, 1]) / 2
    strong = turned[:, 1:3].norm(dim=1) > 1e-2 * float(turned[:, 1:3].norm(dim=1).max())
    assert strong.float().mean() > 0.5
    difference = wrap_angle(moved_angle - angle - math.pi / 2)
    assert float(difference[strong].abs().max()) < 1e-3


def test_horizontal_flip_mirrors_maps_and_negates_sin() -> None:
    net = small_net()
    x = torch.randn(2, 4, 32, 32)
    with torch.no_grad():
        out = net(x)
        moved = net(torch.flip(x, dims=(-1,)))
    mirrored = torch.flip(out, dims=(-1,))
    assert_close(moved[:, [0, 1, 3]], mirrored[:, [0, 1, 3]])
    assert_close(moved[:, 2], -mirrored[:, 2])


@pytest.mark.parametrize("size", [32, 40])  # 40: padded symmetrically to 48 inside
def test_network_is_equivariant_for_every_group_element(size: int) -> None:
    net = small_net()
    x = torch.randn(1, 4, size, size)
    with torch.no_grad():
        out = net(x)
        assert out.shape == (1, 4, size, size)
        for g in ELEMENTS:
            assert_close(net(transform_image(x, g)), transform_output(out, g))


def test_network_stays_equivariant_in_eval_mode_after_a_training_step() -> None:
    net = EquivariantGraspNet(base_fields=SMALL_FIELDS)
    optimiser = torch.optim.Adam(net.parameters(), lr=1e-2)
    x = torch.randn(4, 4, 32, 32)
    target = torch.randn(4, 4, 32, 32)
    before = net.lift[1].running_mean.clone()
    net.train()
    loss = nn.functional.smooth_l1_loss(net(x), target)
    optimiser.zero_grad()
    loss.backward()
    optimiser.step()
    assert not torch.equal(net.lift[1].running_mean, before)  # running statistics moved

    net.eval()
    probe = torch.randn(2, 4, 32, 32)
    with torch.no_grad():
        out = net(probe)
        for g in ELEMENTS:
            assert_close(net(transform_image(probe, g)), transform_output(out, g))


def test_equivariance_error_is_small_for_the_net_and_large_for_a_plain_conv() -> None:
    x = torch.randn(1, 4, 32, 32)
    assert equivariance_error(small_net(), x) < 1e-4
    assert equivariance_error(nn.Conv2d(4, 4, 3, padding=1), x) > 0.1


def test_odd_and_malformed_inputs_are_rejected() -> None:
    net = small_net()
    with pytest.raises(ValueError, match="even input sides"):
        net(torch.randn(1, 4, 33, 33))
    with pytest.raises(ValueError, match=r"\(B, 4, S, S\)"):
        net(torch.randn(1, 3, 32, 32))
    with pytest.raises(ValueError, match="odd"):
        GroupConv2d(2, 2, kernel_size=4)
    with pytest.raises(ValueError, match="base_fields"):
        EquivariantGraspNet(base_fields=(4, 0))


def test_state_dict_is_plain_float32_and_round_trips() -> None:
    net = small_net()
    state = net.state_dict()
    assert state and all(
        isinstance(v, torch.Tensor) and v.dtype == torch.float32 for v in state.values()
    )
    copy = EquivariantGraspNet(base_fields=SMALL_FIELDS).eval()
    copy.load_state_dict({k: torch.from_numpy(v.numpy().copy()) for k, v in state.items()})
    x = torch.randn(1, 4, 32, 32)
    with torch.no_grad():
        assert torch.equal(copy(x), net(x))


def test_paper_configuration() -> None:
    paper = EquivariantGraspNet.paper()
    assert paper.base_fields == (16, 32, 64, 128) and paper.levels == 4
    default_params = sum(p.numel() for p in EquivariantGraspNet().parameters())
    paper_params = sum(p.numel() for p in paper.parameters())
    # Parameters grow with the square of the field counts: 4x the fields, 16x the weights.
    assert 15 * default_params < paper_params < 17 * default_params


def test_registered_in_build_model() -> None:
    models = pytest.importorskip("mtf_grasp_app.grasp.models")
    net = models.build_model("equivariant", base_fields=SMALL_FIELDS)
    assert isinstance(net, EquivariantGraspNet) and net.base_fields == SMALL_FIELDS

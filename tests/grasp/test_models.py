"""Tests of the grasp networks (mtf_grasp_app.grasp.models)."""

from __future__ import annotations

import sys

import pytest
import torch

from mtf_grasp_app.grasp.models import MODEL_NAMES, MODEL_REGISTRY, build_model, count_parameters

LOCAL_MODELS = ("ggcnn-lite", "ggcnn", "grconvnet", "grconvnet-lite")


def test_registry_names() -> None:
    assert MODEL_NAMES == tuple(MODEL_REGISTRY)
    assert set(LOCAL_MODELS) | {"equivariant"} == set(MODEL_NAMES)


@pytest.mark.parametrize("name", LOCAL_MODELS)
@pytest.mark.parametrize("size", [96, 224])
def test_output_maps_have_the_input_size(name: str, size: int) -> None:
    torch.manual_seed(0)
    model = build_model(name).eval()
    with torch.no_grad():
        out = model(torch.randn(1, 4, size, size))
    assert out.shape == (1, 4, size, size)
    assert out.dtype == torch.float32
    assert torch.isfinite(out).all()


def test_ggcnn_also_maps_non_square_inputs_divisible_by_8() -> None:
    with torch.no_grad():
        assert build_model("ggcnn")(torch.zeros(1, 4, 40, 64)).shape == (1, 4, 40, 64)


@pytest.mark.parametrize(("name", "expected"), [("ggcnn", 69_812), ("grconvnet", 1_900_580),
                                                 ("grconvnet-lite", 121_676)])
def test_parameter_counts(name: str, expected: int) -> None:
    count = count_parameters(build_model(name))
    assert count == expected
    low, high = {"ggcnn": (55_000, 80_000), "grconvnet": (1_800_000, 2_000_000),
                 "grconvnet-lite": (100_000, 150_000)}[name]
    assert low <= count <= high


def test_ggcnn_lite_is_ggcnn_with_narrow_outer_layers_and_5x5_kernels() -> None:
    # weights + biases, layer by layer: 5×5 4→16, 5×5 16→16, 3×3 16→8, then mirrored up, 4 heads 16→1
    by_hand = (4 * 16 * 25 + 16) + (16 * 16 * 25 + 16) + (16 * 8 * 9 + 8) \
        + (8 * 8 * 9 + 8) + (8 * 16 * 25 + 16) + (16 * 16 * 25 + 16) + 4 * (16 + 1)
    model = build_model("ggcnn-lite")
    assert count_parameters(model) == by_hand == 19_476
    assert [m.kernel_size for m in model.encoder if hasattr(m, "kernel_size")] == [(5, 5), (5, 5), (3, 3)]


def test_count_parameters_can_include_frozen_ones() -> None:
    model = build_model("ggcnn")
    for p in model.heads.parameters():
        p.requires_grad_(False)
    assert count_parameters(model) == 69_812 - 4 * 33
    assert count_parameters(model, trainable_only=False) == 69_812


@pytest.mark.parametrize("name", LOCAL_MODELS)
def test_initialisation_is_deterministic_under_manual_seed(name: str) -> None:
    torch.manual_seed(123)
    first = build_model(name).state_dict()
    torch.manual_seed(123)
    second = build_model(name).state_dict()
    torch.manual_seed(124)
    third = build_model(name).state_dict()
    assert first.keys() == second.keys()
    assert all(torch.equal(first[k], second[k]) for k in first)
    assert not all(torch.equal(first[k], third[k]) for k in first)


def test_keyword_arguments_reach_the_constructor() -> None:
    small = build_model("grconvnet", channels=8, num_residual=2)
    assert count_parameters(small) < 200_000
    depth_only = build_model("ggcnn", in_channels=1)
    with torch.no_grad():
        assert depth_only(torch.zeros(1, 1, 32, 32)).shape == (1, 4, 32, 32)


def test_bad_names_and_inputs_are_rejected() -> None:
    with pytest.raises(ValueError, match="valid names: grconvnet-lite, ggcnn-lite, ggcnn, grconvnet, equivariant"):
        build_model("resnet")
    with pytest.raises(ValueError, match="divisible by 8"):
        build_model("ggcnn")(torch.zeros(1, 4, 60, 60))
    with pytest.raises(ValueError, match=r"\(B, 4, S, S\)"):
        build_model("grconvnet")(torch.zeros(1, 3, 64, 64))


def test_a_missing_equivariant_module_fails_only_when_asked_for(monkeypatch: pytest.MonkeyPatch) -> None:
    # None in sys.modules makes the import fail as if the file did not exist
    monkeypatch.setitem(sys.modules, "mtf_grasp_app.grasp.models.equivariant", None)
    with pytest.raises(ValueError, match="equivariant.py"):
        build_model("equivariant")
    assert count_parameters(build_model("ggcnn")) == 69_812


@pytest.mark.slow
def test_the_registry_imports_without_torch() -> None:
    # the run settings read MODEL_NAMES from here; torch must load only when a model is built
    import subprocess

    code = (
        "import sys, mtf_grasp_app.grasp.models as m; "
        "assert 'torch' not in sys.modules, 'torch imported'; "
        "m.build_model('ggcnn-lite'); assert 'torch' in sys.modules"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr


def test_every_registry_entry_names_an_existing_factory() -> None:
    import importlib

    for name, target in MODEL_REGISTRY.items():
        module_name, attribute = target.split(":")
        assert callable(getattr(importlib.import_module(module_name), attribute)), name


@pytest.mark.parametrize("name", ["ggcnn", "ggcnn-lite"])
def test_every_layer_gets_a_gradient_sgd_can_use(name: str) -> None:
    """At init no layer's gradient is vanishingly small beside the heads'.

    With PyTorch's default init the first layer's gradient was ~1e-5 of the heads' and plain SGD
    (FedNova's local solver) never left the all-zero prediction; Adam's per-weight scaling hid it.
    """
    from mtf_grasp_app.grasp.training import grasp_loss

    torch.manual_seed(0)
    model = build_model(name)
    x = torch.rand(8, 4, 32, 32)
    target = torch.zeros(8, 4, 32, 32)
    target[:, 0, 12:20, 12:20] = 1.0  # a sparse quality map, like a grasp label
    target[:, 3, 12:20, 12:20] = 0.3
    grasp_loss(model(x), target).backward()
    norms = {n: p.grad.norm().item() for n, p in model.named_parameters() if n.endswith("weight")}
    largest = max(norms.values())
    smallest_name = min(norms, key=norms.get)
    assert norms[smallest_name] > 1e-2 * largest, f"{smallest_name}: {norms[smallest_name]:.2e} vs {largest:.2e}"


def test_standardise_channels_gives_each_image_channel_mean_0_and_std_1() -> None:
    from mtf_grasp_app.grasp.models.common import STANDARDISE_EPS, standardise_channels

    g = torch.Generator().manual_seed(0)
    x = torch.randn(3, 4, 8, 8, generator=g, dtype=torch.float64) * torch.tensor([0.016, 0.13, 1.0, 5.0],
                                                                              dtype=torch.float64).view(1, 4, 1, 1)
    out = standardise_channels(x, eps=0.0)
    assert torch.allclose(out.mean(dim=(2, 3)), torch.zeros(3, 4, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(out.std(dim=(2, 3), unbiased=False), torch.ones(3, 4, dtype=torch.float64))
    # by hand for one pixel: (x - mean) / sqrt(biased variance + eps)
    channel = x[1, 2]
    expected = (channel[3, 5] - channel.mean()) / torch.sqrt(((channel - channel.mean()) ** 2).mean() + STANDARDISE_EPS)
    assert torch.isclose(standardise_channels(x)[1, 2, 3, 5], expected)
    # a blank channel stays finite: zero
    flat = standardise_channels(torch.full((1, 4, 8, 8), 0.25))
    assert torch.equal(flat, torch.zeros_like(flat))


@pytest.mark.parametrize("name", LOCAL_MODELS)
def test_standardise_input_wraps_the_same_network_without_new_weights(name: str) -> None:
    from mtf_grasp_app.grasp.models.common import StandardisedInput, standardise_channels

    torch.manual_seed(5)
    plain = build_model(name)
    torch.manual_seed(5)
    wrapped = build_model(name, standardise_input=True)
    assert isinstance(wrapped, StandardisedInput)
    assert list(wrapped.state_dict()) == [f"network.{key}" for key in plain.state_dict()]
    assert all(torch.equal(wrapped.state_dict()[f"network.{k}"], v) for k, v in plain.state_dict().items())
    x = torch.randn(2, 4, 32, 32) * 0.016
    with torch.no_grad():
        assert torch.equal(wrapped.eval()(x), plain.eval()(standardise_channels(x)))


@pytest.mark.parametrize("name", ["ggcnn-lite", "ggcnn"])
def test_at_the_datas_input_scale_only_the_standardised_net_gives_the_depth_weights_a_usable_gradient(
        name: str) -> None:
    """Why SGD sat on its "predict nothing" plateau: the inputs' scale, not the init.

    The preprocessed inputs keep the field's units (depth in metres minus its mean: std ≈ 0.016 on
    the synthetic set; RGB / 255 minus its mean: ≈ 0.13); He init assumes unit variance. The first
    layer's depth weights then get ~3 % of the heads' gradient (and move the output ~0.016 x as
    much), which the unit-scale test above cannot see. Standardising the input restores it.
    """
    from mtf_grasp_app.grasp.training import grasp_loss

    def depth_to_heads_ratio(standardise_input: bool, seed: int) -> float:
        torch.manual_seed(seed)
        model = build_model(name, standardise_input=standardise_input)
        scale = torch.tensor([0.016, 0.13, 0.13, 0.13]).view(1, 4, 1, 1)
        x = torch.randn(8, 4, 32, 32, generator=torch.Generator().manual_seed(seed)) * scale
        target = torch.zeros(8, 4, 32, 32)
        target[:, 0, 12:20, 12:20] = 1.0
        target[:, 3, 12:20, 12:20] = 0.3
        grasp_loss(model(x), target).backward()
        weights = [(n, p) for n, p in model.named_parameters() if n.endswith("weight")]
        heads = max(p.grad.norm().item() for n, p in weights if ".heads." in f".{n}")
        return weights[0][1].grad[:, 0].norm().item() / heads

    for seed in range(3):
        assert depth_to_heads_ratio(False, seed) < 0.1
        assert depth_to_heads_ratio(True, seed) > 0.2


def test_grconvnet_lite_is_grconvnet_at_a_quarter_of_the_width() -> None:
    lite = build_model("grconvnet-lite")
    quarter = build_model("grconvnet", channels=8)
    assert {k: v.shape for k, v in lite.state_dict().items()} == {k: v.shape for k, v in quarter.state_dict().items()}
    first = lite.down[0][0]
    assert (first.in_channels, first.out_channels, first.kernel_size) == (4, 8, (9, 9))  # published: 4 -> 32


def test_the_default_model_comes_first_and_is_grconvnet_lite_at_48_px() -> None:
    from mtf_grasp_app.settings import RunSettings

    defaults = RunSettings()
    assert MODEL_NAMES[0] == defaults.model == "grconvnet-lite"  # the CPU default comes first
    assert defaults.image_size == 48  # docs/models.md: more accurate than 96 px at a quarter of the cost


def _receptive_field(name: str, size: int = 96) -> tuple[int, int]:
    """Rows and columns of the input the centre pixel's quality depends on."""
    torch.manual_seed(0)
    model = build_model(name).eval()
    x = torch.randn(1, 4, size, size, requires_grad=True)
    model(x)[0, 0, size // 2, size // 2].backward()
    support = x.grad.abs().sum(dim=(0, 1)) > 0
    rows, cols = support.any(dim=1).nonzero(), support.any(dim=0).nonzero()
    return int(rows.max() - rows.min() + 1), int(cols.max() - cols.min() + 1)


def test_receptive_fields_at_96_px() -> None:
    # docs/models.md: grconvnet-lite sees the whole input, ggcnn-lite a 37 px window of it
    assert _receptive_field("grconvnet-lite") == (96, 96)
    assert _receptive_field("ggcnn-lite") == (37, 37)

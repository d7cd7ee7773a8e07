"""Tests of the target maps (mtf_grasp_app.grasp.targets)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mtf_grasp_app.grasp.geometry import Grasp
from mtf_grasp_app.grasp.targets import WIDTH_FRACTION, render_targets, width_scale


def _rect(x: float, y: float, angle: float, length: float, width: float) -> np.ndarray:
    return Grasp(x, y, angle, length, width).corners()[None].astype(np.float32)


def test_width_scale_is_one_fraction_of_the_size() -> None:
    assert WIDTH_FRACTION == 0.5
    assert width_scale(224) == 112.0
    assert width_scale(96) == 48.0
    with pytest.raises(ValueError, match="image_size"):
        width_scale(0)


def test_no_rectangles_give_all_zero_maps() -> None:
    maps = render_targets(np.zeros((0, 4, 2), np.float32), 96)
    assert maps.shape == (4, 96, 96)
    assert maps.dtype == np.float32
    assert not maps.any()


def test_only_the_centre_third_along_the_closing_axis_is_filled() -> None:
    # Axis-aligned: closing axis along x from 20 to 80, jaw along y from 30 to 50.
    maps = render_targets(_rect(50, 40, 0.0, 60, 20), 96)
    quality = maps[0]
    # centre third spans x 40..60
    assert quality[40, 41:60].tolist() == [1.0] * 19
    assert quality[31:50, 50].tolist() == [1.0] * 19
    assert quality[40, 38] == 0.0 and quality[40, 62] == 0.0
    assert quality[40, 25] == 0.0 and quality[40, 75] == 0.0  # inside the rectangle, outer thirds
    assert quality[28, 50] == 0.0 and quality[52, 50] == 0.0
    assert set(np.unique(quality).tolist()) == {0.0, 1.0}
    # outside the filled region every map is zero
    assert not maps[:, quality == 0].any()


def test_filled_pixels_carry_the_doubled_angle_and_normalised_opening() -> None:
    angle = math.radians(30)
    maps = render_targets(_rect(50, 40, angle, 30, 12), 96)
    inside = maps[0] == 1.0
    assert inside.sum() > 50
    np.testing.assert_allclose(maps[1][inside], math.cos(2 * angle), atol=1e-6)
    np.testing.assert_allclose(maps[2][inside], math.sin(2 * angle), atol=1e-6)
    np.testing.assert_allclose(maps[3][inside], 30 / 48, atol=1e-6)


def test_half_turned_corner_order_gives_the_same_maps() -> None:
    corners = _rect(60, 50, math.radians(-70), 45, 15)
    half_turned = corners[:, [2, 3, 0, 1]]
    np.testing.assert_allclose(render_targets(corners, 128), render_targets(half_turned, 128), atol=1e-6)


def test_openings_beyond_the_scale_are_clipped_to_one() -> None:
    maps = render_targets(_rect(48, 48, 0.0, 80, 10), 96)  # 80 px > width_scale(96) = 48
    assert maps[3].max() == 1.0


def test_later_rectangles_overwrite_all_four_maps_where_they_overlap() -> None:
    first = _rect(48, 48, 0.0, 40, 20)  # angle 0, opening 40
    second = _rect(48, 48, math.pi / 4, 30, 20)  # angle 45°, opening 30
    both = np.concatenate([first, second])
    maps = render_targets(both, 96)
    centre = maps[:, 48, 48]
    np.testing.assert_allclose(centre, [1.0, 0.0, 1.0, 30 / 48], atol=1e-6)
    reversed_maps = render_targets(both[::-1], 96)
    np.testing.assert_allclose(reversed_maps[:, 48, 48], [1.0, 1.0, 0.0, 40 / 48], atol=1e-6)
    # away from the overlap each rectangle keeps its own values
    only_first = render_targets(first, 96)
    assert only_first[0, 40, 48] == 1.0
    np.testing.assert_allclose(maps[:, 40, 48], only_first[:, 40, 48], atol=1e-6)


def test_bad_input_is_rejected_with_a_clear_message() -> None:
    with pytest.raises(ValueError, match=r"\(N, 4, 2\)"):
        render_targets(np.zeros((2, 3, 2)), 96)
    bad = _rect(48, 48, 0.0, 30, 10).copy()
    bad[0, 1, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        render_targets(bad, 96)
    with pytest.raises(ValueError, match="size"):
        render_targets(_rect(48, 48, 0.0, 30, 10), 0)

"""Tests of the grasp-rectangle convention (mtf_grasp_app.grasp.geometry)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mtf_grasp_app.grasp.geometry import Grasp, corners_of, grasps_from_corners, wrap_angle


def _random_grasps(count: int, seed: int = 0) -> list[Grasp]:
    rng = np.random.default_rng(seed)
    return [
        Grasp(*rng.uniform(0, 300, 2), float(wrap_angle(rng.uniform(-4, 4))), *rng.uniform(1, 80, 2))
        for _ in range(count)
    ]


def test_the_vectorised_pair_agrees_with_the_scalar_methods() -> None:
    grasps = _random_grasps(200)
    corners = np.stack([g.corners() for g in grasps])
    # skewed corners too, like hand-labelled Cornell rectangles
    corners = corners + np.random.default_rng(1).normal(0, 0.7, corners.shape)
    arrays = grasps_from_corners(corners)
    scalar = [Grasp.from_corners(c) for c in corners]
    np.testing.assert_allclose(arrays.centre, [(g.x, g.y) for g in scalar], rtol=0, atol=1e-9)
    np.testing.assert_allclose(arrays.angle, [g.angle for g in scalar], rtol=0, atol=1e-12)
    np.testing.assert_allclose(arrays.length, [g.length for g in scalar], rtol=0, atol=1e-9)
    np.testing.assert_allclose(arrays.width, [g.width for g in scalar], rtol=0, atol=1e-9)
    rebuilt = corners_of(arrays.centre, arrays.angle, arrays.length, arrays.width)
    np.testing.assert_allclose(rebuilt, np.stack([g.corners() for g in scalar]), rtol=0, atol=1e-9)


def test_corners_and_grasps_round_trip() -> None:
    grasps = _random_grasps(50, seed=2)
    arrays = grasps_from_corners(np.stack([g.corners() for g in grasps]))
    np.testing.assert_allclose(arrays.angle, [g.angle for g in grasps], atol=1e-9)
    np.testing.assert_allclose(arrays.length, [g.length for g in grasps], atol=1e-9)
    np.testing.assert_allclose(arrays.width, [g.width for g in grasps], atol=1e-9)


def test_screen_convention_counter_clockwise_with_rows_growing_down() -> None:
    # closing axis pointing up-right on screen: +45°
    corners = np.array([[[0.0, 10.0], [10.0, 0.0], [12.0, 2.0], [2.0, 12.0]]])
    arrays = grasps_from_corners(corners)
    assert arrays.angle[0] == pytest.approx(math.pi / 4)
    assert arrays.length[0] == pytest.approx(math.hypot(10, 10))
    assert arrays.width[0] == pytest.approx(math.hypot(2, 2))
    assert grasps_from_corners(np.zeros((0, 4, 2))).angle.shape == (0,)
    with pytest.raises(ValueError, match=r"\(N, 4, 2\)"):
        grasps_from_corners(np.zeros((4, 2)))

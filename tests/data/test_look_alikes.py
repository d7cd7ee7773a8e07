"""Look-alike grasps: what the image cannot tell from an object's candidates (``scene.look_alike_grasps``)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mtf_grasp_app.data.categories import PAPER_CLASSES
from mtf_grasp_app.data.synthetic import iter_synthetic_views
from mtf_grasp_app.data.synthetic.objects import GraspSpec, ObjectModel, Part, RimArc, build_object, chord
from mtf_grasp_app.data.synthetic.scene import _rim_copies, look_alike_grasps
from mtf_grasp_app.grasp.geometry import Grasp
from tests.helpers import assert_labels_drawable_on_the_object

GREY = (0.5, 0.5, 0.5)


def _measured(parts: list[Part], candidates: list[tuple[int, Grasp]], rims: list[RimArc | None] | None = None
              ) -> ObjectModel:
    """An object whose measured candidates are ``candidates`` (part index, grasp), as build_object leaves it."""
    specs = [GraspSpec(i, (g.x, g.y), g.angle, g.width) for i, g in candidates]
    model = ObjectModel("tools", "grey_thing", parts, specs)
    model.grasps = [g for _, g in candidates]
    model.grasp_parts = [i for i, _ in candidates]
    model.rims = rims if rims is not None else [None] * len(candidates)
    return model


def test_grasps_across_a_straight_handle_are_slid_between_its_outermost_candidates() -> None:
    # a handle 160 long and 20 wide along x; candidates close across it (angle 90°) at x = -50 and x = 30
    handle = Part("rect", (0.0, 0.0), (80.0, 10.0), 0.0, 0.02, GREY)
    jaw = 22.0
    candidates = [(0, Grasp(-50.0, 0.0, math.pi / 2, 25.0, jaw)), (0, Grasp(30.0, 0.0, math.pi / 2 + 0.03, 26.0, jaw))]
    copies = look_alike_grasps(_measured([handle], candidates))
    xs = np.array([g.x for g in copies])
    assert xs.min() == pytest.approx(-50.0) and xs.max() == pytest.approx(30.0)
    assert np.diff(np.sort(xs)).max() <= jaw / 2 + 1e-9  # half a jaw apart at most
    for copy in copies:
        assert copy.y == pytest.approx(0.0, abs=0.5)  # centred on the chord: across the handle's middle
        nearest = min((g for _, g in candidates), key=lambda g: abs(g.x - copy.x))
        assert (copy.angle, copy.width) == (nearest.angle, nearest.width)
        # a rectangle's chord is the same everywhere, so the opening is the nearest candidate's
        assert copy.length == pytest.approx(nearest.length, rel=0.02)


def test_a_part_with_one_candidate_or_candidates_along_it_gets_no_copies() -> None:
    bar = Part("rect", (0.0, 0.0), (60.0, 8.0), 0.0, 0.02, GREY)
    one = [(0, Grasp(0.0, 0.0, math.pi / 2, 20.0, 16.0))]
    assert look_alike_grasps(_measured([bar], one)) == []
    along = [(0, Grasp(0.0, 0.0, 0.0, 130.0, 16.0)), (0, Grasp(0.0, 4.0, 0.0, 130.0, 16.0))]  # closing along it
    assert look_alike_grasps(_measured([bar], along)) == []


def test_grasps_across_a_loop_turn_over_the_arc_that_holds_its_candidates() -> None:
    loop = Part("ring", (0.0, 0.0), (23.0, 20.0), 0.0, 0.012, GREY, inner=0.6)
    fraction = 0.8

    def radial(psi: float) -> Grasp:  # as the generator places them: at a fraction of the radii, closing radially
        x, y = fraction * 23.0 * math.cos(psi), -fraction * 20.0 * math.sin(psi)
        extent = chord(loop, (x, y), psi)
        mid = 0.5 * (extent[0] + extent[1])
        return Grasp(x + mid * math.cos(psi), y - mid * math.sin(psi), psi, 1.25 * (extent[1] - extent[0]), 12.0)

    candidates = [(0, radial(0.2)), (0, radial(1.4)), (0, radial(5.9))]  # the widest gap lies between 1.4 and 5.9
    copies = look_alike_grasps(_measured([loop], candidates))
    assert len(copies) > 5
    for copy in copies:
        assert not np.isnan(loop.surface(np.array(copy.x), np.array(copy.y), solid_only=True))  # on the wall
        psi = copy.angle % (2 * math.pi)
        assert psi >= 5.9 - 1e-6 or psi <= 1.4 + 1e-6  # on the arc from 5.9 through 0 to 1.4, not across the gap
        assert copy.width == 12.0
    psis = np.sort([(c.angle - 5.9) % (2 * math.pi) for c in copies])
    assert psis[0] == pytest.approx(0.0, abs=1e-9) and psis[-1] == pytest.approx(1.4 + 2 * math.pi - 5.9)
    assert (np.diff(psis) * fraction * 23.0).max() <= 6.0 + 1e-9  # half a jaw apart at most


def test_a_circular_rim_gets_version_2s_copies() -> None:
    bowl = Part("ring", (0.0, 0.0), (50.0, 50.0), 0.0, 0.05, GREY, inner=0.85)
    rim = RimArc((0.0, 0.0), 0.0, 2 * math.pi)
    candidates = [(0, Grasp(46.0, 0.0, 0.0, 12.0, 18.0)), (0, Grasp(0.0, -46.0, math.pi / 2, 12.0, 18.0))]
    model = _measured([bowl], candidates, rims=[rim, rim])
    assert look_alike_grasps(model) == _rim_copies(model.grasps, model.rims)


@pytest.mark.parametrize("category", PAPER_CLASSES)
def test_every_look_alike_of_generated_objects_lies_on_its_object_and_fits_the_gripper(category: str) -> None:
    rng = np.random.default_rng(3)
    with_copies = 0
    for _ in range(12):
        model = build_object(category, rng)
        assert len(model.grasp_parts) == len(model.grasps) == len(model.rims)
        copies = look_alike_grasps(model)
        with_copies += bool(copies)
        widest = max(g.length for g in model.grasps)
        for copy in copies:
            on = [not np.isnan(part.surface(np.array(copy.x), np.array(copy.y), solid_only=True))
                  for part in model.parts]
            assert any(on), (model.description, copy)
            assert 0 < copy.length <= 1.5 * widest, (model.description, copy)
    if category in ("tools", "kitchen items", "wearables"):
        assert with_copies > 0


def test_version_3_keeps_version_1s_images_and_adds_the_look_alikes_inside_the_image() -> None:
    tools = (0, 6, 0, 0, 0, 0, 0)  # hammers, pens, scissors, staplers and screwdrivers: straight parts and loops
    views_with_copies = 0
    pairs = zip(iter_synthetic_views(seed=4, class_counts=tools, version=1),
                iter_synthetic_views(seed=4, class_counts=tools, version=3), strict=True)
    for old, new in pairs:
        np.testing.assert_array_equal(new.rgb, old.rgb)
        np.testing.assert_array_equal(new.depth, old.depth)
        np.testing.assert_array_equal(new.negatives, old.negatives)
        np.testing.assert_array_equal(new.positives[: len(old.positives)], old.positives)
        extra = new.positives[len(old.positives):]
        views_with_copies += bool(len(extra))
        assert_labels_drawable_on_the_object(new, extra)
    assert views_with_copies >= 4

"""Generator version 2: version 1's images, with every round rim's grasps labelled all around."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from mtf_grasp_app.commands import main
from mtf_grasp_app.data.cornell import read_rectangles
from mtf_grasp_app.data.synthetic import (
    GENERATOR_VERSIONS,
    ensure_synthetic,
    generate_synthetic,
    iter_synthetic_views,
    synthetic_cache_folder,
    writer,
)
from mtf_grasp_app.data.synthetic.objects import RimArc
from mtf_grasp_app.data.synthetic.scene import _rim_copies
from mtf_grasp_app.grasp.geometry import Grasp
from tests.helpers import assert_labels_drawable_on_the_object

KITCHEN = (0, 0, 0, 14, 0, 0, 0)  # mugs, cups, pans, spoons and bowls only
ROUND_RIMS = ("bowl", "mug", "cup", "pan")


def test_version_2_keeps_version_1s_images_and_adds_rim_labels_only() -> None:
    views_with_copies = 0
    pairs = zip(iter_synthetic_views(seed=5, class_counts=KITCHEN, version=1),
                iter_synthetic_views(seed=5, class_counts=KITCHEN, version=2), strict=True)
    for old, new in pairs:
        assert new.description == old.description
        np.testing.assert_array_equal(new.rgb, old.rgb)
        np.testing.assert_array_equal(new.depth, old.depth)
        np.testing.assert_array_equal(new.mask, old.mask)
        np.testing.assert_array_equal(new.negatives, old.negatives)
        # version 1's rectangles first, unchanged; copies after them
        np.testing.assert_array_equal(new.positives[: len(old.positives)], old.positives)
        extra = new.positives[len(old.positives):]
        if len(extra):
            views_with_copies += 1
            assert old.description.endswith(ROUND_RIMS), old.description
            assert_labels_drawable_on_the_object(new, extra)
        elif old.description.endswith("bowl"):
            pytest.fail(f"a bowl view without rim copies: {old.sample_id}")
    assert views_with_copies >= 3


def test_rim_copies_go_all_around_a_full_rim_half_a_jaw_apart() -> None:
    rim = RimArc((10.0, -4.0), 0.0, 2 * math.pi)
    psi0, radius = 0.3, 50.0
    first = Grasp(10.0 + radius * math.cos(psi0), -4.0 - radius * math.sin(psi0), psi0 + 0.02, 9.0, 20.0)
    copies = _rim_copies([first, first], [rim, rim])  # one ring per rim, however many positives on it
    assert len(copies) == math.ceil(2 * math.pi * radius / 10.0) - 1 == 31
    psis = []
    for copy in copies:
        assert math.hypot(copy.x - 10.0, copy.y + 4.0) == pytest.approx(radius)
        psi = math.atan2(-(copy.y + 4.0), copy.x - 10.0)
        # the copy closes radially as the first one does: its angle minus its rim angle is kept
        assert math.remainder(copy.angle - psi - 0.02, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)
        assert (copy.length, copy.width) == (9.0, 20.0)
        psis.append((psi - psi0) % (2 * math.pi))
    gaps = np.diff(np.sort([0.0, *psis, 2 * math.pi]))
    assert gaps.max() * radius <= 10.0 + 1e-9


def test_rim_copies_stay_on_the_arc_and_skip_other_grasps() -> None:
    arc = RimArc((0.0, 0.0), 0.6, 2 * math.pi - 0.6)  # a mug's rim, away from its handle at angle 0
    on_rim = Grasp(40 * math.cos(2.0), -40 * math.sin(2.0), 2.0, 8.0, 16.0)
    handle = Grasp(60.0, 0.0, 0.0, 10.0, 14.0)
    copies = _rim_copies([handle, on_rim], [None, arc])
    assert copies
    for copy in copies:
        psi = math.atan2(-copy.y, copy.x)
        assert abs(math.remainder(psi, 2 * math.pi)) >= 0.6 - 1e-9
    assert _rim_copies([handle], [None]) == []


def test_version_is_checked_and_names_the_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    assert GENERATOR_VERSIONS == (1, 2, 3)
    assert synthetic_cache_folder(3, root=tmp_path, version=2) == tmp_path / "synthetic-v2-seed3"
    assert synthetic_cache_folder(3, root=tmp_path) == tmp_path / "synthetic-v3-seed3"  # the default version
    with pytest.raises(ValueError, match=r"version must be one of \(1, 2, 3\), got 4"):
        synthetic_cache_folder(0, version=4)
    with pytest.raises(ValueError, match="version"):
        generate_synthetic(tmp_path / "bad", class_counts=(1,) * 7, progress=False, version=0)
    assert not (tmp_path / "bad").exists()
    calls = []
    monkeypatch.setattr(writer, "generate_synthetic", lambda out, **kw: calls.append(kw) or Path(out))
    assert ensure_synthetic(seed=1, root=tmp_path, num_images=7, version=2) == tmp_path / "synthetic-v2-seed1-n7"
    assert calls[0]["version"] == 2


def test_cli_synth_writes_version_2(tmp_path: Path) -> None:
    assert main(["synth", "--out", str(tmp_path / "v2"), "--num-images", "7", "--generator-version", "2",
                 "--quiet"]) == 0
    assert '"generator": "mtf_grasp_app.data.synthetic v2"' in (tmp_path / "v2" / "synthetic.json").read_text()
    positives, _ = read_rectangles(next((tmp_path / "v2").glob("01/pcd*cpos.txt")))
    assert len(positives) >= 3
    with pytest.raises(SystemExit):
        main(["synth", "--out", str(tmp_path / "v4"), "--generator-version", "4"])

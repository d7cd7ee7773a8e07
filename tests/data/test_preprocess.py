"""Preprocessing: crop geometry, normalisation, rectangle transform and the disk cache."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from mtf_grasp_app.data.preprocess import (
    crop_window,
    image_to_model,
    model_to_image,
    prepare,
    preprocess_sample,
    records_fingerprint,
)
from mtf_grasp_app.data.samples import SampleFiles
from mtf_grasp_app.grasp.geometry import Grasp


@pytest.fixture(autouse=True)
def _private_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    cache = tmp_path / "cache"
    monkeypatch.setenv("MTF_GRASP_CACHE", str(cache))
    return cache


def _write_sample(folder: Path, sample_id: str, rgb: np.ndarray, depth: np.ndarray, grasps: np.ndarray) -> SampleFiles:
    folder.mkdir(parents=True, exist_ok=True)
    rgb_path = folder / f"{sample_id}r.png"
    depth_path = folder / f"{sample_id}d.tiff"
    assert cv2.imwrite(str(rgb_path), rgb[:, :, ::-1])
    assert cv2.imwrite(str(depth_path), depth.astype(np.float32))
    return SampleFiles(sample_id, rgb_path, depth_path, grasps.astype(np.float32), object_id=sample_id)


def _marker_sample(height: int = 120, width: int = 160, x: int = 70, y: int = 50):
    """Flat depth and grey RGB with a 2x2 bright block whose top-left pixel is (x, y)."""
    rgb = np.full((height, width, 3), 100, np.uint8)
    depth = np.full((height, width), 0.7, np.float32)
    rgb[y : y + 2, x : x + 2] = 200
    depth[y : y + 2, x : x + 2] = 0.5
    return rgb, depth


def test_crop_window_is_centred_on_the_given_point():
    assert crop_window((480, 640), (320.0, 240.0), 224) == (209, 129, 224)
    # (side - 1) / 2 = 111.5 below the centre, rounded: the window's centre pixel is the point
    assert crop_window((480, 640), (100.5, 50.5), 224) == (-11, -61, 224)
    # whole image: the longer side, centred
    assert crop_window((480, 640), None, None) == (0, -80, 640)
    assert crop_window((1024, 1024), (3.0, 3.0), None) == (0, 0, 1024)


def test_model_and_image_pixels_are_inverse_maps():
    transform = (-11.0, 40.0, 96 / 224)
    points = np.array([[0.0, 0.0], [223.0, 17.5], [-3.0, 500.0]])
    back = model_to_image(image_to_model(points, transform), transform)
    np.testing.assert_allclose(back, points, atol=1e-9)
    # pixel centres: the crop's first and last pixels map onto the model's first and last
    np.testing.assert_allclose(image_to_model([[-11.0, 40.0]], transform), [[(0.5 * 96 / 224) - 0.5] * 2])
    np.testing.assert_allclose(
        image_to_model([[-11.0 + 223.0, 40.0 + 223.0]], transform), [[95.5 - 0.5 * 96 / 224] * 2]
    )


def test_normalisation_centres_depth_and_rgb():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (60, 80, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 3.5, (60, 80)).astype(np.float32)
    depth[0, 0] = 50.0  # far outlier: clipped after centring
    sample, transform = preprocess_sample(rgb, depth, image_size=40, crop_size=None)
    assert sample.shape == (4, 40, 40) and sample.dtype == np.float32
    assert transform == (0.0, -10.0, 0.5)
    assert sample[0].max() <= 1.0 and sample[0].min() >= -1.0
    assert abs(float(sample[1:].mean())) < 1e-6
    assert sample[1:].max() <= 1.0


def test_rectangles_follow_the_pixels_exactly():
    # Scale 1/2, crop from (49, 29): the 2x2 block at (71..72, 51..52) becomes one model pixel;
    # its centre (71.5, 51.5) must map onto that pixel's integer coordinates.
    rgb, depth = _marker_sample(x=71, y=51)
    sample, transform = preprocess_sample(rgb, depth, image_size=32, crop_size=64, centre=(80.0, 60.0))
    row, col = np.unravel_index(np.argmin(sample[0]), sample[0].shape)
    mapped = image_to_model([[71.5, 51.5]], transform)[0]
    assert transform == (49.0, 29.0, 0.5)
    assert (col, row) == (mapped[0], mapped[1])
    assert sample[1:, row, col].min() > 0  # the bright block is above the RGB mean


def test_crop_leaving_the_image_replicates_edges():
    rgb, depth = _marker_sample(x=0, y=0)
    depth[:, -1] = 0.9
    sample, transform = preprocess_sample(rgb, depth, image_size=64, crop_size=64, centre=(158.0, 110.0))
    assert transform == (127.0, 79.0, 1.0)
    # columns past the image's right edge (x >= 160 -> model col >= 33) repeat its last column
    np.testing.assert_array_equal(sample[0, :, 33:], np.repeat(sample[0, :, 32:33], 31, axis=1))
    assert sample[0, 0, 32] == sample[0, 0, 63] and sample[0, 0, 32] > sample[0, 0, 0]


def test_prepare_centres_the_crop_on_the_rectangles(tmp_path: Path):
    rgb, depth = _marker_sample()
    grasps = np.stack([Grasp(60.0, 40.0, 0.3, 20.0, 8.0).corners(), Grasp(90.0, 70.0, -0.5, 16.0, 6.0).corners()])
    record = _write_sample(tmp_path / "data", "pcd0001", rgb, depth, grasps)
    prepared = prepare([record], image_size=48, crop_size=96, cache=False)
    assert prepared.inputs.shape == (1, 4, 48, 48)
    assert prepared.cache_path is None
    centre = prepared.grasps[0].reshape(-1, 2).mean(axis=0)
    # the vertex mean (75, 55) lands within half an original pixel of the crop centre
    np.testing.assert_allclose(centre, [23.5, 23.5], atol=0.25 + 1e-6)
    back = model_to_image(prepared.grasps[0], prepared.transforms[0])
    np.testing.assert_allclose(back, grasps, atol=1e-4)


def test_prepare_uses_the_cache_and_decodes_only_once(tmp_path: Path, _private_cache: Path, monkeypatch):
    rgb, depth = _marker_sample()
    grasps = Grasp(75.0, 55.0, 0.0, 20.0, 8.0).corners()[None]
    records = [_write_sample(tmp_path / "data", f"pcd000{i}", rgb, depth, grasps) for i in range(3)]

    from mtf_grasp_app.data import images

    calls = []
    real = images.load_rgbd
    monkeypatch.setattr(images, "load_rgbd", lambda r: calls.append(r.sample_id) or real(r))

    first = prepare(records, image_size=32, crop_size=64, categories=["a", "b", "a"])
    assert calls == ["pcd0000", "pcd0001", "pcd0002"]
    assert isinstance(first.inputs, np.memmap)
    assert first.cache_path is not None and first.cache_path.parent == _private_cache / "prepared"
    # no temporary folder is left behind
    assert [p.name for p in first.cache_path.parent.iterdir()] == [first.cache_path.name]

    second = prepare(records, image_size=32, crop_size=64, categories=["c", "c", "c"])
    assert calls == ["pcd0000", "pcd0001", "pcd0002"]  # nothing decoded again
    assert second.cache_path == first.cache_path
    assert second.categories == ["c", "c", "c"]
    np.testing.assert_array_equal(second.inputs, first.inputs)
    assert [g.tolist() for g in second.grasps] == [g.tolist() for g in first.grasps]
    np.testing.assert_array_equal(second.transforms, first.transforms)

    other_size = prepare(records, image_size=16, crop_size=64)
    assert other_size.cache_path != first.cache_path and len(calls) == 6

    in_memory = prepare(records, image_size=32, crop_size=64, cache=False)
    np.testing.assert_array_equal(in_memory.inputs, first.inputs)


def test_fingerprint_changes_with_files_and_rectangles(tmp_path: Path):
    rgb, depth = _marker_sample()
    grasps = Grasp(75.0, 55.0, 0.0, 20.0, 8.0).corners()[None]
    record = _write_sample(tmp_path, "pcd0001", rgb, depth, grasps)
    base = records_fingerprint([record])
    assert records_fingerprint([record]) == base
    moved = SampleFiles(record.sample_id, record.rgb_path, record.depth_path, grasps + 1, record.object_id)
    assert records_fingerprint([moved]) != base
    stat = record.depth_path.stat()
    os.utime(record.depth_path, ns=(stat.st_atime_ns, stat.st_mtime_ns + 1_000_000))
    assert records_fingerprint([record]) != base


def test_prepare_rejects_bad_input(tmp_path: Path):
    with pytest.raises(ValueError, match="no records"):
        prepare([])
    rgb, depth = _marker_sample()
    record = _write_sample(tmp_path, "pcd0001", rgb, depth, np.zeros((0, 4, 2)))
    with pytest.raises(ValueError, match="pcd0001.*at least one positive rectangle"):
        prepare([record], cache=False)
    with pytest.raises(ValueError, match="2 categories for 1 records"):
        prepare([record], categories=["a", "b"], cache=False)
    missing = SampleFiles("pcd0002", tmp_path / "nope.png", tmp_path / "nope.tiff", np.ones((1, 4, 2), np.float32), "x")
    with pytest.raises(FileNotFoundError, match="nope"):
        prepare([missing])


def test_subset_keeps_contiguous_rows_as_a_view(tmp_path: Path):
    rgb, depth = _marker_sample()
    grasps = Grasp(75.0, 55.0, 0.0, 20.0, 8.0).corners()[None]
    records = [_write_sample(tmp_path / "data", f"pcd000{i}", rgb, depth, grasps + i) for i in range(4)]
    prepared = prepare(records, image_size=16, crop_size=64, categories=list("abcd"))
    view = prepared.subset([1, 2])
    assert np.shares_memory(view.inputs, prepared.inputs)
    picked = prepared.subset([3, 0])
    assert not np.shares_memory(picked.inputs, prepared.inputs)
    assert picked.sample_ids == ["pcd0003", "pcd0000"] and picked.categories == ["d", "a"]
    np.testing.assert_array_equal(picked.inputs[0], prepared.inputs[3])
    np.testing.assert_array_equal(picked.grasps[1], prepared.grasps[0])
    with pytest.raises(IndexError):
        prepared.subset([4])


def test_real_cornell_and_jacquard_samples(cornell_dir: Path, jacquard_dir: Path):
    from mtf_grasp_app.data.cornell import read_cornell
    from mtf_grasp_app.data.jacquard import read_jacquard

    cornell = prepare(read_cornell(cornell_dir)[:2], image_size=96, crop_size=224)
    assert cornell.inputs.shape == (2, 4, 96, 96)
    for grasps, transform in zip(cornell.grasps, cornell.transforms, strict=True):
        assert transform[2] == 96 / 224
        np.testing.assert_allclose(grasps.reshape(-1, 2).mean(axis=0), [47.5, 47.5], atol=0.5 * 96 / 224 + 1e-4)

    jacquard = prepare(read_jacquard(jacquard_dir)[:1], image_size=96, crop_size=None)
    np.testing.assert_array_equal(jacquard.transforms[0], [0.0, 0.0, 96 / 1024])
    assert np.isfinite(jacquard.inputs[0]).all()
    assert jacquard.grasps[0].min() > -5 and jacquard.grasps[0].max() < 101

"""The training dataset (exact augmentation, rendered targets) and the one data entry point."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from mtf_grasp_app.data import loading
from mtf_grasp_app.data.dataset import GraspDataset, mirror_grasps, rotate_grasps, zoom_sample
from mtf_grasp_app.data.loading import load_data
from mtf_grasp_app.data.preprocess import PreparedArrays
from mtf_grasp_app.grasp.geometry import Grasp
from mtf_grasp_app.grasp.metric import angle_difference
from mtf_grasp_app.grasp.targets import render_targets
from tests.helpers import data_spec

S = 32


@pytest.fixture(autouse=True)
def _isolated(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    monkeypatch.setenv("MTF_GRASP_CACHE", str(tmp_path / "cache"))
    loading.clear_loaded()
    yield
    loading.clear_loaded()


def _marked_prepared() -> PreparedArrays:
    """Two samples whose depth channel marks each rectangle's (integer) centre with a 1."""
    grasps = [
        np.stack([Grasp(9.0, 12.0, 0.4, 10.0, 4.0).corners()]).astype(np.float32),
        np.stack([Grasp(20.0, 7.0, -1.1, 8.0, 3.0).corners(),
                  Grasp(14.0, 22.0, 1.3, 9.0, 3.0).corners()]).astype(np.float32),
    ]
    inputs = np.zeros((2, 4, S, S), np.float32)
    inputs[:, 1:] = np.random.default_rng(0).normal(size=(2, 3, S, S))
    for i, rects in enumerate(grasps):
        for rect in rects:
            cx, cy = np.rint(rect.mean(axis=0)).astype(int)
            inputs[i, 0, cy, cx] = 1.0
    return PreparedArrays(
        inputs, grasps, ["s0", "s1"], ["o0", "o1"], ["tools", "eatery"], S, 224, np.zeros((2, 3))
    )


def test_rotating_by_90_degrees_adds_90_degrees_to_the_angle():
    for angle in (-1.5, -0.7, 0.0, 0.2, 1.4):
        grasp = Grasp(10.0, 5.0, angle, 12.0, 4.0)
        rotated = Grasp.from_corners(rotate_grasps(grasp.corners()[None], 1, S)[0])
        # mod 180°: compared wrap-safe (an angle near ±90° may come back as the other end)
        assert angle_difference(rotated.angle, angle + math.pi / 2) < 1e-5
        assert (rotated.x, rotated.y) == pytest.approx((5.0, S - 1 - 10.0), abs=1e-5)
        assert (rotated.length, rotated.width) == pytest.approx((12.0, 4.0), abs=1e-4)
    # four quarter turns are the identity
    corners = Grasp(3.3, 7.1, 0.5, 6.0, 2.0).corners()[None]
    np.testing.assert_allclose(rotate_grasps(corners, 4, S), corners, atol=1e-5)


def test_rotated_sample_target_is_rendered_from_the_rotated_rectangles():
    prepared = _marked_prepared()
    dataset = GraspDataset(prepared, augment=True, seed=7)
    seen_turns = set()
    for _ in range(6):
        for i in range(len(dataset)):
            x, y = dataset[i]
            x, y = x.numpy(), y.numpy()
            original = prepared.inputs[i]
            turns = [k for k in range(4) if np.array_equal(x, np.rot90(original, k, axes=(1, 2)))]
            assert len(turns) == 1
            k = turns[0]
            seen_turns.add(k)
            rotated = rotate_grasps(dataset.ground_truth(i), k, S)
            np.testing.assert_array_equal(y, render_targets(rotated, S))
            for rect, source in zip(rotated, dataset.ground_truth(i), strict=False):
                cx, cy = np.rint(rect.mean(axis=0)).astype(int)
                assert x[0, cy, cx] == 1.0  # the marker moved with its rectangle
                theta = Grasp.from_corners(source).angle + k * math.pi / 2
                assert y[0, cy, cx] == 1.0
                assert y[1, cy, cx] == pytest.approx(math.cos(2 * theta), abs=1e-5)
                assert y[2, cy, cx] == pytest.approx(math.sin(2 * theta), abs=1e-5)
    assert seen_turns == {0, 1, 2, 3}


def test_mirroring_reflects_x_and_negates_the_angle():
    for angle in (-1.5, -0.7, 0.0, 0.2, 1.4):
        grasp = Grasp(10.0, 5.0, angle, 12.0, 4.0)
        mirrored = Grasp.from_corners(mirror_grasps(grasp.corners()[None], S)[0])
        assert angle_difference(mirrored.angle, -angle) < 1e-5
        assert (mirrored.x, mirrored.y) == pytest.approx((S - 1 - 10.0, 5.0), abs=1e-5)
        assert (mirrored.length, mirrored.width) == pytest.approx((12.0, 4.0), abs=1e-4)
    corners = Grasp(3.3, 7.1, 0.5, 6.0, 2.0).corners()[None]
    np.testing.assert_allclose(mirror_grasps(mirror_grasps(corners, S), S), corners, atol=1e-5)


def test_mirrored_sample_target_is_rendered_from_the_mirrored_rectangles():
    prepared = _marked_prepared()
    dataset = GraspDataset(prepared, augment=True, mirror=True, seed=7)
    seen = set()
    for _ in range(8):
        for i in range(len(dataset)):
            x, y = (t.numpy() for t in dataset[i])
            turned = [np.rot90(prepared.inputs[i], k, axes=(1, 2)) for k in range(4)]
            views = [(k, m) for k in range(4) for m in (False, True)
                     if np.array_equal(x, turned[k][:, :, ::-1] if m else turned[k])]
            assert len(views) == 1
            k, mirrored = views[0]
            seen.add((k, mirrored))
            rects = rotate_grasps(dataset.ground_truth(i), k, S)
            rects = mirror_grasps(rects, S) if mirrored else rects
            np.testing.assert_array_equal(y, render_targets(rects, S))
            for rect, source in zip(rects, dataset.ground_truth(i), strict=True):
                cx, cy = np.rint(rect.mean(axis=0)).astype(int)
                assert x[0, cy, cx] == 1.0  # the marker moved with its rectangle
                theta = Grasp.from_corners(source).angle + k * math.pi / 2
                theta = -theta if mirrored else theta
                assert y[1, cy, cx] == pytest.approx(math.cos(2 * theta), abs=1e-5)
                assert y[2, cy, cx] == pytest.approx(math.sin(2 * theta), abs=1e-5)
    assert {m for _, m in seen} == {False, True} and {k for k, _ in seen} == {0, 1, 2, 3}


def test_the_mirror_draw_comes_last_so_the_other_draws_are_unchanged():
    prepared = _marked_prepared()
    plain = GraspDataset(prepared, augment=True, zoom=(0.6, 1.0), seed=5)
    mirroring = GraspDataset(prepared, augment=True, zoom=(0.6, 1.0), seed=5, mirror=True)
    flips = 0
    for _ in range(12):
        a, b = plain[1][0].numpy(), mirroring[1][0].numpy()
        flipped = not np.array_equal(a, b)
        if flipped:
            np.testing.assert_array_equal(b, a[:, :, ::-1])
        flips += flipped
    assert 0 < flips < 12
    # without augment nothing is mirrored
    still = GraspDataset(prepared, augment=False, mirror=True)
    np.testing.assert_array_equal(still[0][0].numpy(), prepared.inputs[0])


def test_augmentation_is_reproducible_and_varies_between_reads():
    prepared = _marked_prepared()
    first = GraspDataset(prepared, augment=True, zoom=(0.6, 1.0), seed=3)
    second = GraspDataset(prepared, augment=True, zoom=(0.6, 1.0), seed=3)
    reads_first = [first[1][0].numpy() for _ in range(5)]
    # the second dataset reads item 0 in between: item 1's draws must not depend on it
    reads_second = []
    for _ in range(5):
        second[0]
        reads_second.append(second[1][0].numpy())
    for a, b in zip(reads_first, reads_second, strict=False):
        np.testing.assert_array_equal(a, b)
    assert any(not np.array_equal(reads_first[0], r) for r in reads_first[1:])
    other_seed = GraspDataset(prepared, augment=True, zoom=(0.6, 1.0), seed=4)
    assert not all(np.array_equal(other_seed[1][0].numpy(), r) for r in reads_first[:1])


def test_zoom_magnifies_pixels_and_rectangles_about_the_centre():
    size = 33  # centre pixel 16
    sample = np.zeros((4, size, size), np.float32)
    sample[0, 16, 20] = 1.0  # (x=20, y=16)
    rect = Grasp(20.0, 16.0, 0.3, 6.0, 2.0).corners()[None].astype(np.float32)
    zoomed, rects = zoom_sample(sample, rect, 0.5)
    row, col = np.unravel_index(np.argmax(zoomed[0]), zoomed[0].shape)
    assert (col, row) == (24, 16)
    grasp = Grasp.from_corners(rects[0])
    assert (grasp.x, grasp.y, grasp.length, grasp.width) == pytest.approx((24.0, 16.0, 12.0, 4.0), abs=1e-4)
    assert grasp.angle == pytest.approx(0.3, abs=1e-5)
    assert abs(float(zoomed[0].mean())) < 1e-6  # re-centred like a preprocessed input


def test_dataset_without_augmentation_returns_the_prepared_sample():
    prepared = _marked_prepared()
    dataset = GraspDataset(prepared, indices=[1], augment=False)
    assert len(dataset) == 1
    x, y = dataset[0]
    np.testing.assert_array_equal(x.numpy(), prepared.inputs[1])
    np.testing.assert_array_equal(y.numpy(), render_targets(prepared.grasps[1], S))
    assert dataset.ground_truth(0) is prepared.grasps[1]
    assert dataset.categories == ["eatery"] and dataset.sample_ids == ["s1"]
    with pytest.raises(IndexError):
        dataset[1]
    with pytest.raises(IndexError):
        GraspDataset(prepared, indices=[2])
    with pytest.raises(ValueError, match="zoom"):
        GraspDataset(prepared, zoom=(0.0, 1.0))


# --------------------------------------------------------------------------------------------------
# load_grasp_data on a tiny dataset in Cornell's layout
# --------------------------------------------------------------------------------------------------

CLASSES = ["tools", "eatery", "wearables"]


def _write_cornell(root: Path, n: int = 10, with_csv: bool = True) -> Path:
    folder = root / "01"
    folder.mkdir(parents=True)
    rng = np.random.default_rng(1)
    lines = ["sample_id,category"]
    z_lines = []
    for i in range(n):
        sample_id = f"pcd{100 + i:04d}"
        rgb = rng.integers(0, 256, (60, 80, 3), dtype=np.uint8)
        depth = rng.uniform(0.6, 0.8, (60, 80)).astype(np.float32)
        assert cv2.imwrite(str(folder / f"{sample_id}r.png"), rgb)
        assert cv2.imwrite(str(folder / f"{sample_id}d.tiff"), depth)
        corners = Grasp(40.0 + i, 30.0, 0.1 * i, 14.0, 5.0).corners()
        (folder / f"{sample_id}cpos.txt").write_text("".join(f"{x:.3f} {y:.3f}\n" for x, y in corners))
        lines.append(f"{sample_id},{CLASSES[i % 3]}")
        z_lines.append(f"{100 + i} {i // 2} {['stapler', 'banana', 'shoe'][i % 3]} bg01")
    if with_csv:
        (root / "categories.csv").write_text("\n".join(lines) + "\n")
    (root / "objects_z.txt").write_text("\n".join(z_lines) + "\n")
    return root


def test_load_synthetic_layout_splits_and_categorises(tmp_path: Path):
    root = _write_cornell(tmp_path / "synth")
    data = load_data(data_spec("synthetic", data_dir=root, image_size=16, crop_size=32, test_fraction=0.2, seed=0))
    assert len(data.train) == 8 and len(data.test) == 2
    assert not set(data.train.sample_ids) & set(data.test.sample_ids)
    assert data.classes == ("wearables", "tools", "eatery")  # paper order
    assert data.train_categories == data.train.categories
    expected = {f"pcd{100 + i:04d}": CLASSES[i % 3] for i in range(10)}
    assert data.train_categories == [expected[s] for s in data.train.sample_ids]
    assert data.test.categories == [expected[s] for s in data.test.sample_ids]
    assert data.train.inputs.shape == (8, 4, 16, 16)
    assert data.source == root and data.dataset == "synthetic"
    # memoised in-process
    assert load_data(data_spec("synthetic", data_dir=str(root), image_size=16, crop_size=32, test_fraction=0.2)) is data
    other_seed = data_spec("synthetic", data_dir=root, image_size=16, crop_size=32, test_fraction=0.2, seed=1)
    assert load_data(other_seed) is not data


def test_dataset_records_are_the_samples_load_data_prepares(tmp_path: Path):
    root = _write_cornell(tmp_path / "synth")
    spec = data_spec("synthetic", data_dir=root, image_size=16, crop_size=32, test_fraction=0.2)
    records, folder = loading.dataset_records(spec)
    data = load_data(spec)
    assert folder == root
    assert [r.sample_id for r in records] == sorted(data.train.sample_ids + data.test.sample_ids)
    first = records[0]
    assert first.rgb_path == root / "01" / "pcd0100r.png"
    np.testing.assert_allclose(first.grasps[0], Grasp(40.0, 30.0, 0.0, 14.0, 5.0).corners(), atol=1e-3)
    with pytest.raises(ValueError, match="unknown dataset"):
        loading.dataset_records(data_spec("imagenet"))


def test_load_cornell_categories_by_file_name(tmp_path: Path):
    root = _write_cornell(tmp_path / "cornell", with_csv=False)
    from_z = load_data(data_spec("cornell", data_dir=root, categories=root / "objects_z.txt", image_size=16,
                                 crop_size=32))
    assert set(from_z.classes) == {"tools", "eatery", "wearables"}
    from_ids = load_data(data_spec("cornell", data_dir=root, image_size=16, crop_size=32, split="object-wise"))
    # no categories file: the object id (here each image is its own object) is the category
    assert from_ids.train_categories == from_ids.train.sample_ids
    assert from_ids.test.sample_ids == ["pcd0109"]
    with pytest.raises(ValueError, match="unknown format"):
        bad = root / "cats.json"
        bad.write_text("{}")
        load_data(data_spec("cornell", data_dir=root, categories=bad, image_size=16, crop_size=32))
    with pytest.raises(FileNotFoundError, match="missing.csv"):
        load_data(data_spec("cornell", data_dir=root, categories=root / "missing.csv", image_size=16, crop_size=32))


def test_load_data_errors_name_the_problem(tmp_path: Path):
    with pytest.raises(ValueError, match="unknown dataset 'coco'"):
        load_data(data_spec("coco"))
    with pytest.raises(ValueError, match="'cornell' needs data_dir"):
        load_data(data_spec("cornell"))
    with pytest.raises(FileNotFoundError, match="nowhere"):
        load_data(data_spec("jacquard", data_dir=tmp_path / "nowhere"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no Cornell images"):
        load_data(data_spec("cornell", data_dir=tmp_path / "empty"))
    with pytest.raises(ValueError, match="unknown split"):
        load_data(data_spec("cornell", data_dir=tmp_path / "empty", split="random"))
    root = _write_cornell(tmp_path / "nocsv", with_csv=False)
    with pytest.raises(FileNotFoundError, match="no categories.csv"):
        load_data(data_spec("synthetic", data_dir=root))


def test_load_real_jacquard_resizes_the_whole_image(jacquard_dir: Path):
    data = load_data(data_spec("jacquard", data_dir=jacquard_dir, image_size=32, test_fraction=0.2))
    assert len(data.train) == 4 and len(data.test) == 1
    np.testing.assert_array_equal(data.test.transforms[0], [0.0, 0.0, 32 / 1024])
    assert data.test.crop_size is None
    assert data.classes == ("1a9fa4c269cfcc1b738e43095496b061",)

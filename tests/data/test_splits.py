"""Train/test splits: disjoint, complete, deterministic, objects never split."""

from __future__ import annotations

import numpy as np
import pytest

from mtf_grasp_app.data.splits import (
    fold_indices,
    image_wise_folds,
    image_wise_split,
    object_wise_folds,
    object_wise_split,
    split_indices,
)


def _check_partition(train: np.ndarray, test: np.ndarray, n: int) -> None:
    assert train.dtype == np.int64 and test.dtype == np.int64
    assert len(np.intersect1d(train, test)) == 0
    np.testing.assert_array_equal(np.sort(np.concatenate([train, test])), np.arange(n))
    assert np.all(np.diff(train) > 0) and np.all(np.diff(test) > 0)


def test_image_wise_split_is_a_seeded_partition():
    train, test = image_wise_split(885, 0.1, seed=0)
    _check_partition(train, test, 885)
    assert len(test) == 88  # round(88.5) with banker's rounding
    again_train, again_test = image_wise_split(885, 0.1, seed=0)
    np.testing.assert_array_equal(again_test, test)
    np.testing.assert_array_equal(again_train, train)
    other_train, other_test = image_wise_split(885, 0.1, seed=1)
    assert not np.array_equal(other_test, test)
    # shuffled: not simply the last images
    assert not np.array_equal(test, np.arange(885 - 88, 885))


def test_image_wise_split_keeps_one_sample_on_each_side():
    train, test = image_wise_split(3, 0.01, seed=5)
    assert len(test) == 1 and len(train) == 2
    train, test = image_wise_split(3, 0.99, seed=5)
    assert len(test) == 2 and len(train) == 1
    with pytest.raises(ValueError, match="at least 2 samples"):
        image_wise_split(1, 0.5, seed=0)
    with pytest.raises(ValueError, match="test_fraction"):
        image_wise_split(10, 0.0, seed=0)
    with pytest.raises(ValueError, match="test_fraction"):
        image_wise_split(10, 1.0, seed=0)


def test_object_wise_split_never_splits_an_object():
    # 2-5 views per object, as in Cornell
    rng = np.random.default_rng(3)
    object_ids = [f"obj{k}" for k in range(60) for _ in range(int(rng.integers(2, 6)))]
    n = len(object_ids)
    train, test = object_wise_split(object_ids, 0.1)
    _check_partition(train, test, n)
    train_objects = {object_ids[i] for i in train}
    test_objects = {object_ids[i] for i in test}
    assert not train_objects & test_objects
    # sequential: the held-out objects are the last ones
    assert test_objects == {f"obj{k}" for k in range(60 - len(test_objects), 60)}
    # as close to the target as whole objects allow (no object has more than 5 views)
    assert abs(len(test) - round(n * 0.1)) <= 2
    np.testing.assert_array_equal(object_wise_split(object_ids, 0.1)[1], test)


def test_object_wise_split_keeps_views_that_are_not_consecutive_together():
    object_ids = ["a", "b", "a", "c", "c", "b", "d"]
    train, test = object_wise_split(object_ids, 0.3)
    _check_partition(train, test, 7)
    # round(2.1) = 2 -> the last object "d" (1 view) is 1 away, "c"+"d" (3 views) also 1: fewer wins
    np.testing.assert_array_equal(test, [6])
    train, test = object_wise_split(object_ids, 0.45)  # target 3 -> "c" and "d"
    np.testing.assert_array_equal(test, [3, 4, 6])


def test_object_wise_split_needs_two_objects():
    with pytest.raises(ValueError, match="at least 2 objects"):
        object_wise_split(["a", "a", "a"], 0.3)


def test_split_indices_dispatches_by_name():
    object_ids = [str(i // 2) for i in range(20)]
    np.testing.assert_array_equal(split_indices("image-wise", object_ids, 0.2, 4)[1], image_wise_split(20, 0.2, 4)[1])
    np.testing.assert_array_equal(split_indices("object-wise", object_ids, 0.2, 4)[1], [16, 17, 18, 19])
    with pytest.raises(ValueError, match="unknown split 'random'"):
        split_indices("random", object_ids, 0.2, 0)


def _check_folds(folds: list[np.ndarray], n: int) -> None:
    """Disjoint, sorted int64 folds that together are range(n): every sample is tested exactly once."""
    assert all(f.dtype == np.int64 and np.all(np.diff(f) > 0) for f in folds)
    np.testing.assert_array_equal(np.sort(np.concatenate(folds)), np.arange(n))


def test_image_wise_folds_are_a_seeded_partition_of_near_equal_folds():
    folds = image_wise_folds(23, 5, seed=3)
    _check_folds(folds, 23)
    assert sorted(len(f) for f in folds) == [4, 4, 5, 5, 5]
    assert [f.tolist() for f in image_wise_folds(23, 5, seed=3)] == [f.tolist() for f in folds]
    assert [f.tolist() for f in image_wise_folds(23, 5, seed=4)] != [f.tolist() for f in folds]


def test_object_wise_folds_deal_whole_objects_largest_first():
    object_ids = ["a", "a", "a", "b", "b", "c", "d"]
    for seed in range(5):
        folds = object_wise_folds(object_ids, 2, seed)
        _check_folds(folds, 7)
        objects = [{object_ids[i] for i in f} for f in folds]
        assert not objects[0] & objects[1]  # no object on both sides
        # a (3 views) opens fold 1, b (2) fold 2; the singles c, d then fill the smaller fold first
        assert "a" in objects[0] and "b" in objects[1]
        assert [len(f) for f in folds] == [4, 3]


def test_object_wise_folds_keep_views_that_are_not_consecutive_together():
    object_ids = [str(i % 4) for i in range(12)]  # views of four objects interleaved
    folds = object_wise_folds(object_ids, 4, seed=0)
    _check_folds(folds, 12)
    assert sorted(tuple(object_ids[i] for i in f) for f in folds) == [(str(o),) * 3 for o in range(4)]


def test_folds_need_enough_samples_and_objects():
    with pytest.raises(ValueError, match="at least 2 folds"):
        image_wise_folds(10, 1, seed=0)
    with pytest.raises(ValueError, match="5 folds need at least 5 images, got 4"):
        image_wise_folds(4, 5, seed=0)
    with pytest.raises(ValueError, match="3 folds need at least 3 objects, got 2"):
        object_wise_folds(["a", "a", "b", "b"], 3, seed=0)
    with pytest.raises(ValueError, match="unknown fold-by 'scene'"):
        fold_indices("scene", ["a", "b"], 2, 0)


def test_fold_indices_dispatches_by_name():
    object_ids = [str(i // 2) for i in range(10)]
    assert [f.tolist() for f in fold_indices("image", object_ids, 3, 1)] == [
        f.tolist() for f in image_wise_folds(10, 3, 1)]
    assert [f.tolist() for f in fold_indices("object", object_ids, 3, 1)] == [
        f.tolist() for f in object_wise_folds(object_ids, 3, 1)]

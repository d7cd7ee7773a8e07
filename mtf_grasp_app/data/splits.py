"""Train/test splits, made once on the whole dataset before any partitioning to robots.

* :func:`image_wise_split` — a random subset of images is held out (the usual "image-wise" protocol;
  views of one object can fall on both sides).
* :func:`object_wise_split` — sequential by object: the last objects (in order of first appearance)
  are held out, and an object's views are never split. Consecutive Cornell images are views of one
  object, so this is the "object-wise" protocol.

Both return two sorted ``int64`` index arrays, disjoint and covering ``range(n)``.

For K-fold cross-validation, :func:`fold_indices` cuts ``range(n)`` into K disjoint folds that cover it,
image-wise (:func:`image_wise_folds`, shuffled with the seed) or object-wise (:func:`object_wise_folds`:
every view of one object in one fold).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from mtf_grasp_app.data.specs import SPLITS  # the names split_indices accepts

__all__ = ["image_wise_split", "object_wise_split", "split_indices", "SPLITS", "FOLD_BY", "fold_indices",
           "image_wise_folds", "object_wise_folds"]

#: What :func:`fold_indices` keeps together: nothing (images shuffled) or the views of an object.
FOLD_BY = ("image", "object")


def _check_fraction(test_fraction: float) -> None:
    if not 0.0 < test_fraction < 1.0:
        raise ValueError(f"test_fraction must be in (0, 1), got {test_fraction}")


def _test_count(n: int, test_fraction: float) -> int:
    if n < 2:
        raise ValueError(f"a train/test split needs at least 2 samples, got {n}")
    # At least one sample on each side.
    return min(max(int(round(n * test_fraction)), 1), n - 1)


def image_wise_split(n: int, test_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Hold out a random ``test_fraction`` of ``n`` images.

    Parameters
    ----------
    n : int
        Number of samples.
    test_fraction : float
        Share held out, in ``(0, 1)``; the test count is ``round(n * test_fraction)``, at least 1
        and at most ``n - 1``.
    seed : int
        Seed of the shuffle: the same seed gives the same split.

    Returns
    -------
    tuple of np.ndarray
        ``(train_idx, test_idx)``, each sorted ascending.
    """
    _check_fraction(test_fraction)
    n_test = _test_count(n, test_fraction)
    order = np.random.default_rng(seed).permutation(n)
    return np.sort(order[n_test:]), np.sort(order[:n_test])


def object_wise_split(
    object_ids: Sequence[str], test_fraction: float
) -> tuple[np.ndarray, np.ndarray]:
    """Hold out the last objects, keeping every view of an object on one side.

    Objects are ordered by their first appearance. Whole objects are taken from the end until
    the held-out count is as close as possible to ``round(n * test_fraction)`` (at least one
    object held out and at least one kept).

    Parameters
    ----------
    object_ids : sequence of str
        Object of each sample.
    test_fraction : float
        Target share held out, in ``(0, 1)``.

    Returns
    -------
    tuple of np.ndarray
        ``(train_idx, test_idx)``, each sorted ascending.
    """
    _check_fraction(test_fraction)
    n = len(object_ids)
    target = _test_count(n, test_fraction)
    views: dict[str, list[int]] = {}
    for index, obj in enumerate(object_ids):
        views.setdefault(str(obj), []).append(index)
    if len(views) < 2:
        raise ValueError(f"an object-wise split needs at least 2 objects, got {len(views)}")
    objects = list(views)  # first-appearance order (dicts keep insertion order)

    # Held-out counts for the last 1 .. len-1 objects; pick the one closest to the target
    # (ties: fewer test samples).
    sizes = np.cumsum([len(views[o]) for o in reversed(objects)])[:-1]
    n_objects = int(np.argmin(np.abs(sizes - target))) + 1
    held_out = set(objects[-n_objects:])
    test = np.array(sorted(i for o in held_out for i in views[o]), dtype=np.int64)
    train = np.array(sorted(i for o in objects if o not in held_out for i in views[o]), dtype=np.int64)
    return train, test


def split_indices(
    split: str, object_ids: Sequence[str], test_fraction: float, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """Dispatch on a split name from :data:`SPLITS`."""
    if split == "image-wise":
        return image_wise_split(len(object_ids), test_fraction, seed)
    if split == "object-wise":
        return object_wise_split(object_ids, test_fraction)
    raise ValueError(f"unknown split {split!r}; expected one of {SPLITS}")


def _check_folds(folds: int, units: int, what: str) -> None:
    if isinstance(folds, bool) or not isinstance(folds, int) or folds < 2:
        raise ValueError(f"cross-validation needs at least 2 folds, got {folds!r}")
    if folds > units:
        raise ValueError(f"{folds} folds need at least {folds} {what}, got {units}")


def image_wise_folds(n: int, folds: int, seed: int) -> list[np.ndarray]:
    """Cut a seeded shuffle of ``range(n)`` into ``folds`` folds whose sizes differ by at most one.

    Returns
    -------
    list of np.ndarray
        One sorted ``int64`` index array per fold; disjoint, together ``range(n)``.
    """
    _check_folds(folds, n, "images")
    order = np.random.default_rng(seed).permutation(n)
    return [np.sort(part).astype(np.int64) for part in np.array_split(order, folds)]


def object_wise_folds(object_ids: Sequence[str], folds: int, seed: int) -> list[np.ndarray]:
    """Deal whole objects to ``folds`` folds, every view of one object in the same fold.

    Objects are shuffled with ``seed``, then taken largest first (ties in shuffled order), each into
    the fold with the fewest images so far (ties: the lowest fold), so fold sizes stay close.

    Returns
    -------
    list of np.ndarray
        One sorted ``int64`` index array per fold; disjoint, together ``range(len(object_ids))``.
    """
    views: dict[str, list[int]] = {}
    for index, obj in enumerate(object_ids):
        views.setdefault(str(obj), []).append(index)
    _check_folds(folds, len(views), "objects")
    objects = [list(views)[i] for i in np.random.default_rng(seed).permutation(len(views))]
    objects.sort(key=lambda obj: -len(views[obj]))  # stable: the shuffle breaks ties
    members: list[list[int]] = [[] for _ in range(folds)]
    for obj in objects:
        smallest = min(range(folds), key=lambda fold: (len(members[fold]), fold))
        members[smallest] += views[obj]
    return [np.array(sorted(part), dtype=np.int64) for part in members]


def fold_indices(fold_by: str, object_ids: Sequence[str], folds: int, seed: int) -> list[np.ndarray]:
    """The folds of ``len(object_ids)`` samples by a name from :data:`FOLD_BY`."""
    if fold_by == "image":
        return image_wise_folds(len(object_ids), folds, seed)
    if fold_by == "object":
        return object_wise_folds(object_ids, folds, seed)
    raise ValueError(f"unknown fold-by {fold_by!r}; expected one of {FOLD_BY}")

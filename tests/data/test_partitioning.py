"""Partitioners: exact counts on hand-made class lists, determinism and coverage."""

from __future__ import annotations

import pytest

from mtf_grasp_app.data.partitioning import class_counts, format_partition_table, partition

LABELS = ["A"] * 10 + ["B"] * 6


def counts(parts, labels=LABELS, classes=("A", "B")):
    return [class_counts(labels, p, classes) for p in parts]


def covers_once(parts, n):
    flat = sorted(i for p in parts for i in p)
    return flat == list(range(n))


def test_docstring_example_quantity():
    parts = partition(LABELS, 4, "quantity", beta=0.7, num_top=2, seed=3)
    assert counts(parts) == [[4, 2], [3, 2], [2, 1], [1, 1]]
    assert covers_once(parts, len(LABELS))


def test_quantity_beta_08_top_share():
    labels = ["c0"] * 50 + ["c1"] * 30 + ["c2"] * 20
    parts = partition(labels, 7, "quantity", beta=0.8, num_top=2, seed=0)
    top = sum(len(p) for p in parts[:2])
    assert top == 40 + 24 + 16
    assert covers_once(parts, 100)
    # each class's 1 - beta is spread over the 5 low-level robots
    assert [sum(c) for c in zip(*counts(parts[2:], labels, ["c0", "c1", "c2"]), strict=False)] == [10, 6, 4]


def test_docstring_example_class():
    parts = partition(LABELS, 4, "class", alpha=0.25, seed=1)
    assert counts(parts) == [[8, 0], [1, 4], [1, 1], [0, 1]]


def test_class_alpha_zero_puts_each_class_on_one_robot():
    labels = [c for c in "ABC" for _ in range(5)]
    parts = partition(labels, 3, "class", alpha=0.0)
    assert counts(parts, labels, "ABC") == [[5, 0, 0], [0, 5, 0], [0, 0, 5]]


def test_class_alpha_zero_with_more_robots_than_classes_is_a_clear_error():
    labels = [c for c in "AB" for _ in range(5)]
    with pytest.raises(ValueError, match=r"robots \[2\] receive no samples"):
        partition(labels, 3, "class", alpha=0.0)


def test_iid_even_and_deterministic():
    labels = ["A"] * 30 + ["B"] * 40
    a = partition(labels, 7, "iid", seed=5)
    b = partition(labels, 7, "iid", seed=5)
    c = partition(labels, 7, "iid", seed=6)
    assert a == b and a != c
    assert [len(p) for p in a] == [10] * 7
    assert covers_once(a, 70)


@pytest.mark.parametrize("method", ["iid", "quantity", "class"])
def test_union_is_the_training_set(method):
    labels = [f"c{i % 7}" for i in range(885)]
    parts = partition(labels, 7, method, beta=0.6, alpha=0.1, seed=2)
    assert covers_once(parts, 885)


@pytest.mark.parametrize("kwargs,match", [
    ({"method": "quantity", "beta": 1.5}, "beta"),
    ({"method": "class", "alpha": -0.1}, "alpha"),
    ({"method": "dirichlet"}, "partitioning"),
    ({"method": "quantity", "num_top": 7}, "num-top"),
])
def test_invalid_parameters(kwargs, match):
    with pytest.raises(ValueError, match=match):
        partition(LABELS, 7, **kwargs)


def test_table():
    parts = partition(LABELS, 4, "quantity", beta=0.7, num_top=2, seed=3)
    table = format_partition_table(LABELS, parts, ["A", "B"])
    assert table.splitlines()[1].split() == ["R1", "4", "2", "6"]
    assert table.splitlines()[-1].split() == ["total", "10", "6", "16"]

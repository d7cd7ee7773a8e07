"""Partitioning a fleet: many more robots than classes, few samples per robot, short errors."""

from __future__ import annotations

import pytest

from mtf_grasp_app.data.categories import PAPER_CLASSES
from mtf_grasp_app.data.partitioning import partition
from mtf_grasp_app.data.synthetic import class_counts_for_images


def fleet_labels(num_images: int, train_share: float = 0.9) -> list[str]:
    """Training labels of a synthetic set of ``num_images`` (the paper's proportions)."""
    counts = class_counts_for_images(num_images)
    return [c for c, n in zip(PAPER_CLASSES, counts, strict=True) for _ in range(int(n * train_share))]


@pytest.mark.parametrize("method", ["quantity", "class"])
def test_a_thousand_robots_each_get_samples_when_the_data_suffices(method: str) -> None:
    labels = fleet_labels(9900)  # 8 906 samples: ~9 per robot
    parts = partition(labels, 1000, method, beta=0.5, alpha=0.5, num_top=100, classes=PAPER_CLASSES, seed=0)
    sizes = [len(p) for p in parts]
    assert min(sizes) >= 1 and sum(sizes) == len(labels)
    assert sorted(i for p in parts for i in p) == list(range(len(labels)))
    if method == "quantity":
        # the j robots still hold the beta share, the others the rest
        assert abs(sum(sizes[:100]) - 0.5 * len(labels)) <= 7


def test_class_deals_start_around_the_fleet_not_at_its_first_robots() -> None:
    # 30 low-level robots, 7 classes of 10 samples each in the low share: were every class's deal
    # to start within the first 7 robots, robots 17..29 would get nothing; the starts spread
    # 30 // 7 = 4 robots apart, so every robot gets a sample
    labels = [c for c in PAPER_CLASSES for _ in range(20)]
    parts = partition(labels, 32, "quantity", beta=0.5, num_top=2, classes=PAPER_CLASSES, seed=0)
    low = [len(p) for p in parts[2:]]
    assert min(low) >= 1 and sum(low) == 70
    for k, c in enumerate(PAPER_CLASSES):
        holders = {i for i, p in enumerate(parts[2:]) if any(labels[s] == c for s in p)}
        assert holders == {(4 * k + i) % 30 for i in range(10)}


def test_paper_sized_runs_keep_their_partition() -> None:
    # fewer than 2C robots per deal: class k starts at robot k, as before the fleet change
    labels = [c for c in PAPER_CLASSES for _ in range(6)]
    parts = partition(labels, 7, "quantity", beta=0.5, num_top=2, classes=PAPER_CLASSES, seed=0)
    # per class 3 samples on the 2 top robots, 3 over the 5 low ones from low robot k mod 5 on
    for k, c in enumerate(PAPER_CLASSES):
        holders = {r - 2 for r, p in enumerate(parts[2:], start=2) if any(labels[s] == c for s in p)}
        assert holders == {(k + i) % 5 for i in range(3)}


def test_too_many_robots_is_a_short_error() -> None:
    labels = fleet_labels(885)  # 793 samples
    with pytest.raises(ValueError) as caught:
        partition(labels, 1000, "iid", seed=0)
    message = str(caught.value)
    assert message.startswith("207 robots [793, 794, 795, 796, 797, …] receive no samples")
    assert len(message) < 300

"""Splitting the training set over robots: IID, quantity skew (beta) and class non-IID (alpha).

Every partitioner takes the class label of each training sample and returns, per robot, the
indices of its samples. Each sample lands on exactly one robot; results depend only on the labels,
the parameters and the seed. "Divided among k robots" means split as evenly as possible, with the
robot that receives the one extra sample rotating from class to class: class c's deal starts
``c * max(1, k // C)`` robots along (C classes): at robot c while there are fewer than 2C robots,
spread evenly around a fleet of many robots.

Worked example (n = 4 robots, j = 2, 10 samples of class A and 6 of class B):

* ``quantity`` with beta = 0.7: A puts round(0.7 * 10) = 7 samples on R1, R2 (4 + 3) and 3 on R3,
  R4 (2 + 1); B puts round(0.7 * 6) = 4 on R1, R2 (2 + 2) and 2 on R3, R4 (1 + 1).
* ``class`` with alpha = 0.25: A (class 0) puts round(0.75 * 10) = 8 samples on R1 and 2 on R2,
  R3, R4 (1 + 1 + 0); B (class 1) puts round(0.75 * 6) = 4 on R2 and 2 on R3, R4, R1
  (1 + 1 + 0). With alpha = 0 every class lives on one robot only.

(``round`` is Python's: halves go to the even neighbour.)
* ``iid``: all 16 samples shuffled and dealt out 4 + 4 + 4 + 4.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mtf_grasp_app.data.loading import DataSplits
from mtf_grasp_app.data.specs import PARTITIONINGS, PartitionSpec

__all__ = ["PARTITIONINGS", "PartitionSpec", "RobotShare", "partition", "shares", "class_counts",
           "format_partition_table"]


@dataclass(frozen=True)
class RobotShare:
    """One robot's part of the training set."""

    rows: tuple[int, ...]  # rows of DataSplits.train
    class_counts: tuple[int, ...]  # samples per class, in DataSplits.classes order


def shares(data: DataSplits, spec: PartitionSpec, num_robots: int) -> list[RobotShare]:
    """Every robot's share of ``data.train``: the one call behind robots, ``partition`` and ``report``."""
    labels = data.train_categories
    parts = partition(labels, num_robots, spec.method, beta=spec.beta, alpha=spec.alpha,
                      num_top=spec.num_top, classes=data.classes, seed=spec.seed)
    return [RobotShare(tuple(rows), tuple(class_counts(labels, rows, data.classes))) for rows in parts]


def _deal(indices: np.ndarray, robots: Sequence[int], start: int, out: list[list[int]]) -> None:
    """Split ``indices`` as evenly as possible over ``robots``.

    The robots rotated by ``start`` get the extra samples first.
    """
    if not robots or len(indices) == 0:
        return
    k = len(robots)
    rotated = [robots[(start + i) % k] for i in range(k)]
    for robot, chunk in zip(rotated, np.array_split(indices, k), strict=True):
        out[robot].extend(int(i) for i in chunk)


def partition(
    labels: Sequence[str],
    num_robots: int,
    method: str = "iid",
    *,
    beta: float = 0.5,
    alpha: float = 0.5,
    num_top: int = 2,
    classes: Sequence[str] | None = None,
    seed: int = 0,
) -> list[list[int]]:
    """Assign every training sample to one robot.

    Parameters
    ----------
    labels : sequence of str
        Class of each training sample.
    num_robots : int
        ``n``.
    method : {"iid", "quantity", "class"}
        Partitioner (see the module docstring).
    beta : float
        Quantity skew: share of every class that goes to the ``num_top`` robots R1..Rj meant to
        become top-level (paper Sec. VI-A). ``beta = j / n`` is no skew.
    alpha : float
        Class non-IID: share of every class spread over the robots other than its own; the
        remaining ``1 - alpha`` goes to one robot, classes assigned round-robin (paper Sec. VI-B).
    num_top : int
        ``j``, for ``quantity``.
    classes : sequence of str, optional
        Class order (round-robin order for ``class``); default: sorted labels.
    seed : int
        Shuffles samples within each class before dealing.

    Returns
    -------
    list of list of int
        ``parts[r]`` holds the sorted sample indices of robot ``r``.

    Raises
    ------
    ValueError
        Invalid parameters, or a robot left without samples (naming it and what to change).
    """
    if method not in PARTITIONINGS:
        raise ValueError(f"partitioning must be one of {PARTITIONINGS}, got {method!r}")
    if num_robots < 1:
        raise ValueError(f"the number of robots must be >= 1, got {num_robots}")
    if not 0.0 <= beta <= 1.0:
        raise ValueError(f"beta must be in [0, 1], got {beta}")
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    if method == "quantity" and not 1 <= num_top < num_robots:
        raise ValueError(f"num-top must be in [1, {num_robots - 1}] for quantity skew, got {num_top}")
    labels = list(labels)
    order = list(classes) if classes is not None else sorted(set(labels))
    unknown = sorted(set(labels) - set(order))
    if unknown:
        raise ValueError(f"labels {unknown[:5]} are not among the classes {order}")
    rng = np.random.default_rng(seed)
    parts: list[list[int]] = [[] for _ in range(num_robots)]
    robots = list(range(num_robots))
    if method == "iid":
        _deal(rng.permutation(len(labels)), robots, 0, parts)
    else:
        by_class = {c: np.flatnonzero(np.array(labels, dtype=object) == c) for c in order}
        for k, c in enumerate(order):
            members = rng.permutation(by_class[c])
            if method == "quantity":
                cut = int(round(beta * len(members)))
                top, low = robots[:num_top], robots[num_top:]
                _deal(members[:cut], top, _deal_start(k, len(top), len(order)), parts)
                _deal(members[cut:], low, _deal_start(k, len(low), len(order)), parts)
            else:
                owner = k % num_robots
                cut = int(round((1.0 - alpha) * len(members)))
                parts[owner].extend(int(i) for i in members[:cut])
                others = [r for r in robots if r != owner]
                _deal(members[cut:], others, _deal_start(k, len(others), len(order)), parts)
    empty = [r for r, p in enumerate(parts) if not p]
    if empty:
        raise ValueError(
            f"{_robot_list(empty)} receive no samples under partitioning={method!r} "
            f"(n={num_robots}, {len(labels)} samples, {len(order)} classes, beta={beta}, alpha={alpha}): "
            "use fewer robots, more data, or a larger alpha / a beta further from 0 and 1"
        )
    return [sorted(p) for p in parts]


def _deal_start(class_index: int, num_robots: int, num_classes: int) -> int:
    """Where class ``class_index``'s deal over ``num_robots`` robots starts (before the modulo).

    Class k starts k * max(1, n // C) robots along: with fewer than twice as many robots as
    classes that is robot k (the rule of the paper-sized runs, whose numbers it keeps), and with
    many robots the C classes' starts spread evenly around them. Were every class to start within
    the first C robots, a class with fewer samples than robots would give all of its samples to
    the same first robots, and the robots at the end would receive nothing from any class although
    the data would suffice.
    """
    return class_index * max(1, num_robots // max(1, num_classes))


def _robot_list(robots: Sequence[int], shown: int = 5) -> str:
    """``robots [2, 3, 4]`` or, for a long list, its count and first ids: ``900 robots [2, 3, …]``."""
    if len(robots) <= shown:
        return f"robots {list(robots)}"
    first = ", ".join(str(r) for r in robots[:shown])
    return f"{len(robots)} robots [{first}, …]"


def class_counts(labels: Sequence[str], indices: Sequence[int], classes: Sequence[str]) -> list[int]:
    """Samples per class among ``indices`` (in ``classes`` order)."""
    position = {c: i for i, c in enumerate(classes)}
    counts = [0] * len(classes)
    for i in indices:
        counts[position[labels[i]]] += 1
    return counts


def format_partition_table(labels: Sequence[str], parts: Sequence[Sequence[int]], classes: Sequence[str]) -> str:
    """A robot x class table of sample counts (the paper's Fig. 3), with row and column totals."""
    width = max(8, *(len(c) for c in classes)) if classes else 8
    header = "robot".ljust(7) + "".join(c[:width].rjust(width + 1) for c in classes) + "total".rjust(8)
    lines = [header]
    totals = [0] * len(classes)
    for r, part in enumerate(parts):
        counts = class_counts(labels, part, classes)
        totals = [a + b for a, b in zip(totals, counts, strict=True)]
        lines.append(f"R{r + 1}".ljust(7) + "".join(str(n).rjust(width + 1) for n in counts) + str(len(part)).rjust(8))
    lines.append("total".ljust(7) + "".join(str(n).rjust(width + 1) for n in totals) + str(sum(totals)).rjust(8))
    return "\n".join(lines)

"""Robot ranking of MTF-Grasp: data scores, importance, top-level selection and groups.

Each robot reports two scalars, never its class histogram:

* ``DDS_r = sum_c |D_c^r| / max_c |D_c^r|`` (data distribution score, computed on the robot by
  :func:`data_distribution_score`; 0 for a robot without data), and
* ``|D^r|``, its number of training samples.

The server derives ``DQS_r = |D^r| / max_r |D^r|`` and ``IS_r = lambda_DDS * DDS_r +
lambda_DQS * DQS_r``, takes the ``j`` robots of highest importance as top-level robots and gives
every other robot to exactly one of them. A top-level robot belongs to its own group.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from enum import StrEnum
from logging import INFO, WARNING
from typing import Any

from flwr.common import log

__all__ = [
    "RobotReport",
    "RankedRobot",
    "Ranking",
    "Tier",
    "Grouping",
    "GROUPINGS",
    "data_distribution_score",
    "data_quantity_scores",
    "importance_scores",
    "select_top_level",
    "assign_groups",
    "rank_robots",
    "natural_key",
]



class Grouping(StrEnum):
    """How low-level robots are given to top-level robots (see :func:`assign_groups`)."""

    BALANCED = "balanced"
    ATTRIBUTE = "attribute"


GROUPINGS = tuple(g.value for g in Grouping)


class Tier(StrEnum):
    """A robot's tier after ranking."""

    TOP = "top"
    LOW = "low"


def data_distribution_score(class_counts: Sequence[int] | Mapping[object, int]) -> float:
    """Return ``DDS = sum_c n_c / max_c n_c`` for one robot's per-class sample counts.

    A robot holding all classes equally scores the number of classes; one holding a single class
    scores 1; a robot without data scores 0.

    Parameters
    ----------
    class_counts : sequence or mapping of int
        Samples per class (classes the robot does not hold may be given as 0 or omitted).

    Returns
    -------
    float
        The data distribution score.
    """
    counts = list(class_counts.values() if isinstance(class_counts, Mapping) else class_counts)
    if any(c < 0 for c in counts):
        raise ValueError(f"class counts must be non-negative, got {counts}")
    largest = max(counts, default=0)
    if largest == 0:
        return 0.0
    return float(sum(counts)) / float(largest)


def data_quantity_scores(num_examples: Sequence[int]) -> list[float]:
    """Return ``DQS_r = |D^r| / max_r |D^r|`` for every robot (all 0 if no robot has data)."""
    if any(n < 0 for n in num_examples):
        raise ValueError(f"sample counts must be non-negative, got {list(num_examples)}")
    largest = max(num_examples, default=0)
    if largest == 0:
        return [0.0 for _ in num_examples]
    return [float(n) / float(largest) for n in num_examples]


def importance_scores(
    dds: Sequence[float], dqs: Sequence[float], lambda_dds: float, lambda_dqs: float
) -> list[float]:
    """Return ``IS_r = lambda_dds * DDS_r + lambda_dqs * DQS_r`` for every robot."""
    if len(dds) != len(dqs):
        raise ValueError(f"{len(dds)} DDS values but {len(dqs)} DQS values")
    if lambda_dds < 0 or lambda_dqs < 0 or lambda_dds + lambda_dqs == 0:
        raise ValueError(
            f"lambda-dds ({lambda_dds}) and lambda-dqs ({lambda_dqs}) must be >= 0 and not both 0"
        )
    return [lambda_dds * a + lambda_dqs * b for a, b in zip(dds, dqs, strict=True)]


@dataclass(frozen=True)
class RobotReport:
    """What one robot tells the server before training.

    Attributes
    ----------
    node_id : int
        Flower node id (random; used for routing only, never for ordering).
    key : str
        Stable identifier used to break ties deterministically (e.g. the partition id).
    num_examples : int
        ``|D^r|``, the robot's number of training samples.
    dds : float
        The robot's data distribution score.
    attributes : mapping
        Optional node attributes, e.g. ``{"location": "lab-a"}`` for grouping by co-location.
    """

    node_id: int
    key: str
    num_examples: int
    dds: float
    attributes: Mapping[str, str | int | float | bool] = field(default_factory=dict)


@dataclass(frozen=True)
class RankedRobot:
    """A robot after ranking: its scores, tier and group."""

    node_id: int
    key: str
    num_examples: int
    dds: float
    dqs: float
    importance: float
    rank: int  # 0 = most important
    tier: Tier
    group: int  # node id of the robot's top-level robot (itself when top-level)

    def __post_init__(self) -> None:
        # rows read back from a results file carry the tier as a plain string
        object.__setattr__(self, "tier", Tier(self.tier))


def _row_key(name: str) -> str:
    """Row key of a :class:`RankedRobot` field: ``num_examples`` -> ``num-examples``."""
    return name.replace("_", "-")


def _field_name(key: str) -> str:
    """The inverse of :func:`_row_key`."""
    return key.replace("-", "_")


@dataclass(frozen=True)
class Ranking:
    """The outcome of ranking: every robot's scores and the group of each top-level robot."""

    robots: tuple[RankedRobot, ...]

    @property
    def top_level(self) -> list[RankedRobot]:
        """Top-level robots, most important first."""
        return [r for r in sorted(self.robots, key=lambda r: r.rank) if r.tier == Tier.TOP]

    def members(self, top_node_id: int) -> list[RankedRobot]:
        """Low-level robots of ``top_node_id``'s group (the top-level robot itself excluded)."""
        return [r for r in self.robots if r.group == top_node_id and r.node_id != top_node_id]

    def robot(self, node_id: int) -> RankedRobot:
        """Look up one robot by node id."""
        for r in self.robots:
            if r.node_id == node_id:
                return r
        raise KeyError(f"node {node_id} is not in the ranking")

    def to_rows(self) -> list[dict[str, Any]]:
        """Plain rows (for logs, JSON results and checkpoints), ordered by key, kebab-case keys."""
        return [{_row_key(k): v for k, v in asdict(r).items()}
                for r in sorted(self.robots, key=lambda r: natural_key(r.key))]

    @classmethod
    def from_rows(cls, rows: Sequence[Mapping[str, Any]]) -> Ranking:
        """Rebuild a ranking saved by :meth:`to_rows`."""
        return cls(tuple(RankedRobot(**{_field_name(k): v for k, v in row.items()}) for row in rows))


def natural_key(key: str) -> tuple[int, int | str]:
    """Order ``"2"`` before ``"10"``; non-numeric keys after numeric ones."""
    return (0, int(key)) if key.isdigit() else (1, key)


def select_top_level(
    importance: Sequence[float], num_examples: Sequence[int], keys: Sequence[str], num_top: int
) -> list[int]:
    """Return the indices of the ``num_top`` most important robots, most important first.

    Ties in importance go to the robot with more samples, then to the smaller key, so the choice
    never depends on node ids or arrival order.
    """
    n = len(importance)
    if not 1 <= num_top <= n:
        raise ValueError(f"num-top must be between 1 and the number of robots ({n}), got {num_top}")
    order = sorted(range(n), key=lambda i: (-importance[i], -num_examples[i], natural_key(keys[i])))
    return order[:num_top]


def assign_groups(
    reports: Sequence[RobotReport],
    top_indices: Sequence[int],
    grouping: str = "balanced",
    group_attribute: str | None = None,
) -> list[int]:
    """Give every robot a group: the index (into ``reports``) of its top-level robot.

    Parameters
    ----------
    reports : sequence of RobotReport
        All robots.
    top_indices : sequence of int
        Indices of the top-level robots, most important first.
    grouping : {"balanced", "attribute"}
        ``"balanced"`` (default): low-level robots, largest first, each join the group whose total
        sample count is currently smallest (ties to the more important top-level robot), which
        balances the groups' data. ``"attribute"``: a low-level robot joins the top-level robot
        whose ``attributes[group_attribute]`` equals its own (the paper's geographical
        co-location); robots without a match fall back to the balanced rule.
    group_attribute : str, optional
        Node attribute used by ``grouping="attribute"``.

    Returns
    -------
    list of int
        ``groups[i]`` is the index of robot ``i``'s top-level robot (``i`` itself when top-level).
    """
    if grouping not in GROUPINGS:
        raise ValueError(f"grouping must be one of {GROUPINGS}, got {grouping!r}")
    if grouping == Grouping.ATTRIBUTE and not group_attribute:
        raise ValueError("grouping 'attribute' needs group_attribute (e.g. 'location')")
    groups = [-1] * len(reports)
    totals = {t: reports[t].num_examples for t in top_indices}
    for t in top_indices:
        groups[t] = t
    low = [i for i in range(len(reports)) if groups[i] < 0]
    low.sort(key=lambda i: (-reports[i].num_examples, natural_key(reports[i].key)))
    for i in low:
        target = None
        if grouping == Grouping.ATTRIBUTE:
            value = reports[i].attributes.get(str(group_attribute))
            matches = [t for t in top_indices if reports[t].attributes.get(str(group_attribute)) == value]
            if value is not None and matches:
                target = min(matches, key=lambda t: (totals[t], top_indices.index(t)))
            else:
                log(
                    WARNING,
                    "Robot %s has no top-level robot with %s=%r: grouped by balance instead",
                    reports[i].key,
                    group_attribute,
                    value,
                )
        if target is None:
            target = min(top_indices, key=lambda t: (totals[t], top_indices.index(t)))
        groups[i] = target
        totals[target] += reports[i].num_examples
    return groups


def rank_robots(
    reports: Sequence[RobotReport],
    num_top: int,
    lambda_dds: float = 0.5,
    lambda_dqs: float = 0.5,
    grouping: str = "balanced",
    group_attribute: str | None = None,
) -> Ranking:
    """Score, select and group robots as MTF-Grasp does before its first round.

    Parameters
    ----------
    reports : sequence of RobotReport
        One report per robot (at least two robots).
    num_top : int
        ``j``, the number of top-level robots (``1 <= j <= n``; ``j = n`` makes every robot its
        own group, which with ``e_t = 0`` is plain FedAvg/FedNova).
    lambda_dds, lambda_dqs : float
        Weights of the two scores in the importance score.
    grouping, group_attribute
        See :func:`assign_groups`.

    Returns
    -------
    Ranking
        Every robot with its DQS, importance, rank, tier and group.
    """
    if len({r.node_id for r in reports}) != len(reports):
        raise ValueError("duplicate node ids in robot reports")
    num_examples = [r.num_examples for r in reports]
    dds = [float(r.dds) for r in reports]
    dqs = data_quantity_scores(num_examples)
    importance = importance_scores(dds, dqs, lambda_dds, lambda_dqs)
    keys = [r.key for r in reports]
    top = select_top_level(importance, num_examples, keys, num_top)
    groups = assign_groups(reports, top, grouping, group_attribute)
    order = sorted(range(len(reports)), key=lambda i: (-importance[i], -num_examples[i], natural_key(keys[i])))
    rank_of = {i: rank for rank, i in enumerate(order)}
    robots = tuple(
        RankedRobot(
            node_id=r.node_id,
            key=r.key,
            num_examples=r.num_examples,
            dds=dds[i],
            dqs=dqs[i],
            importance=importance[i],
            rank=rank_of[i],
            tier=Tier.TOP if i in top else Tier.LOW,
            group=reports[groups[i]].node_id,
        )
        for i, r in enumerate(reports)
    )
    for r in reports:
        if r.num_examples == 0:
            log(WARNING, "Robot %s reports no training samples (DDS 0, DQS 0)", r.key)
    log(INFO, "Ranked %d robots: top-level %s", len(reports), [keys[t] for t in top])
    return Ranking(robots)

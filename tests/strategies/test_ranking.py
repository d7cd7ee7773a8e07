"""Exact math of DDS, DQS, IS, top-level selection and group assignment (Prepare / Execute / Assert)."""

from __future__ import annotations

import json

import pytest

from strategies.ranking import (
    Ranking,
    RobotReport,
    Tier,
    assign_groups,
    data_distribution_score,
    data_quantity_scores,
    importance_scores,
    rank_robots,
    select_top_level,
)


def test_paper_example_dds_order():
    # Execute: the paper's example, (3, 100, 2) is far less diverse than (52, 76, 88)
    skewed = data_distribution_score([3, 100, 2])
    diverse = data_distribution_score([52, 76, 88])

    # Assert
    assert skewed == pytest.approx(105 / 100)
    assert diverse == pytest.approx(216 / 88)
    assert skewed < diverse


def test_dds_edge_cases():
    # Execute / Assert
    assert data_distribution_score([]) == 0.0
    assert data_distribution_score([0, 0, 0]) == 0.0
    assert data_distribution_score([7]) == 1.0
    assert data_distribution_score([0, 9, 0]) == 1.0
    assert data_distribution_score({"a": 5, "b": 5, "c": 5}) == 3.0
    with pytest.raises(ValueError):
        data_distribution_score([1, -1])


def test_dqs_and_importance():
    # Execute / Assert
    assert data_quantity_scores([50, 100, 25]) == [0.5, 1.0, 0.25]
    assert data_quantity_scores([0, 0]) == [0.0, 0.0]
    assert importance_scores([2.0, 1.0], [0.5, 1.0], 0.5, 0.5) == [1.25, 1.0]
    assert importance_scores([2.0, 1.0], [0.5, 1.0], 1.0, 0.0) == [2.0, 1.0]
    with pytest.raises(ValueError, match="lambda"):
        importance_scores([1.0], [1.0], 0.0, 0.0)
    with pytest.raises(ValueError, match="lambda"):
        importance_scores([1.0], [1.0], -0.5, 1.0)


def test_top_level_selection_with_ties():
    # Prepare
    importance = [1.0, 2.0, 2.0, 0.5]

    # Execute / Assert
    assert select_top_level(importance, [10, 5, 8, 1], ["0", "1", "2", "3"], 2) == [2, 1]
    # equal importance and size: the smaller key wins, whatever the order of arrival
    assert select_top_level([1.0, 1.0, 1.0], [4, 4, 4], ["2", "10", "1"], 1) == [2]
    with pytest.raises(ValueError, match="num-top"):
        select_top_level([1.0, 2.0], [1, 1], ["0", "1"], 3)


def _reports(sizes, dds, attributes=None):
    return [
        RobotReport(node_id=1000 + i, key=str(i), num_examples=n, dds=d,
                    attributes=(attributes[i] if attributes else {}))
        for i, (n, d) in enumerate(zip(sizes, dds, strict=True))
    ]


def test_balanced_groups():
    # Prepare
    reports = _reports([100, 90, 40, 30, 20, 10], [3, 3, 1, 1, 1, 1])

    # Execute
    groups = assign_groups(reports, [0, 1])

    # Assert: 40 -> 1 (90 < 100); 30 -> 0 (100 < 130); 20 -> 0 (130 = 130: tie to the more
    # important robot 0); 10 -> 1 (130 < 150)
    assert groups == [0, 1, 1, 0, 0, 1]


def test_attribute_groups_and_fallback():
    # Prepare
    attrs = [{"site": "a"}, {"site": "b"}, {"site": "b"}, {"site": "a"}, {"site": "c"}]
    reports = _reports([100, 90, 40, 30, 20], [3, 3, 1, 1, 1], attrs)

    # Execute
    groups = assign_groups(reports, [0, 1], grouping="attribute", group_attribute="site")

    # Assert
    assert groups[:4] == [0, 1, 1, 0]
    # no top-level robot at site c: balanced; both groups hold 130, the tie goes to robot 0
    assert groups[4] == 0


def test_rank_robots_tiers_and_groups():
    # Prepare
    reports = _reports([120, 100, 30, 20, 10], [2.5, 1.0, 3.0, 1.0, 1.0])

    # Execute
    ranking = rank_robots(reports, num_top=2, lambda_dds=0.5, lambda_dqs=0.5)

    # Assert
    by_key = {r.key: r for r in ranking.robots}
    # IS: 0 -> 0.5*2.5+0.5*1 = 1.75; 1 -> 0.5+0.5*100/120; 2 -> 1.5+0.125 = 1.625
    assert by_key["0"].importance == pytest.approx(1.75)
    assert by_key["2"].importance == pytest.approx(1.5 + 0.5 * 30 / 120)
    assert [r.key for r in ranking.top_level] == ["0", "2"]
    assert by_key["1"].tier == Tier.LOW == "low"
    assert by_key["0"].group == by_key["0"].node_id
    # every robot in exactly one group: the groups' samples add up to all samples
    groups = {t.node_id: t.num_examples + sum(m.num_examples for m in ranking.members(t.node_id))
              for t in ranking.top_level}
    assert sum(groups.values()) == 280


def test_ranking_rows_round_trip_through_json():
    # Prepare
    ranking = rank_robots(_reports([120, 100, 30, 20, 10], [2.5, 1.0, 3.0, 1.0, 1.0]), num_top=2)

    # Execute: as a results file stores them
    rows = json.loads(json.dumps(ranking.to_rows()))
    restored = Ranking.from_rows(rows)

    # Assert
    assert list(rows[0]) == ["node-id", "key", "num-examples", "dds", "dqs", "importance", "rank", "tier", "group"]
    assert [row["key"] for row in rows] == ["0", "1", "2", "3", "4"]
    assert restored == Ranking(tuple(sorted(ranking.robots, key=lambda r: int(r.key))))
    assert all(isinstance(r.tier, Tier) for r in restored.robots)

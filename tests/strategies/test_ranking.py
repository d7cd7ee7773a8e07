"""Exact math of DDS, DQS, IS, top-level selection and group assignment."""

from __future__ import annotations

import pytest

from strategies.ranking import (
    RobotReport,
    Ranking,
    assign_groups,
    data_distribution_score,
    data_quantity_scores,
    importance_scores,
    rank_robots,
    select_top_level,
)


def test_paper_example_dds_order():
    # The paper's example: (3, 100, 2) is far less diverse than (52, 76, 88).
    skewed = data_distribution_score([3, 100, 2])
    diverse = data_distribution_score([52, 76, 88])
    assert skewed == pytest.approx(105 / 100)
    assert diverse == pytest.approx(216 / 88)
    assert skewed < diverse


def test_dds_edge_cases():
    assert data_distribution_score([]) == 0.0
    assert data_distribution_score([0, 0, 0]) == 0.0
    assert data_distribution_score([7]) == 1.0
    assert data_distribution_score([0, 9, 0]) == 1.0
    assert data_distribution_score({"a": 5, "b": 5, "c": 5}) == 3.0
    with pytest.raises(ValueError):
        data_distribution_score([1, -1])


def test_dqs_and_importance():
    assert data_quantity_scores([50, 100, 25]) == [0.5, 1.0, 0.25]
    assert data_quantity_scores([0, 0]) == [0.0, 0.0]
    assert importance_scores([2.0, 1.0], [0.5, 1.0], 0.5, 0.5) == [1.25, 1.0]
    assert importance_scores([2.0, 1.0], [0.5, 1.0], 1.0, 0.0) == [2.0, 1.0]
    with pytest.raises(ValueError, match="lambda"):
        importance_scores([1.0], [1.0], 0.0, 0.0)
    with pytest.raises(ValueError, match="lambda"):
        importance_scores([1.0], [1.0], -0.5, 1.0)


def test_top_level_selection_with_ties():
    importance = [1.0, 2.0, 2.0, 0.5]
    assert select_top_level(importance, [10, 5, 8, 1], ["0", "1", "2", "3"], 2) == [2, 1]
    # equal importance and size: the smaller key wins, whatever the order of arrival
    assert select_top_level([1.0, 1.0, 1.0], [4, 4, 4], ["2", "10", "1"], 1) == [2]
    with pytest.raises(ValueError, match="num-top"):
        select_top_level([1.0, 2.0], [1, 1], ["0", "1"], 3)


def _reports(sizes, dds, attributes=None):
    return [
        RobotReport(node_id=1000 + i, key=str(i), num_examples=n, dds=d,
                    attributes=(attributes[i] if attributes else {}))
        for i, (n, d) in enumerate(zip(sizes, dds))
    ]


def test_balanced_groups():
    reports = _reports([100, 90, 40, 30, 20, 10], [3, 3, 1, 1, 1, 1])
    groups = assign_groups(reports, [0, 1])
    # 40 -> 1 (90 < 100); 30 -> 0 (100 < 130); 20 -> 0 (130 = 130: tie to the more important
    # robot 0); 10 -> 1 (130 < 150)
    assert groups == [0, 1, 1, 0, 0, 1]


def test_attribute_groups_and_fallback():
    attrs = [{"site": "a"}, {"site": "b"}, {"site": "b"}, {"site": "a"}, {"site": "c"}]
    reports = _reports([100, 90, 40, 30, 20], [3, 3, 1, 1, 1], attrs)
    groups = assign_groups(reports, [0, 1], grouping="attribute", group_attribute="site")
    assert groups[:4] == [0, 1, 1, 0]
    # no top-level robot at site c: balanced; both groups hold 130, the tie goes to robot 0
    assert groups[4] == 0


def test_rank_robots_tiers_groups_and_round_trip():
    reports = _reports([120, 100, 30, 20, 10], [2.5, 1.0, 3.0, 1.0, 1.0])
    ranking = rank_robots(reports, num_top=2, lambda_dds=0.5, lambda_dqs=0.5)
    by_key = {r.key: r for r in ranking.robots}
    # IS: 0 -> 0.5*2.5+0.5*1 = 1.75; 1 -> 0.5+0.5*100/120; 2 -> 1.5+0.125 = 1.625
    assert by_key["0"].importance == pytest.approx(1.75)
    assert by_key["2"].importance == pytest.approx(1.5 + 0.5 * 30 / 120)
    assert [r.key for r in ranking.top_level] == ["0", "2"]
    assert by_key["1"].tier == "low"
    assert by_key["0"].group == by_key["0"].node_id
    assert sum(ranking.group_size(t.node_id) for t in ranking.top_level) == 280
    assert Ranking.from_rows(ranking.to_rows()) == Ranking(tuple(sorted(ranking.robots, key=lambda r: int(r.key))))

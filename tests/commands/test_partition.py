"""`mtf-grasp partition`: the robot x class table, the ranking, and the per-robot folders."""

from __future__ import annotations

import json

import pytest

from mtf_grasp_app.commands import main
from mtf_grasp_app.commands.partition import compute_partition, format_ranking, ranking_rows, write_robot_folders
from mtf_grasp_app.data.categories import read_categories_csv
from mtf_grasp_app.data.loading import clear_loaded, load_data
from mtf_grasp_app.data.partitioning import format_partition_table, partition
from mtf_grasp_app.settings import load_settings
from tests.helpers import data_spec


def test_ranking_rows_by_hand():
    # the partitioning docstring's quantity example: R1 [4, 2], R2 [3, 2], R3 [2, 1], R4 [1, 1]
    rows = ranking_rows([[4, 2], [3, 2], [2, 1], [1, 1]], num_top=2)
    assert [r["samples"] for r in rows] == [6, 5, 3, 2]
    assert [r["dds"] for r in rows] == pytest.approx([6 / 4, 5 / 3, 3 / 2, 2 / 1])
    assert [r["dqs"] for r in rows] == pytest.approx([1.0, 5 / 6, 3 / 6, 2 / 6])
    assert [r["importance"] for r in rows] == pytest.approx([1.25, 0.5 * (5 / 3 + 5 / 6), 1.0, 0.5 * (2 + 1 / 3)])
    assert [r["rank"] for r in rows] == [1, 2, 4, 3]
    assert [r["tier"] for r in rows] == ["top", "top", "low", "low"]
    # low-level robots, largest first, join the group with fewer samples: R3 -> R2 (5 < 6), R4 -> R1
    assert [r["group"] for r in rows] == ["R1", "R2", "R2", "R1"]
    text = format_ranking(rows).splitlines()
    assert text[1].split() == ["R1", "6", "1.500", "1.000", "1.250", "1", "top", "R1"]


def test_ranking_rows_lambdas_change_the_top_level():
    counts = [[10, 0], [3, 3], [1, 1]]  # R1: many samples, one class; R2: balanced
    assert [r["tier"] for r in ranking_rows(counts, num_top=1, lambda_dds=1.0, lambda_dqs=0.0)] == ["low", "top", "low"]
    assert [r["tier"] for r in ranking_rows(counts, num_top=1, lambda_dds=0.0, lambda_dqs=1.0)] == ["top", "low", "low"]


@pytest.fixture()
def tiny_view(tiny_synthetic):
    clear_loaded()
    settings = load_settings({"partitioning": "quantity", "beta": 0.5, "num-top": 2, "seed": 0,
                              "data-dir": str(tiny_synthetic), "image-size": 32})
    return compute_partition(settings, 4)


def test_compute_partition_matches_the_robots_view(tiny_view, tiny_synthetic):
    data = load_data(data_spec("synthetic", tiny_synthetic, image_size=32, seed=0))
    assert tiny_view.labels == data.train_categories
    assert tiny_view.parts == partition(data.train_categories, 4, "quantity", beta=0.5, num_top=2,
                                        classes=data.classes, seed=0)
    assert sorted(i for p in tiny_view.parts for i in p) == list(range(len(data.train)))
    assert tiny_view.test_ids == data.test.sample_ids


def test_command_prints_table_and_ranking(tiny_view, tiny_synthetic, capsys):
    code = main(["partition", "--partitioning", "quantity", "--beta", "0.5", "--num-robots", "4",
                 "--data-dir", str(tiny_synthetic), "--image-size", "32"])
    assert code == 0
    out = capsys.readouterr().out
    assert format_partition_table(tiny_view.labels, tiny_view.parts, tiny_view.classes) in out
    assert format_ranking(ranking_rows(tiny_view.class_counts, 2)) in out
    assert f"{len(tiny_view.labels)} training samples, {len(tiny_view.test_ids)} test samples" in out


def test_out_folders_read_back(tiny_view, tmp_path):
    out = tmp_path / "robots"
    folders = write_robot_folders(tiny_view, out)
    assert [f.name for f in folders] == ["robot-1", "robot-2", "robot-3", "robot-4"]
    for folder, part in zip(folders, tiny_view.parts, strict=True):
        expected = {tiny_view.train_ids[i]: tiny_view.labels[i] for i in part}
        assert read_categories_csv(folder / "categories.csv") == expected
        images = sorted(folder.rglob("pcd*r.png"))
        assert all(p.is_symlink() for p in images)
        assert {p.name[:-5] for p in images} == set(expected)
        clear_loaded()
        data = load_data(data_spec("synthetic", folder, image_size=32, seed=0))  # what a SuperNode does
        assert sorted(data.train.sample_ids + data.test.sample_ids) == sorted(expected)
        assert sorted(data.train_categories + list(data.test.categories)) == sorted(expected.values())
    clear_loaded()
    test = load_data(data_spec("synthetic", out / "test", image_size=32, seed=0))
    assert sorted(test.train.sample_ids + test.test.sample_ids) == sorted(tiny_view.test_ids)
    manifest = json.loads((out / "partition.json").read_text())
    assert manifest["robots"]["robot-2"] == [tiny_view.train_ids[i] for i in tiny_view.parts[1]]
    assert manifest["test"] == tiny_view.test_ids
    with pytest.raises(FileExistsError, match="not empty"):
        write_robot_folders(tiny_view, out)


def test_out_with_copies_and_the_command(tiny_synthetic, tmp_path, capsys):
    out = tmp_path / "copies"
    code = main(["partition", "--partitioning", "class", "--alpha", "0.5", "--num-robots", "3", "--copy",
                 "--data-dir", str(tiny_synthetic), "--image-size", "32", "--out", str(out)])
    assert code == 0
    assert "wrote 3 robot folders and test/" in capsys.readouterr().out
    images = list((out / "robot-1").rglob("pcd*r.png"))
    assert images and not any(p.is_symlink() for p in images)
    assert (out / "robot-1" / "z.txt").is_file()  # object ids travel with the images

"""Object classes: categories CSV, Cornell z.txt, keyword table, assignment to records."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mtf_grasp_app.data.categories import (
    OTHERS,
    PAPER_CLASS_COUNTS,
    PAPER_CLASSES,
    assign_categories,
    categories_from_z_txt,
    class_count_table,
    classify_description,
    count_classes,
    object_ids_from_z_txt,
    read_categories_csv,
    read_cornell_z_txt,
    write_categories_csv,
)
from mtf_grasp_app.data.samples import SampleFiles


def _record(sample_id: str) -> SampleFiles:
    return SampleFiles(sample_id, Path(f"{sample_id}r.png"), None, np.zeros((1, 4, 2), np.float32), sample_id)


def test_paper_classes() -> None:
    assert len(PAPER_CLASSES) == 7 and len(PAPER_CLASS_COUNTS) == 7
    assert sum(PAPER_CLASS_COUNTS) == 885
    assert dict(zip(PAPER_CLASSES, PAPER_CLASS_COUNTS, strict=True))["tools"] == 187


@pytest.mark.parametrize(
    ("description", "expected"),
    [
        ("shoe", "wearables"),
        ("Sunglasses", "wearables"),
        ("baseball_cap", "wearables"),
        ("red stapler", "tools"),
        ("Screwdriver", "tools"),
        ("scissors", "tools"),
        ("water bottle", "bottles and boxes"),
        ("WaterBottle", "bottles and boxes"),
        ("waterbottle", "bottles and boxes"),
        ("cereal boxes", "bottles and boxes"),
        ("soda can", "bottles and boxes"),
        ("coffee mug", "kitchen items"),
        ("glass", "kitchen items"),
        ("frying pan", "kitchen items"),
        ("soap bar", "bathroom items"),
        ("toothbrush", "bathroom items"),
        ("toothpaste tube", "bathroom items"),
        ("Apple", "eatery"),
        ("bananas", "eatery"),
        ("strawberries", "eatery"),
        ("stuffed toy", OTHERS),
        ("rock", OTHERS),
        ("", OTHERS),
    ],
)
def test_classify_description(description: str, expected: str) -> None:
    assert classify_description(description) == expected


def test_head_noun_decides() -> None:
    # The right-most keyword is the head noun: a shoe box is a box, a box of shoes... is still a box.
    assert classify_description("shoe box") == "bottles and boxes"
    assert classify_description("bottle brush") == "bathroom items"


def test_read_z_txt(tmp_path: Path) -> None:
    path = tmp_path / "z.txt"
    path.write_bytes(
        b"0100 0 black shoe 2\r\n0100 0 black shoe 2 \r\n101 0 black shoe 2\r\n\r\n"
        b"pcd0102 1 Apple 5\r\n0103 2 soap_bar pcdb_0007\r\n"
    )
    entries = read_cornell_z_txt(path)
    assert list(entries) == ["pcd0100", "pcd0101", "pcd0102", "pcd0103"]
    assert entries["pcd0100"].description == "black shoe"
    assert entries["pcd0100"].background_id == "2"
    assert entries["pcd0100"].line_number == 1
    assert entries["pcd0103"].background_id == "pcdb_0007"
    assert object_ids_from_z_txt(path) == {"pcd0100": "0", "pcd0101": "0", "pcd0102": "1", "pcd0103": "2"}
    assert categories_from_z_txt(path) == {
        "pcd0100": "wearables",
        "pcd0101": "wearables",
        "pcd0102": "eatery",
        "pcd0103": "bathroom items",
    }


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("0100 0 shoe\n", r"z\.txt:1: expected '<image id> <object id>"),
        ("0100 0 shoe 2\nabc 0 shoe 2\n", r"z\.txt:2: the image id \(field 1\) is not a number"),
        ("0100 x shoe 2\n", r"z\.txt:1: the object id \(field 2\) is not a non-negative integer"),
        ("0100 0 shoe 2\n\n0100 3 shoe 2\n", r"z\.txt:3: this line gives its image another object id than line 1 does"),
    ],
)
def test_malformed_z_txt(tmp_path: Path, content: str, message: str) -> None:
    path = tmp_path / "z.txt"
    path.write_text(content)
    with pytest.raises(ValueError, match=message):
        read_cornell_z_txt(path)


def test_read_categories_csv(tmp_path: Path) -> None:
    path = tmp_path / "categories.csv"
    path.write_bytes(b"\xef\xbb\xbfsample_id,category\r\npcd0100, tools \r\n\r\npcd0101,\"bottles and boxes\"\r\n")
    assert read_categories_csv(path) == {"pcd0100": "tools", "pcd0101": "bottles and boxes"}
    assert read_categories_csv(path, allowed_classes=PAPER_CLASSES) == {
        "pcd0100": "tools",
        "pcd0101": "bottles and boxes",
    }


def test_categories_csv_round_trip(tmp_path: Path) -> None:
    mapping = {"pcd0100": "tools", "pcd0101": "kitchen items", "3_abc": "others"}
    write_categories_csv(tmp_path / "c.csv", mapping)
    assert (tmp_path / "c.csv").read_text().splitlines()[0] == "sample_id,category"
    assert read_categories_csv(tmp_path / "c.csv") == mapping


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("id,category\npcd0100,tools\n", r"cats\.csv:1: the first line must be the header 'sample_id,category'"),
        (
            "sample_id,category\npcd0100,tools\npcd0100,eatery\n",
            r"cats\.csv:3: duplicate sample_id \(first on line 2\)",
        ),
        ("sample_id,category\npcd0100,\n", r"cats\.csv:2: empty category"),
        ("sample_id,category\n,tools\n", r"cats\.csv:2: empty sample_id"),
        ("sample_id,category\npcd0100,tools,x\n", r"cats\.csv:2: expected 2 fields"),
        ("", r"cats\.csv: empty file"),
    ],
)
def test_malformed_categories_csv(tmp_path: Path, content: str, message: str) -> None:
    path = tmp_path / "cats.csv"
    path.write_text(content)
    with pytest.raises(ValueError, match=message):
        read_categories_csv(path)


def test_categories_csv_unknown_class(tmp_path: Path) -> None:
    path = tmp_path / "cats.csv"
    path.write_text("sample_id,category\npcd0100,tool\n")
    assert read_categories_csv(path) == {"pcd0100": "tool"}
    with pytest.raises(ValueError, match=r"cats\.csv:2: unknown category \(field 2\)"):
        read_categories_csv(path, allowed_classes=PAPER_CLASSES)


def test_assign_categories() -> None:
    records = [_record("pcd0100"), _record("pcd0101")]
    assert assign_categories(records, {"pcd0101": "eatery", "pcd0100": "tools"}) == ["tools", "eatery"]


def test_assign_categories_names_missing_ids() -> None:
    records = [_record(f"pcd{i:04d}") for i in range(100, 110)]
    mapping = {"pcd0100": "tools", "pcd0105": "tools"}
    with pytest.raises(ValueError) as excinfo:
        assign_categories(records, mapping, source=Path("my/cats.csv"))
    message = str(excinfo.value)
    assert message.startswith("8 of 10 sample(s) have no category in my/cats.csv: ")
    assert "pcd0101, pcd0102, pcd0103, pcd0104, pcd0106, ..." in message
    assert "pcd0107" not in message


def test_class_counts_and_table() -> None:
    mapping = {"a": "tools", "b": "tools", "c": "eatery", "d": "toys"}
    counts = count_classes(mapping)
    assert list(counts) == [*PAPER_CLASSES, "toys"]
    assert counts["tools"] == 2 and counts["eatery"] == 1 and counts["wearables"] == 0 and counts["toys"] == 1
    table = class_count_table(mapping).splitlines()
    assert table[0].split() == ["class", "here", "paper"]
    assert table[2].split() == ["tools", "2", "187"]
    assert table[-2].split() == ["toys", "1", "-"]
    assert table[-1].split() == ["total", "4", "885"]

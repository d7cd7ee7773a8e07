"""Bad data files: category names normalised and checked, undecodable files named, grasps that
cannot lie on their image left out with a warning."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import pytest

from mtf_grasp_app.data.annotations import drawable_in_image, png_shape
from mtf_grasp_app.data.categories import PAPER_CLASSES, count_classes, read_categories_csv
from mtf_grasp_app.data.cornell import read_cornell, read_rectangles
from mtf_grasp_app.data.jacquard import read_jacquard, read_jacquard_grasps

RECT_INSIDE = "1 2\n5 2\n5 4\n1 4\n"  # centre (3, 3)
RECT_OUTSIDE = "701 2\n705 2\n705 4\n701 4\n"  # wholly right of a 640-wide image
RECT_HUGE = "1e30 2\n5e30 2\n5e30 4\n1e30 4\n"


def write_csv(path: Path, text: str) -> Path:
    path.write_text("sample_id,category\n" + text)
    return path


# ---------------------------------------------------------------- categories
def test_case_and_surrounding_space_are_one_class(tmp_path):
    path = write_csv(tmp_path / "c.csv", "a,tools\nb,Tools\nc,  TOOLS \nd,Bottles  and Boxes\n")
    mapping = read_categories_csv(path)
    assert mapping == {"a": "tools", "b": "tools", "c": "tools", "d": "bottles and boxes"}
    assert count_classes(mapping)["tools"] == 3 and len({*mapping.values()}) == 2


def test_a_misspelt_class_in_a_paper_class_file_is_refused_with_file_line_and_hint(tmp_path):
    path = write_csv(tmp_path / "c.csv", "a,tools\nb,Tools\nc,tool\n")
    with pytest.raises(ValueError) as caught:
        read_categories_csv(path)
    message = str(caught.value)
    assert message.startswith(f"{path}:4: unknown category (field 2); expected one of bathroom items")
    assert "a paper class on line 2" in message and "did you mean 'tools'?" in message


def test_a_file_of_its_own_classes_accepts_any_name(tmp_path):
    path = write_csv(tmp_path / "c.csv", "a,Mugs\nb,toys\nc,mugs\n")
    assert read_categories_csv(path) == {"a": "mugs", "b": "toys", "c": "mugs"}
    with pytest.raises(ValueError, match=r"c\.csv:2: unknown category \(field 2\)"):
        read_categories_csv(path, allowed_classes=PAPER_CLASSES)


def test_a_non_utf8_categories_file_names_the_file_and_line(tmp_path):
    path = tmp_path / "latin1.csv"
    path.write_bytes("sample_id,category\npcd0100,tools\npcd0101,caf\xe9\n".encode("latin-1"))
    with pytest.raises(ValueError, match=r"latin1\.csv:3: categories file is not UTF-8 text \(a byte at offset 44\)"):
        read_categories_csv(path)


def test_the_server_maps_a_non_utf8_categories_file_to_the_categories_key(tiny_synthetic, tmp_path):
    from mtf_grasp_app.client_app import app as client_app
    from mtf_grasp_app.settings import ConfigError
    from strategies import LocalGrid
    from tests.federation.test_reliability import node_configs, run_config, serve

    text = (tiny_synthetic / "categories.csv").read_text().replace("tools", "t\xf6\xf6ls")
    latin = tmp_path / "latin1.csv"
    latin.write_bytes(text.encode("latin-1"))
    config = run_config(tiny_synthetic, tmp_path, "latin", categories=str(latin))
    grid = LocalGrid(client_app, node_configs(), config)
    with pytest.raises(ConfigError) as caught:
        serve(config, grid)
    assert caught.value.key == "categories" and f"{latin}:" in str(caught.value)
    assert "not UTF-8" in str(caught.value) and grid.delivered == []


# ---------------------------------------------------------------- grasps off the image
def test_drawable_in_image():
    rectangles = np.array([
        [[1, 2], [5, 2], [5, 4], [1, 4]],  # inside
        [[701, 2], [705, 2], [705, 4], [701, 4]],  # centre right of the image
        [[-9, -9], [-5, -9], [-5, -5], [-9, -5]],  # centre above-left
        [[0, 0], [2000, 0], [2000, 4], [0, 4]],  # centre inside, longer than the diagonal (800)
        [[1e30, 2], [5e30, 2], [5e30, 4], [1e30, 4]],
        [[np.inf, 2], [5, 2], [5, 4], [1, 4]],
    ], dtype=np.float64)
    assert drawable_in_image(rectangles, (480, 640)).tolist() == [True, False, False, False, False, False]


def test_png_shape_reads_the_header(tmp_path):
    cv2.imwrite(str(tmp_path / "x.png"), np.zeros((7, 11, 3), np.uint8))
    assert png_shape(tmp_path / "x.png") == (7, 11)
    (tmp_path / "not.png").write_bytes(b"GIF89a....................")
    assert png_shape(tmp_path / "not.png") is None
    assert png_shape(tmp_path / "missing.png") is None


def test_cornell_rectangles_off_the_image_are_left_out_naming_file_and_line(tmp_path, caplog):
    path = tmp_path / "pcd0100cpos.txt"
    path.write_text(RECT_INSIDE + RECT_OUTSIDE + RECT_HUGE)
    assert len(read_rectangles(path)[0]) == 3  # without the image's size nothing is judged
    with caplog.at_level(logging.WARNING):
        kept, n_nan = read_rectangles(path, image_shape=(480, 640))
    assert len(kept) == 1 and n_nan == 0
    np.testing.assert_array_equal(kept[0], [[1, 2], [5, 2], [5, 4], [1, 4]])
    (warning,) = [r.getMessage() for r in caplog.records if "off the" in r.getMessage()]
    assert warning.startswith(f"{path}:5: 2 grasp rectangle(s) off the 640x480 image left out (line 5, 9)")


def test_read_cornell_judges_rectangles_on_each_image(tmp_path, caplog):
    folder = tmp_path / "01"
    folder.mkdir()
    cv2.imwrite(str(folder / "pcd0100r.png"), np.zeros((480, 640, 3), np.uint8))
    cv2.imwrite(str(folder / "pcd0100d.tiff"), np.full((480, 640), 0.6, np.float32))
    (folder / "pcd0100cpos.txt").write_text(RECT_OUTSIDE + RECT_INSIDE)
    with caplog.at_level(logging.WARNING):
        (record,) = read_cornell(tmp_path)
    assert record.grasps.shape == (1, 4, 2)
    assert any("pcd0100cpos.txt:1: 1 grasp rectangle(s) off the 640x480 image" in r.getMessage()
               for r in caplog.records)


def test_jacquard_grasps_at_1e30_are_left_out_naming_file_and_line(tmp_path, caplog):
    folder = tmp_path / "abc"
    folder.mkdir()
    stem = folder / "0_abc"
    cv2.imwrite(f"{stem}_RGB.png", np.zeros((64, 64, 3), np.uint8))
    cv2.imwrite(f"{stem}_perfect_depth.tiff", np.full((64, 64), 1.5, np.float32))
    Path(f"{stem}_grasps.txt").write_text("30;30;0;10;4\n1e30;30;0;10;4\n30;30;0;1e30;4\n-50;-50;0;10;4\n")
    assert len(read_jacquard_grasps(Path(f"{stem}_grasps.txt"))) == 4  # no image size given
    with caplog.at_level(logging.WARNING):
        (record,) = read_jacquard(tmp_path)
    assert record.grasps.shape == (1, 4, 2) and np.isfinite(record.grasps).all()
    assert any(f"{stem}_grasps.txt:2: 3 grasp rectangle(s) off the 64x64 image left out (line 2, 3, 4)"
               in r.getMessage() for r in caplog.records)


def test_a_view_whose_every_grasp_is_off_its_image_is_left_out(tmp_path, caplog):
    folder = tmp_path / "abc"
    folder.mkdir()
    for view in (0, 1):
        stem = folder / f"{view}_abc"
        cv2.imwrite(f"{stem}_RGB.png", np.zeros((64, 64, 3), np.uint8))
        cv2.imwrite(f"{stem}_perfect_depth.tiff", np.full((64, 64), 1.5, np.float32))
    (folder / "0_abc_grasps.txt").write_text("30;30;0;10;4\n")
    (folder / "1_abc_grasps.txt").write_text("1e30;1e30;0;10;4\n")
    with caplog.at_level(logging.WARNING):
        records = read_jacquard(tmp_path)
    assert [r.sample_id for r in records] == ["0_abc"]


def test_the_server_blames_a_malformed_z_txt_on_the_categories_key(tiny_synthetic, tmp_path):
    # a z.txt error names the file and line but never says "categories": the key comes from the path
    from mtf_grasp_app.client_app import app as client_app
    from mtf_grasp_app.settings import ConfigError
    from strategies import LocalGrid
    from tests.federation.test_reliability import node_configs, run_config, serve

    z_txt = tmp_path / "z.txt"
    z_txt.write_text("0100 0 red shoe 2\n0101 x blue mug 3\n")
    config = run_config(tiny_synthetic, tmp_path, "z", categories=str(z_txt))
    grid = LocalGrid(client_app, node_configs(), config)
    with pytest.raises(ConfigError) as caught:
        serve(config, grid)
    assert caught.value.key == "categories" and f"{z_txt}:2: the object id (field 2)" in str(caught.value)
    assert grid.delivered == []

"""Dataset readers (Cornell, Jacquard) and pixel loading, on the real samples and hand-made files."""

from __future__ import annotations

import logging
import math
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from mtf_grasp_app.data.cornell import read_cornell, read_rectangles
from mtf_grasp_app.data.images import depth_from_pointcloud, fill_missing_depth, load_rgbd, read_depth_tiff
from mtf_grasp_app.data.jacquard import jacquard_line_to_grasp, read_jacquard, read_jacquard_grasps
from mtf_grasp_app.grasp.geometry import Grasp

JACQUARD_ID = "1a9fa4c269cfcc1b738e43095496b061"


# --- real Cornell samples -------------------------------------------------------------------------


def test_pcd0100_has_four_rectangles(cornell_dir: Path) -> None:
    rectangles, n_nan = read_rectangles(cornell_dir / "01" / "pcd0100cpos.txt")
    assert rectangles.shape == (4, 4, 2)
    assert rectangles.dtype == np.float32
    assert n_nan == 0
    np.testing.assert_array_equal(
        rectangles[0], np.array([[253, 319.7], [309, 324], [307, 350], [251, 345.7]], dtype=np.float32)
    )


def test_all_cornell_samples_read(cornell_dir: Path) -> None:
    records = read_cornell(cornell_dir)
    assert [r.sample_id for r in records] == [f"pcd{i:04d}" for i in range(100, 112)]
    assert [len(r.grasps) for r in records] == [4, 4, 4, 4, 4, 6, 3, 5, 8, 2, 6, 5]
    assert all(r.object_id == r.sample_id for r in records)  # no z.txt: each image its own object
    assert all(r.depth_path is not None and r.pointcloud_path is None for r in records)
    rgb, depth = load_rgbd(records[0])
    assert rgb.shape == (480, 640, 3) and rgb.dtype == np.uint8
    assert depth.shape == (480, 640) and depth.dtype == np.float32
    assert np.isfinite(depth).all() and (depth > 0).all()


def test_cornell_rgb_is_in_rgb_order(cornell_dir: Path) -> None:
    record = read_cornell(cornell_dir)[0]
    rgb, _ = load_rgbd(record)
    bgr = cv2.imread(str(record.rgb_path), cv2.IMREAD_COLOR)
    np.testing.assert_array_equal(rgb, bgr[:, :, ::-1])


# --- real Jacquard samples ------------------------------------------------------------------------


@pytest.mark.parametrize("depth_kind", ["perfect", "stereo"])
def test_jacquard_views_read(jacquard_dir: Path, depth_kind: str) -> None:
    records = read_jacquard(jacquard_dir, depth=depth_kind)
    assert [r.sample_id for r in records] == [f"{k}_{JACQUARD_ID}" for k in range(5)]
    assert all(r.object_id == JACQUARD_ID for r in records)
    assert [len(r.grasps) for r in records] == [127, 139, 107, 117, 134]
    assert records[0].depth_path.name == f"0_{JACQUARD_ID}_{depth_kind}_depth.tiff"
    rgb, depth = load_rgbd(records[0])
    assert rgb.shape == (1024, 1024, 3) and rgb.dtype == np.uint8
    assert depth.shape == (1024, 1024) and depth.dtype == np.float32
    assert np.isfinite(depth).all() and (depth > 0).all()  # stereo's -1 pixels were inpainted


def test_jacquard_lzw_tiff_read_unchanged_where_valid(jacquard_dir: Path) -> None:
    path = jacquard_dir / JACQUARD_ID / f"0_{JACQUARD_ID}_stereo_depth.tiff"
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.float32
    assert (raw == -1).sum() == 8650
    filled = read_depth_tiff(path)
    valid = raw > 0
    np.testing.assert_array_equal(filled[valid], raw[valid])
    assert filled[~valid].min() > 0


def test_jacquard_line_round_trip(jacquard_dir: Path) -> None:
    line = (jacquard_dir / JACQUARD_ID / f"0_{JACQUARD_ID}_grasps.txt").read_text().splitlines()[0]
    x, y, theta, opening, jaw = (float(v) for v in line.split(";"))
    assert (x, y, theta, opening, jaw) == (470.14815, 253.89551, 68.2615, 25.5, 25.6211)
    corners = jacquard_line_to_grasp(x, y, theta, opening, jaw).corners()
    back = Grasp.from_corners(corners)
    assert back.x == pytest.approx(x, abs=1e-9)
    assert back.y == pytest.approx(y, abs=1e-9)
    assert back.length == pytest.approx(opening, abs=1e-9)
    assert back.width == pytest.approx(jaw, abs=1e-9)
    # Jacquard's theta is clockwise on screen (y down); ours is counter-clockwise.
    assert back.angle == pytest.approx(-math.radians(theta), abs=1e-9)
    # The closing axis p0 -> p1 points down-right on screen for a positive Jacquard theta.
    dx, dy = corners[1] - corners[0]
    assert dx > 0 and dy > 0


def test_jacquard_angle_wraps_to_half_turn() -> None:
    grasp = jacquard_line_to_grasp(10, 20, -120.0, 30, 10)
    assert grasp.angle == pytest.approx(math.radians(120.0 - 180.0))


# --- hand-made Cornell files ----------------------------------------------------------------------


def _write_cornell_sample(folder: Path, sample_id: str, cpos: str, size: tuple[int, int] = (8, 10)) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    rows, cols = size
    rgb = np.zeros((rows, cols, 3), dtype=np.uint8)
    rgb[..., 0] = 200  # red in RGB order
    cv2.imwrite(str(folder / f"{sample_id}r.png"), rgb[:, :, ::-1])
    cv2.imwrite(str(folder / f"{sample_id}d.tiff"), np.full((rows, cols), 0.6, dtype=np.float32))
    (folder / f"{sample_id}cpos.txt").write_bytes(cpos.encode("ascii"))
    (folder / f"{sample_id}cneg.txt").write_bytes(b"")


RECT_A = "1 2 \r\n5 2 \r\n5 4 \r\n1 4\r\n"
RECT_NAN = "NaN 2 \r\n5 NaN \r\n5 4 \r\n1 4\r\n"


def test_nan_rectangle_skipped_with_warning(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    _write_cornell_sample(tmp_path / "01", "pcd0165", RECT_A + RECT_NAN + RECT_A)
    with caplog.at_level(logging.WARNING):
        records = read_cornell(tmp_path)
    assert len(records) == 1
    assert records[0].grasps.shape == (2, 4, 2)
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert any("pcd0165cpos.txt" in m and "skipped 1 rectangle(s) containing NaN" in m for m in warnings)
    # The reader's own stdlib logger, not Flower's: the data layer runs without Flower.
    assert {r.name for r in caplog.records if r.levelno == logging.WARNING} == {"mtf_grasp_app.data.cornell"}


def test_data_layer_imports_without_flower() -> None:
    modules = ["cornell", "jacquard", "images", "categories", "preprocess", "splits", "synthetic"]
    imports = "; ".join(f"import mtf_grasp_app.data.{name}" for name in modules)
    code = f"import sys; {imports}; print(sorted(m for m in sys.modules if m.split('.')[0] == 'flwr'))"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "[]"


def test_sample_without_rectangles_left_out(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    _write_cornell_sample(tmp_path / "01", "pcd0100", RECT_A)
    _write_cornell_sample(tmp_path / "01", "pcd0101", RECT_NAN)  # only a NaN rectangle
    _write_cornell_sample(tmp_path / "02", "pcd0200", "")  # empty file
    (tmp_path / "backgrounds").mkdir()
    cv2.imwrite(str(tmp_path / "backgrounds" / "pcd0300r.png"), np.zeros((4, 4, 3), np.uint8))
    with caplog.at_level(logging.WARNING):
        records = read_cornell(tmp_path)
    assert [r.sample_id for r in records] == ["pcd0100"]
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert sum("no usable positive rectangle" in m for m in warnings) == 2
    assert any("pcd0101" in m and "left out" in m for m in warnings)
    assert any("pcd0200" in m and "left out" in m for m in warnings)


def test_malformed_line_names_file_and_line(tmp_path: Path) -> None:
    path = tmp_path / "pcd0100cpos.txt"
    path.write_bytes(b"1 2 \r\n5 2 \r\n5 x \r\n1 4\r\n")
    with pytest.raises(ValueError, match=r"pcd0100cpos\.txt:3: expected two numbers"):
        read_rectangles(path)
    path.write_bytes(b"1 2 \r\n5 2 3\r\n5 4 \r\n1 4\r\n")
    with pytest.raises(ValueError, match=r"pcd0100cpos\.txt:2: expected 'x y'"):
        read_rectangles(path)


def test_line_count_not_multiple_of_four(tmp_path: Path) -> None:
    path = tmp_path / "pcd0100cpos.txt"
    path.write_bytes((RECT_A + "7 8 \r\n9 9 \r\n").encode())
    with pytest.raises(ValueError, match=r"pcd0100cpos\.txt:5: incomplete rectangle \(2 of 4"):
        read_rectangles(path)


def test_malformed_file_inside_dataset_raises(tmp_path: Path) -> None:
    _write_cornell_sample(tmp_path / "01", "pcd0100", "1 2\r\n")
    with pytest.raises(ValueError, match=r"pcd0100cpos\.txt:1"):
        read_cornell(tmp_path)


def test_missing_depth_source_raises(tmp_path: Path) -> None:
    _write_cornell_sample(tmp_path / "01", "pcd0100", RECT_A)
    (tmp_path / "01" / "pcd0100d.tiff").unlink()
    with pytest.raises(FileNotFoundError, match=r"pcd0100\.txt"):
        read_cornell(tmp_path)


def test_no_images_raises(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="no Cornell images"):
        read_cornell(tmp_path)
    with pytest.raises(FileNotFoundError):
        read_cornell(tmp_path / "absent")


def test_object_ids_from_z_txt_next_to_the_data(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    for sample_id in ("pcd0100", "pcd0101", "pcd0102"):
        _write_cornell_sample(tmp_path / "01", sample_id, RECT_A)
    (tmp_path / "z.txt").write_text("100 7 red shoe 2\n100 7 red shoe 2\n101 7 red shoe 3\n")
    with caplog.at_level(logging.WARNING):
        records = read_cornell(tmp_path)
    assert [r.object_id for r in records] == ["7", "7", "pcd0102"]
    assert any("no entry for 1 image(s) (pcd0102)" in r.getMessage() for r in caplog.records)


def test_missing_rgb_or_depth_file_at_load(tmp_path: Path) -> None:
    _write_cornell_sample(tmp_path / "01", "pcd0100", RECT_A)
    record = read_cornell(tmp_path)[0]
    rgb, depth = load_rgbd(record)
    assert rgb.shape == (8, 10, 3) and tuple(rgb[0, 0]) == (200, 0, 0)
    np.testing.assert_array_equal(depth, np.full((8, 10), 0.6, np.float32))
    record.depth_path.write_bytes(b"not a tiff")
    with pytest.raises(ValueError, match=r"pcd0100d\.tiff"):
        load_rgbd(record)
    record.rgb_path.unlink()
    with pytest.raises(FileNotFoundError, match=r"pcd0100r\.png"):
        load_rgbd(record)


# --- point-cloud depth ----------------------------------------------------------------------------

PCD_HEADER = (
    "# .PCD v.7 - Point Cloud Data file format\r\n"
    "FIELDS x y z rgb index\r\nSIZE 4 4 4 4 4\r\nTYPE F F F F U\r\nCOUNT 1 1 1 1 1\r\n"
    "WIDTH {n}\r\nHEIGHT 1\r\nPOINTS {n}\r\nDATA ascii\r\n"
)


def _write_pcd(path: Path, points: list[tuple[float, float, float, int]]) -> None:
    body = "".join(f"{x} {y} {z} 4.2108e+06 {index}\r\n" for x, y, z, index in points)
    path.write_text(PCD_HEADER.format(n=len(points)) + body)


def test_depth_from_pointcloud_places_points_and_inpaints(tmp_path: Path) -> None:
    shape = (3, 4)
    points = [(0.0, 0.0, 600.0, i) for i in range(12) if i != 5]  # pixel (row 1, col 1) missing
    points[0] = (300.0, 400.0, 0.0, 0)  # distance 500 mm at pixel (0, 0)
    path = tmp_path / "pcd0100.txt"
    _write_pcd(path, points)
    depth = depth_from_pointcloud(path, shape=shape)
    assert depth.shape == shape and depth.dtype == np.float32
    assert depth[0, 0] == pytest.approx(0.5)
    assert depth[2, 3] == pytest.approx(0.6)
    assert 0.5 <= depth[1, 1] <= 0.6  # inpainted from its neighbours


def test_cornell_sample_with_pointcloud_only(tmp_path: Path) -> None:
    _write_cornell_sample(tmp_path / "01", "pcd0100", RECT_A, size=(4, 4))  # RECT_A's centre (3, 3) on it
    (tmp_path / "01" / "pcd0100d.tiff").unlink()
    _write_pcd(tmp_path / "01" / "pcd0100.txt", [(0.0, 0.0, 700.0, i) for i in range(16)])
    record = read_cornell(tmp_path)[0]
    assert record.depth_path is None
    assert record.pointcloud_path == tmp_path / "01" / "pcd0100.txt"
    _, depth = load_rgbd(record)
    np.testing.assert_allclose(depth, np.full((4, 4), 0.7, np.float32))


def test_pointcloud_malformed_line(tmp_path: Path) -> None:
    path = tmp_path / "pcd0100.txt"
    _write_pcd(path, [(0.0, 0.0, 700.0, i) for i in range(3)])
    with path.open("a") as handle:
        handle.write("1 2 3\r\n")
    with pytest.raises(ValueError, match=r"pcd0100\.txt:13: expected 5 numbers"):
        depth_from_pointcloud(path, shape=(2, 2))
    _write_pcd(path, [(0.0, 0.0, 700.0, 99)])
    with pytest.raises(ValueError, match="outside a 2x2 image"):
        depth_from_pointcloud(path, shape=(2, 2))


def test_fill_missing_depth() -> None:
    depth = np.full((5, 5), 0.6, dtype=np.float32)
    depth[2, 2] = np.nan
    depth[0, 4] = -1.0
    depth[4, 0] = np.inf
    filled = fill_missing_depth(depth)
    assert np.isfinite(filled).all()
    np.testing.assert_allclose(filled, 0.6, atol=1e-6)
    with pytest.raises(ValueError, match="no pixel holds a valid depth"):
        fill_missing_depth(np.zeros((2, 2), np.float32))


# --- hand-made Jacquard files ---------------------------------------------------------------------


def _write_jacquard_view(root: Path, object_id: str, view: int, grasps: str) -> None:
    folder = root / object_id
    folder.mkdir(parents=True, exist_ok=True)
    stem = folder / f"{view}_{object_id}"
    cv2.imwrite(f"{stem}_RGB.png", np.zeros((6, 6, 3), np.uint8))
    stereo = np.full((6, 6), 1.5, np.float32)
    stereo[0, 0] = -1
    for kind, image in (("perfect", np.full((6, 6), 1.5, np.float32)), ("stereo", stereo)):
        lzw = [cv2.IMWRITE_TIFF_COMPRESSION, cv2.IMWRITE_TIFF_COMPRESSION_LZW]
        cv2.imwrite(f"{stem}_{kind}_depth.tiff", image, lzw)
    Path(f"{stem}_grasps.txt").write_bytes(grasps.encode())


def test_jacquard_malformed_line_names_file_and_line(tmp_path: Path) -> None:
    _write_jacquard_view(tmp_path, "abc", 0, "1;2;3;4;5\r\n1;2;3;4\r\n")
    with pytest.raises(ValueError, match=r"0_abc_grasps\.txt:2: expected 'x;y;theta_deg;opening;jaw'"):
        read_jacquard(tmp_path)
    _write_jacquard_view(tmp_path, "abc", 0, "1;2;nan;4;5\r\n")
    with pytest.raises(ValueError, match=r"0_abc_grasps\.txt:1"):
        read_jacquard_grasps(tmp_path / "abc" / "0_abc_grasps.txt")


def test_jacquard_duplicates_kept_and_views_sorted(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    _write_jacquard_view(tmp_path, "abc", 10, "3;3;0;4;1\r\n3;3;0;4;2\r\n")
    _write_jacquard_view(tmp_path, "abc", 2, "3;3;90;4;1\r\n")
    _write_jacquard_view(tmp_path, "abc", 3, "")
    with caplog.at_level(logging.WARNING):
        records = read_jacquard(tmp_path, depth="stereo")
    assert [r.sample_id for r in records] == ["2_abc", "10_abc"]
    assert records[1].grasps.shape == (2, 4, 2)  # one ground truth per jaw size
    widths = [Grasp.from_corners(c).width for c in records[1].grasps]
    assert widths == pytest.approx([1.0, 2.0])
    assert any("3_abc_grasps.txt" in r.getMessage() and "left out" in r.getMessage() for r in caplog.records)
    _, depth = load_rgbd(records[0])
    assert depth[0, 0] == pytest.approx(1.5)


def test_jacquard_bad_arguments(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="depth must be one of"):
        read_jacquard(tmp_path, depth="kinect")
    with pytest.raises(ValueError, match="no Jacquard grasp files"):
        read_jacquard(tmp_path)
    _write_jacquard_view(tmp_path, "abc", 0, "1;2;3;4;5\r\n")
    Path(tmp_path / "abc" / "0_abc_stereo_depth.tiff").unlink()
    with pytest.raises(FileNotFoundError, match="0_abc_stereo_depth.tiff"):
        read_jacquard(tmp_path, depth="stereo")

"""``mtf-grasp check-data``: every broken file named with its line, a clean folder summarised, grasps drawn."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from mtf_grasp_app.commands import main
from mtf_grasp_app.commands.check_data import check_folder
from tests.data.test_folder_dataset import write_sample
from tests.helpers import cornell_as_robot_folder

GREEN = np.array([0, 200, 0])  # the ground-truth colour of commands/overlays.py, RGB


def _check(capsys, *args: str) -> tuple[int, list[str]]:
    code = main(["check-data", *args])
    return code, capsys.readouterr().out.splitlines()


def _robot_folder(real_cornell_dir: Path, out: Path, count: int) -> list[str]:
    ids = sorted(p.name[:-len("r.png")] for p in (real_cornell_dir / "01").glob("pcd*r.png"))[:count]
    return cornell_as_robot_folder(real_cornell_dir / "01", out, "png", ids)


def test_a_converted_real_cornell_folder_is_clean_and_drawn(real_cornell_dir: Path, tmp_path: Path, capsys):
    folder = tmp_path / "robot"
    ids = _robot_folder(real_cornell_dir, folder, 4)
    out = tmp_path / "drawn"
    code, lines = _check(capsys, str(folder), "--draw", "2", "--out", str(out))
    assert code == 0, lines
    assert lines[-2] == (f"{folder} (folder layout): 4 images found, 4 readable (0 left out or with problems), "
                         f"{sum(len((folder / f'{i}_grasps.cornell.txt').read_text().split()) // 8 for i in ids)} "
                         f"grasp rectangles, categories from {folder / 'categories.csv'}; 0 problem(s), 0 warning(s)")
    assert sorted(p.name for p in out.iterdir()) == [f"{ids[0]}.png", f"{ids[1]}.png"]
    picture = cv2.imread(str(out / f"{ids[0]}.png"))[:, :, ::-1]
    assert picture.shape == (224, 448, 3)  # the 224 px crop the network sees, RGB beside depth
    for half in (picture[:, :224], picture[:, 224:]):
        assert (np.abs(half.astype(int) - GREEN).sum(axis=2) < 60).sum() > 100  # the rectangles are drawn on both


def test_every_broken_file_is_named_with_its_line(real_cornell_dir: Path, tmp_path: Path, capsys):
    folder = tmp_path / "robot"
    good, bad_line, no_depth, small_depth = _robot_folder(real_cornell_dir, folder, 4)
    rectangles = folder / f"{bad_line}_grasps.cornell.txt"
    lines = rectangles.read_text().splitlines()
    lines[2] = "301.5 abc"
    rectangles.write_text("\n".join(lines) + "\n")
    (folder / f"{no_depth}_depth.png").unlink()
    depth = cv2.imread(str(folder / f"{small_depth}_depth.png"), cv2.IMREAD_UNCHANGED)
    assert cv2.imwrite(str(folder / f"{small_depth}_depth.png"), cv2.resize(depth, (320, 240)))

    code, lines = _check(capsys, str(folder), "--dataset", "folder")
    assert code == 2
    assert lines[:3] == [
        f"{rectangles}:3: expected two numbers 'x y', got a field that is not a number",
        f"{folder / f'{no_depth}_rgb.png'}: sample {no_depth}: no depth file beside {folder / f'{no_depth}_rgb.png'} "
        f"(one of {no_depth}_depth.png, {no_depth}_depth.tiff, {no_depth}_depth.tif, {no_depth}_depth.npy)",
        f"{folder / f'{small_depth}_depth.png'}: depth is 320x240 but its RGB image {small_depth}_rgb.png is 640x480",
    ]
    assert "4 images found, 1 readable (3 left out or with problems)" in lines[-1]
    assert lines[-1].endswith("3 problem(s), 0 warning(s)")
    report = check_folder(folder)
    assert [r.sample_id for r in report.records] == [good]


def test_a_depth_in_the_wrong_unit_is_a_problem(tmp_path: Path, capsys):
    write_sample(tmp_path, "metres_in_png", depth="none")
    # metres written into a 16-bit PNG: 0..1, i.e. at most a millimetre away
    assert cv2.imwrite(str(tmp_path / "metres_in_png_depth.png"), np.ones((64, 64), np.uint16))
    write_sample(tmp_path, "millimetres_in_tiff", depth="none")
    assert cv2.imwrite(str(tmp_path / "millimetres_in_tiff_depth.tiff"), np.full((64, 64), 600.0, np.float32))
    write_sample(tmp_path, "right", depth="png")
    code, lines = _check(capsys, str(tmp_path))
    assert code == 2
    assert lines[:2] == [
        f"{tmp_path / 'metres_in_png_depth.png'}: median depth 0.001 m, outside the 0.05..20 m a grasping camera "
        "sees: a 16-bit depth PNG holds millimetres; were metres saved?",
        f"{tmp_path / 'millimetres_in_tiff_depth.tiff'}: median depth 600 m, outside the 0.05..20 m a grasping "
        "camera sees: a float depth file holds metres; were millimetres saved?",
    ]


def test_what_the_readers_leave_out_is_a_warning(tmp_path: Path, capsys):
    write_sample(tmp_path, "a")
    write_sample(tmp_path, "b")
    (tmp_path / "b_rgb.png").unlink()
    (tmp_path / "a_grasps.cornell.txt").write_text("nan 1\n2 3\n4 5\n6 7\n")  # its only rectangle: NaN
    code, lines = _check(capsys, str(tmp_path))
    assert code == 2  # nothing left to read is a problem
    assert f"warning: {tmp_path / 'a_grasps.cornell.txt'}: skipped 1 rectangle(s) containing NaN" in lines
    assert f"warning: {tmp_path / 'b_depth.png'}: no b_rgb.png beside it; file ignored" in lines
    assert "1 images found, 0 readable" in lines[-1]


def test_a_categories_file_without_a_sample_is_a_problem(tmp_path: Path, capsys):
    write_sample(tmp_path, "a")
    write_sample(tmp_path, "b")
    (tmp_path / "categories.csv").write_text("sample_id,category\na,tools\n")
    code, lines = _check(capsys, str(tmp_path))
    assert code == 2
    assert lines[0].startswith(f"{tmp_path}: 1 of 2 sample(s) have no category in {tmp_path / 'categories.csv'}: b")


def test_the_cornell_and_jacquard_layouts_are_found(cornell_dir: Path, jacquard_dir: Path, capsys):
    code, lines = _check(capsys, str(cornell_dir))
    assert code == 0 and f"{cornell_dir} (cornell layout): 12 images found, 12 readable" in lines[-1]
    code, lines = _check(capsys, str(jacquard_dir))
    assert code == 0 and f"{jacquard_dir} (jacquard layout): 5 images found, 5 readable" in lines[-1]


@pytest.mark.parametrize(("args", "expected"), [
    (["--draw", "2"], "needs N >= 0 and --out OUT"),
    (["--dataset", "cornell"], "no Cornell images (pcdXXXXr.png) found"),
])
def test_arguments_and_layouts_that_do_not_fit(tmp_path: Path, capsys, args: list[str], expected: str):
    write_sample(tmp_path, "a")
    code, lines = _check(capsys, str(tmp_path), *args)
    assert code == 2 and expected in lines[0]


def test_two_layouts_in_one_folder_must_be_chosen_between(tmp_path: Path, capsys):
    write_sample(tmp_path, "a")
    (tmp_path / "pcd0100r.png").write_bytes((tmp_path / "a_rgb.png").read_bytes())
    code, lines = _check(capsys, str(tmp_path))
    assert code == 2 and "images of the cornell and folder layouts; choose one with --dataset" in lines[0]
    code, lines = _check(capsys, str(tmp_path / "absent"))
    assert code == 2 and lines[0] == f"{tmp_path / 'absent'}: no such folder"

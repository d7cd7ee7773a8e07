"""The robot-folder dataset (``dataset = "folder"``), depth units, and data folders laid out with links."""

from __future__ import annotations

import csv
import json
import logging
import os
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from mtf_grasp_app.commands import main
from mtf_grasp_app.data.cornell import read_cornell
from mtf_grasp_app.data.folder import read_folder
from mtf_grasp_app.data.images import load_rgbd, read_depth, read_depth_tiff
from mtf_grasp_app.data.jacquard import read_jacquard
from mtf_grasp_app.data.loading import load_data
from mtf_grasp_app.data.preprocess import prepare
from mtf_grasp_app.data.walk import walk_files
from mtf_grasp_app.grasp.geometry import Grasp
from mtf_grasp_app.settings import ConfigError, load_settings
from tests.helpers import cornell_as_robot_folder, data_spec

SIDE = 64  # the small hand-made images below


def _rectangle_lines(grasp: Grasp) -> str:
    return "".join(f"{x} {y}\n" for x, y in grasp.corners())


def write_sample(folder: Path, name: str, depth: str = "png", grasps: str = "cornell",
                 shape: tuple[int, int] = (SIDE, SIDE), depth_mm: float = 600.0) -> None:
    """One robot-folder sample: a grey RGB image with a dark box, a flat depth, one grasp across the box."""
    folder.mkdir(parents=True, exist_ok=True)
    rows, cols = shape
    rgb = np.full((rows, cols, 3), 200, np.uint8)
    rgb[rows // 2 - 6:rows // 2 + 6, cols // 2 - 4:cols // 2 + 4] = 40
    assert cv2.imwrite(str(folder / f"{name}_rgb.png"), rgb)
    millimetres = np.full((rows, cols), depth_mm, np.float64)
    millimetres[rows // 2 - 6:rows // 2 + 6, cols // 2 - 4:cols // 2 + 4] -= 30.0
    if depth == "png":
        assert cv2.imwrite(str(folder / f"{name}_depth.png"), millimetres.astype(np.uint16))
    elif depth == "tiff":
        assert cv2.imwrite(str(folder / f"{name}_depth.tiff"), (millimetres / 1000).astype(np.float32))
    elif depth == "npy":
        np.save(folder / f"{name}_depth.npy", (millimetres / 1000).astype(np.float32))
    grasp = Grasp(cols / 2, rows / 2, 0.0, 16.0, 6.0)
    if grasps == "cornell":
        (folder / f"{name}_grasps.cornell.txt").write_text(_rectangle_lines(grasp))
    elif grasps == "jacquard":
        lines = [f"{grasp.x};{grasp.y};{theta};16;6\n" for theta in (0, 90)]
        (folder / f"{name}_grasps.jacquard.txt").write_text("".join(lines))
    elif grasps == "bare":
        (folder / f"{name}_grasps.txt").write_text(_rectangle_lines(grasp))


# ---------------------------------------------------------------------------- the layout
def test_samples_their_ids_objects_and_depth_units(tmp_path: Path):
    write_sample(tmp_path / "mug", "view1", depth="png")
    write_sample(tmp_path / "mug", "view2", depth="tiff", grasps="jacquard")
    write_sample(tmp_path, "loose", depth="npy")
    records = read_folder(tmp_path)
    assert [r.sample_id for r in records] == ["loose", "view1", "view2"]
    # the folder holding a sample is its object; directly in the root, the sample is its own
    assert [r.object_id for r in records] == ["loose", "mug", "mug"]
    assert [len(r.grasps) for r in records] == [1, 1, 2]
    # the same Grasp in Cornell corners and as a Jacquard line (theta 0) is the same rectangle
    np.testing.assert_allclose(records[1].grasps[0], records[2].grasps[0], atol=1e-4)
    # 600 mm in a PNG, 0.6 m in a TIFF and in an NPY: the same metres
    depths = [load_rgbd(r)[1] for r in records]
    for depth in depths:
        assert depth.dtype == np.float32 and depth[0, 0] == pytest.approx(0.6)
        assert depth[SIDE // 2, SIDE // 2] == pytest.approx(0.57)


def test_zero_millimetres_is_no_reading_and_is_filled(tmp_path: Path):
    write_sample(tmp_path, "a")
    raw = cv2.imread(str(tmp_path / "a_depth.png"), cv2.IMREAD_UNCHANGED)
    raw[0:3, 0:3] = 0  # the camera saw nothing there
    assert cv2.imwrite(str(tmp_path / "a_depth.png"), raw)
    depth = read_depth(tmp_path / "a_depth.png")
    assert depth[0, 0] == pytest.approx(0.6, abs=1e-3)


@pytest.mark.parametrize(("write", "message"), [
    (lambda p: cv2.imwrite(str(p / "a_depth.png"), np.full((SIDE, SIDE), 60, np.uint8)), r"uint8 PNG.*16-bit"),
    (lambda p: cv2.imwrite(str(p / "a_depth.png"), np.full((SIDE, SIDE, 3), 600, np.uint16)), r"3-channel"),
    (lambda p: np.save(p / "a_depth.npy", np.full((SIDE, SIDE), 600, np.int32)), r"int32 values.*metres as floats"),
    (lambda p: cv2.imwrite(str(p / "a_depth.tiff"), np.full((SIDE, SIDE), 600, np.uint16)), r"uint16 integers"),
])
def test_a_depth_file_in_the_wrong_unit_or_type_is_refused(tmp_path: Path, write, message: str):
    write_sample(tmp_path, "a", depth="none")
    assert write(tmp_path) is not False
    (record,) = read_folder(tmp_path)
    with pytest.raises(ValueError, match=message) as caught:
        load_rgbd(record)
    assert str(record.depth_path) in str(caught.value)


def test_cornell_tiffs_of_floats_still_read(tmp_path: Path):
    path = tmp_path / "pcd0100d.tiff"
    assert cv2.imwrite(str(path), np.full((8, 8), 0.7, np.float32))
    assert read_depth_tiff(path)[0, 0] == pytest.approx(0.7)


def test_a_missing_or_doubled_file_names_the_sample(tmp_path: Path):
    write_sample(tmp_path, "a", depth="none")
    with pytest.raises(FileNotFoundError, match=r"sample a: no depth file beside .*a_rgb\.png"):
        read_folder(tmp_path)
    write_sample(tmp_path, "a", depth="png")
    write_sample(tmp_path, "a", depth="npy")
    with pytest.raises(ValueError, match=r"sample a: 2 depth files .*a_depth\.png.*a_depth\.npy"):
        read_folder(tmp_path)
    (tmp_path / "a_depth.npy").unlink()
    write_sample(tmp_path, "a", grasps="jacquard")
    with pytest.raises(ValueError, match="2 grasp files"):
        read_folder(tmp_path)


def test_a_grasp_file_must_say_its_format(tmp_path: Path):
    write_sample(tmp_path, "a", grasps="bare")
    with pytest.raises(FileNotFoundError, match=r"a_grasps\.txt is there.*a_grasps\.cornell\.txt.*jacquard\.txt"):
        read_folder(tmp_path)


def test_a_bad_line_is_named_with_its_file_and_line(tmp_path: Path):
    write_sample(tmp_path, "a")
    path = tmp_path / "a_grasps.cornell.txt"
    lines = path.read_text().splitlines()
    lines[2] = "31.5 abc"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=rf"{path}:3: expected two numbers"):
        read_folder(tmp_path)


def test_names_are_unique_under_the_root(tmp_path: Path):
    write_sample(tmp_path / "monday", "a")
    write_sample(tmp_path / "tuesday", "a")
    with pytest.raises(ValueError, match=r"sample a appears twice: .*monday.*tuesday"):
        read_folder(tmp_path)


def test_a_file_without_its_image_is_reported(tmp_path: Path, caplog):
    write_sample(tmp_path, "a")
    write_sample(tmp_path, "b")
    (tmp_path / "b_rgb.png").unlink()
    with caplog.at_level(logging.WARNING):
        assert [r.sample_id for r in read_folder(tmp_path)] == ["a"]
    assert "b_depth.png: no b_rgb.png beside it" in caplog.text
    assert "b_grasps.cornell.txt: no b_rgb.png beside it" in caplog.text


def test_load_data_reads_a_robot_folder_with_its_categories(tmp_path: Path):
    for index in range(6):
        write_sample(tmp_path / f"object{index % 3}", f"v{index}")
    (tmp_path / "categories.csv").write_text("sample_id,category\n" + "".join(
        f"v{index},{'tools' if index % 2 else 'wearables'}\n" for index in range(6)))
    data = load_data(data_spec("folder", tmp_path, image_size=32, crop_size=48, split="object-wise",
                               test_fraction=0.34))
    assert len(data.train) + len(data.test) == 6
    # an object's views stay on one side of the object-wise split
    assert not set(data.train.object_ids) & set(data.test.object_ids)
    assert data.classes == ("wearables", "tools")
    assert data.test.crop_size == 48  # cropped as Cornell's


def test_the_run_config_takes_the_folder_dataset(tmp_path: Path):
    settings = load_settings({"dataset": "folder", "data-dir": str(tmp_path)})
    assert settings.data.dataset == "folder" and settings.data.input_crop_size == settings.crop_size
    with pytest.raises(ConfigError, match="data-dir"):
        load_settings({"dataset": "folder"})


# ---------------------------------------------------------------------------- a real Cornell image, converted
@pytest.mark.slow
def test_a_converted_cornell_image_gives_the_same_network_input(real_cornell_dir: Path, tmp_path: Path):
    every = read_cornell(real_cornell_dir)
    # every image as a millimetre PNG; a few as float metres (TIFF, NPY), which must match exactly
    for depth_format, count in (("png", len(every)), ("tiff", 4), ("npy", 4)):
        original = every[:count]
        reference = prepare(original, image_size=48, crop_size=224, cache=False)
        out = tmp_path / depth_format
        cornell_as_robot_folder(real_cornell_dir / "01", out, depth_format, [r.sample_id for r in original])
        converted = read_folder(out)
        assert [r.sample_id for r in converted] == [r.sample_id for r in original]
        for left, right in zip(original, converted, strict=True):
            np.testing.assert_array_equal(left.grasps, right.grasps)
        prepared = prepare(converted, image_size=48, crop_size=224, cache=False)
        np.testing.assert_array_equal(prepared.transforms, reference.transforms)
        np.testing.assert_array_equal(prepared.inputs[:, 1:], reference.inputs[:, 1:])  # RGB: the same file
        depth_error = np.abs(prepared.inputs[:, 0] - reference.inputs[:, 0]).max()
        if depth_format == "png":
            # whole millimetres: each pixel off by at most 0.5 mm, and the mean subtracted by as much
            assert 0 < depth_error <= 1e-3 + 1e-6
        else:
            assert depth_error == 0  # the same float32 metres


@pytest.mark.slow
def test_a_converted_cornell_folder_scores_the_same_in_evaluate(real_cornell_dir: Path, tmp_path: Path,
                                                               monkeypatch: pytest.MonkeyPatch, capsys):
    monkeypatch.setenv("MTF_GRASP_THREADS", "1")
    folder = tmp_path / "robot"
    cornell_as_robot_folder(real_cornell_dir / "01", folder, "png")
    run = tmp_path / "run"
    # 15 epochs at 32 px (a few seconds): a model that finds some grasps and misses others
    assert main(["train-central", "--dataset", "cornell", "--data-dir", str(real_cornell_dir), "--image-size", "32",
                 "--epochs", "15", "--batch-size", "8", "--threads", "1", "--seed", "0", "--out", str(run)]) == 0
    rows = {}
    # the converted folder has the categories file at its root, Cornell's copy holds it in 01/
    for dataset, data_dir, categories in (("cornell", real_cornell_dir, real_cornell_dir / "01" / "categories.csv"),
                                          ("folder", folder, folder / "categories.csv")):
        out = tmp_path / f"eval-{dataset}"
        assert main(["evaluate", "--threads", "1", "--checkpoint", str(run), "--dataset", dataset, "--data-dir",
                     str(data_dir), "--categories", str(categories), "--split", "all", "--worst", "0",
                     "--out", str(out)]) == 0
        with (out / "per-image.csv").open(newline="") as handle:
            rows[dataset] = list(csv.DictReader(handle))
        rows[dataset + "-summary"] = json.loads((out / "summary.json").read_text())
    assert rows["cornell-summary"]["count"] == rows["folder-summary"]["count"] == 49
    assert 0 < rows["folder-summary"]["accuracy"] == rows["cornell-summary"]["accuracy"] < 1
    for left, right in zip(rows["cornell"], rows["folder"], strict=True):
        assert (left["sample_id"], left["success"], left["category"]) == (right["sample_id"], right["success"],
                                                                          right["category"])
        assert (left["x"] == "") == (right["x"] == "")
        if left["x"]:  # the same grasp, to well under a pixel of the 640x480 image
            for key in ("x", "y", "opening"):
                assert float(right[key]) == pytest.approx(float(left[key]), abs=0.5), (left["sample_id"], key)

    # mtf-grasp predict reads the robot folder's millimetre PNG too, and finds the same grasp
    sample = rows["folder"][0]["sample_id"]
    printed = []
    for depth, grasps in ((real_cornell_dir / "01" / f"{sample}d.tiff", real_cornell_dir / "01" / f"{sample}cpos.txt"),
                          (folder / f"{sample}_depth.png", folder / f"{sample}_grasps.cornell.txt")):
        capsys.readouterr()
        assert main(["predict", "--checkpoint", str(run), "--rgb", str(folder / f"{sample}_rgb.png"), "--depth",
                     str(depth), "--annotations", str(grasps), "--out", str(tmp_path / "predicted.png")]) == 0
        printed.append([line for line in capsys.readouterr().out.splitlines() if line.startswith(("grasp", "against"))])
    assert printed[0][1:] == printed[1][1:] and len(printed[0]) == 2  # the verdict
    centres = [[float(v) for v in re.findall(r"-?\d+\.\d", lines[0])[:2]] for lines in printed]
    assert centres[1] == pytest.approx(centres[0], abs=0.5)


# ---------------------------------------------------------------------------- folders laid out with links
def test_a_linked_cornell_folder_is_read(real_cornell_dir: Path, tmp_path: Path, caplog):
    data = tmp_path / "data" / "cornell"
    data.mkdir(parents=True)
    (data / "01").symlink_to(real_cornell_dir / "01", target_is_directory=True)
    records = read_cornell(data)
    assert len(records) == 49
    assert all(r.rgb_path.parent == data / "01" for r in records)  # named through the link, as laid out
    # a link cycle and a second link to the same folder: read once, each named in a warning
    (data / "01-again").symlink_to(real_cornell_dir / "01", target_is_directory=True)
    (data / "loop").symlink_to(data, target_is_directory=True)
    with caplog.at_level(logging.WARNING):
        assert len(read_cornell(data)) == 49
    assert "01-again: leads to" in caplog.text and "loop: leads to" in caplog.text


def test_a_link_cycle_below_the_root_ends(tmp_path: Path):
    write_sample(tmp_path / "robot" / "a", "one")
    (tmp_path / "robot" / "a" / "up").symlink_to(tmp_path / "robot", target_is_directory=True)
    assert [p.name for p in walk_files(tmp_path / "robot")] == ["one_depth.png", "one_grasps.cornell.txt",
                                                                 "one_rgb.png"]
    assert [r.sample_id for r in read_folder(tmp_path / "robot")] == ["one"]


def test_a_linked_robot_folder_is_read(tmp_path: Path):
    write_sample(tmp_path / "disk" / "mug", "v1")
    write_sample(tmp_path / "disk" / "cup", "v2")
    root = tmp_path / "robot"
    root.mkdir()
    (root / "mug").symlink_to(tmp_path / "disk" / "mug", target_is_directory=True)
    (root / "elsewhere").symlink_to(tmp_path / "disk" / "cup", target_is_directory=True)
    records = read_folder(root)
    assert [(r.sample_id, r.object_id) for r in records] == [("v1", "mug"), ("v2", "elsewhere")]


def test_linked_jacquard_object_folders_are_read(jacquard_dir: Path, tmp_path: Path):
    root = tmp_path / "jacquard"
    root.mkdir()
    objects = sorted(p for p in jacquard_dir.iterdir() if p.is_dir())
    for folder in objects:
        os.symlink(folder, root / folder.name, target_is_directory=True)
    assert [r.sample_id for r in read_jacquard(root)] == [r.sample_id for r in read_jacquard(jacquard_dir)]

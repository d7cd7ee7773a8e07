"""The built-in synthetic dataset: layout, determinism, geometry of its rectangles, classes."""

from __future__ import annotations

import hashlib
import itertools
import json
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import pytest

from mtf_grasp_app.commands import main
from mtf_grasp_app.data.categories import (
    PAPER_CLASS_COUNTS,
    PAPER_CLASSES,
    assign_categories,
    categories_from_z_txt,
    classify_description,
    read_categories_csv,
    read_cornell_z_txt,
)
from mtf_grasp_app.data.cornell import read_cornell, read_rectangles
from mtf_grasp_app.data.images import load_rgbd
from mtf_grasp_app.data.synthetic import (
    DEFAULT_IMAGES,
    MAX_IMAGES,
    MAX_OPENING,
    SyntheticView,
    class_counts_for_images,
    ensure_synthetic,
    generate_synthetic,
    iter_synthetic_views,
    scaled_class_counts,
    synthetic_cache_folder,
    writer,
)
from mtf_grasp_app.data.synthetic.objects import build_object
from mtf_grasp_app.data.synthetic.scene import plan_objects
from mtf_grasp_app.data.synthetic.writer import read_synthetic_metadata
from mtf_grasp_app.grasp.geometry import Grasp

SMALL = (2, 3, 2, 2, 2, 2, 3)  # 16 images, every class present
#: This file pins generator version 1, the original labels that every grid of docs/experiments.md
#: was measured on; later versions add labels only (tests/data/test_synthetic_v2.py, test_look_alikes.py).
V1 = 1


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return generate_synthetic(tmp_path_factory.mktemp("synth") / "data", seed=5, class_counts=SMALL, progress=False,
                              version=V1)


def _digest(folder: Path) -> dict[str, str]:
    return {
        str(f.relative_to(folder)): hashlib.sha256(f.read_bytes()).hexdigest()
        for f in sorted(folder.rglob("*"))
        if f.is_file()
    }


@pytest.mark.slow
def test_layout_reads_back_through_cornell_reader(small_dataset: Path) -> None:
    names = sorted(p.name for p in (small_dataset / "01").iterdir())
    assert names[:4] == ["pcd0100cneg.txt", "pcd0100cpos.txt", "pcd0100d.tiff", "pcd0100r.png"]
    assert len(names) == 4 * 16
    records = read_cornell(small_dataset)
    assert [r.sample_id for r in records] == [f"pcd{i:04d}" for i in range(100, 116)]
    assert all(3 <= len(r.grasps) <= 10 for r in records)
    rgb, depth = load_rgbd(records[0])
    assert rgb.shape == (480, 640, 3) and rgb.dtype == np.uint8
    assert depth.shape == (480, 640) and depth.dtype == np.float32
    assert 0.4 < float(depth.min()) and float(depth.max()) < 0.75
    raw_depth = cv2.imread(str(records[0].depth_path), cv2.IMREAD_UNCHANGED)
    assert raw_depth.dtype == np.float32 and raw_depth.shape == (480, 640)
    np.testing.assert_array_equal(depth, raw_depth)  # nothing to inpaint: every pixel valid


def test_cpos_text_format_is_cornells(small_dataset: Path) -> None:
    lines = (small_dataset / "01" / "pcd0100cpos.txt").read_bytes().split(b"\r\n")
    assert lines[-1] == b"" and len(lines[:-1]) % 4 == 0
    assert all(line.endswith(b" ") for line in lines[0:3]) and not lines[3].endswith(b" ")
    assert all(len(line.split()) == 2 for line in lines[:-1])


def test_categories_csv_and_z_txt_agree(small_dataset: Path) -> None:
    from_csv = read_categories_csv(small_dataset / "categories.csv", allowed_classes=PAPER_CLASSES)
    from_z = categories_from_z_txt(small_dataset / "z.txt")
    assert from_csv == from_z
    assert Counter(from_csv.values()) == dict(zip(PAPER_CLASSES, SMALL, strict=True))
    records = read_cornell(small_dataset)
    assert assign_categories(records, from_csv) == [from_csv[r.sample_id] for r in records]


def test_z_txt_objects_are_runs_of_views(small_dataset: Path) -> None:
    entries = read_cornell_z_txt(small_dataset / "z.txt")
    records = read_cornell(small_dataset)
    assert [r.object_id for r in records] == [entries[r.sample_id].object_id for r in records]
    runs = Counter(r.object_id for r in records)
    assert all(2 <= n <= 3 for n in runs.values())  # class sizes 2 and 3 give objects of 2-3 views
    ordered = [r.object_id for r in records]
    assert ordered == sorted(ordered, key=int)  # consecutive images share an object
    # one z.txt line per rectangle, positive or negative
    n_lines = len((small_dataset / "z.txt").read_text().splitlines())
    n_rectangles = sum(
        len(read_rectangles(p)[0]) for p in small_dataset.glob("01/pcd*c???.txt")
    )
    assert n_lines == n_rectangles


def test_files_hold_the_generated_views(small_dataset: Path) -> None:
    for view in itertools.islice(iter_synthetic_views(seed=5, class_counts=SMALL, version=V1), 4):
        stem = small_dataset / "01" / view.sample_id
        bgr = cv2.imread(f"{stem}r.png", cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(bgr[:, :, ::-1], view.rgb)
        np.testing.assert_array_equal(cv2.imread(f"{stem}d.tiff", cv2.IMREAD_UNCHANGED), view.depth)
        positives, n_nan = read_rectangles(Path(f"{stem}cpos.txt"))
        assert n_nan == 0
        np.testing.assert_allclose(positives, view.positives, atol=5e-4)
        np.testing.assert_allclose(read_rectangles(Path(f"{stem}cneg.txt"))[0], view.negatives, atol=5e-4)


@pytest.mark.slow
def test_same_seed_same_bytes(tmp_path: Path, small_dataset: Path) -> None:
    again = generate_synthetic(tmp_path / "again", seed=5, class_counts=SMALL, progress=False, version=V1)
    assert _digest(again) == _digest(small_dataset)
    other = generate_synthetic(tmp_path / "other", seed=6, class_counts=(1, 0, 0, 0, 0, 0, 0), progress=False,
                               version=V1)
    assert _digest(other)["01/pcd0100r.png"] != _digest(small_dataset)["01/pcd0100r.png"]


# Measured with the generator as one module, before its split into objects/scene/writer (the bytes did
# not change), seed 0, one image per class. A change of either value changes the
# dataset that every grid of docs/experiments.md was measured on: add a generator version (GENERATOR_VERSIONS, the
# cache folder's name) and measure them again.
SEVEN_VIEWS_SHA256 = "125a9be75929165a5c4359f10b25bf4c4e5daba30ad227af4dc73708f245fec0"
SEVEN_FILES_SHA256 = "33e1e5981e19ad740d8b70b77dea8ea6070402a33d89a93b9c6af43ae4378d22"


def test_rendered_views_for_a_fixed_seed_are_pinned() -> None:
    # Pixels, depth, mask and rectangles (rounded as the files write them), before any encoder.
    digest = hashlib.sha256()
    for view in iter_synthetic_views(seed=0, class_counts=(1,) * 7, version=V1):
        digest.update(
            f"{view.sample_id} {view.object_id} {view.category} {view.description}"
            f" {view.background_id}\n".encode()
        )
        for array in (view.rgb, view.depth, view.mask, np.round(view.positives, 3),
                      np.round(view.negatives, 3)):
            digest.update(np.ascontiguousarray(array).tobytes())
    assert digest.hexdigest() == SEVEN_VIEWS_SHA256


@pytest.mark.slow
@pytest.mark.parametrize("workers", [1, 2])
def test_written_files_for_a_fixed_seed_are_pinned(tmp_path: Path, workers: int) -> None:
    # If only this one fails, the PNG/TIFF encoders changed (an OpenCV upgrade), not the rendering.
    out = generate_synthetic(tmp_path / "seven", seed=0, class_counts=(1,) * 7, progress=False, version=V1,
                             workers=workers)
    files = _digest(out)
    assert len(files) == 7 * 4 + 3  # four files per image, z.txt, categories.csv, synthetic.json
    listing = "".join(f"{name} {sha}\n" for name, sha in files.items())
    assert hashlib.sha256(listing.encode()).hexdigest() == SEVEN_FILES_SHA256


def test_rectangles_inside_image_and_across_object() -> None:
    n_views = 0
    for view in iter_synthetic_views(seed=11, class_counts=(3, 4, 3, 3, 3, 3, 3), version=V1):
        n_views += 1
        rows, cols = view.mask.shape
        for rectangles in (view.positives, view.negatives):
            assert (rectangles[..., 0] >= 0).all() and (rectangles[..., 0] < cols).all()
            assert (rectangles[..., 1] >= 0).all() and (rectangles[..., 1] < rows).all()
        assert 3 <= len(view.positives) <= 10 and 2 <= len(view.negatives) <= 5
        for corners in view.positives:
            grasp = Grasp.from_corners(corners)
            assert view.mask[int(round(grasp.y)), int(round(grasp.x))], (view.sample_id, view.description)
            assert grasp.length <= MAX_OPENING
        # The object stands above the table: its pixels are nearer than the table around it.
        table = np.median(view.depth[~view.mask])
        assert np.median(view.depth[view.mask]) < table - 0.004
    assert n_views == 22


def test_descriptions_map_back_to_their_class() -> None:
    for category in PAPER_CLASSES:
        for k in range(25):
            model = build_object(category, np.random.default_rng([3, k]))
            assert classify_description(model.description) == category, model.description
            assert 3 <= len(model.grasps) <= 14


def test_plan_follows_class_counts() -> None:
    plan = plan_objects(0, PAPER_CLASS_COUNTS)
    per_class = Counter()
    for category, n_views in plan:
        assert 2 <= n_views <= 5
        per_class[category] += n_views
    assert [per_class[c] for c in PAPER_CLASSES] == list(PAPER_CLASS_COUNTS)
    assert len({category for category, _ in plan[:20]}) >= 4  # classes interleaved, not in blocks
    with pytest.raises(ValueError, match="7 values"):
        plan_objects(0, (1, 2))
    with pytest.raises(ValueError, match="all zero"):
        plan_objects(0, (0,) * 7)


def test_scaled_class_counts() -> None:
    assert scaled_class_counts(1.0) == PAPER_CLASS_COUNTS
    assert scaled_class_counts(0.02) == (2, 4, 2, 2, 2, 2, 4)
    assert scaled_class_counts(0.001) == (2,) * 7
    with pytest.raises(ValueError, match="positive"):
        scaled_class_counts(0)


def test_existing_output_refused(tmp_path: Path) -> None:
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "x").write_text("x")
    with pytest.raises(FileExistsError, match="busy"):
        generate_synthetic(tmp_path / "busy", class_counts=SMALL, progress=False)


def test_interrupted_generation_leaves_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    written = []

    def failing_write(folder: Path, view: SyntheticView) -> None:
        if len(written) == 3:
            raise KeyboardInterrupt
        written.append(view.sample_id)

    monkeypatch.setattr(writer, "_write_view", failing_write)  # reaches this process only: workers=1
    with pytest.raises(KeyboardInterrupt):
        generate_synthetic(tmp_path / "data", class_counts=SMALL, progress=False, workers=1)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_a_set_another_process_finished_meanwhile_is_used(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Two runners started on a fresh machine both generate the default set; the one that finishes
    # second must use the first one's folder, not fail on the rename.
    target = writer.synthetic_cache_folder(seed=0, num_images=7, root=tmp_path)
    write_views = writer._write_views

    def finished_elsewhere_meanwhile(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        written = write_views(*args, **kwargs)
        monkeypatch.setattr(writer, "_write_views", write_views)  # the other process writes plainly
        generate_synthetic(target, seed=0, class_counts=(1,) * 7, progress=False)
        return written

    monkeypatch.setattr(writer, "_write_views", finished_elsewhere_meanwhile)
    assert writer.ensure_synthetic(seed=0, root=tmp_path, num_images=7, progress=False) == target
    assert (target / "synthetic.json").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == [target.name]  # this process's copy is gone


@pytest.mark.slow
def test_progress_bar_off_a_terminal_is_one_plain_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    for forcing in ("FORCE_COLOR", "TTY_COMPATIBLE", "TTY_INTERACTIVE"):  # rich's overrides
        monkeypatch.delenv(forcing, raising=False)
    generate_synthetic(tmp_path / "shown", class_counts=(1,) * 7, progress=True)
    shown = capsys.readouterr()
    assert shown.out == ""
    lines = shown.err.splitlines()
    assert len(lines) == 1 and "synthetic grasp data" in lines[0] and "7/7" in lines[0]
    assert "\x1b" not in shown.err and "\r" not in shown.err  # no cursor moves or colours in a log
    generate_synthetic(tmp_path / "quiet", class_counts=(1,) * 7, progress=False)
    assert capsys.readouterr().err == ""


def test_ensure_synthetic_generates_once(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls = []
    real = writer.generate_synthetic

    def small_generate(out: Path, seed: int = 0, **_: object) -> Path:
        calls.append(out)
        return real(out, seed=seed, class_counts=(1,) * 7, progress=False)

    monkeypatch.setattr(writer, "generate_synthetic", small_generate)
    first = ensure_synthetic(seed=2, root=tmp_path)
    assert first == tmp_path / "synthetic-v3-seed2"
    assert ensure_synthetic(seed=2, root=tmp_path) == first
    assert calls == [first]
    assert len(read_cornell(first)) == 7


def test_ensure_synthetic_uses_cache_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MTF_GRASP_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(writer, "generate_synthetic", lambda out, seed=0, **_: Path(out))
    assert ensure_synthetic(seed=4) == tmp_path / "cache" / "synthetic-v3-seed4"


@pytest.mark.slow
def test_cli_synth(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cli"
    assert main(["synth", "--out", str(out), "--seed", "1", "--scale", "0.001", "--quiet"]) == 0
    assert len(read_cornell(out)) == 14
    printed = capsys.readouterr().out
    assert f"wrote 14 images to {out}" in printed
    assert "wearables" in printed and "885" in printed


# ---------------------------------------------------------------------------- sizes
def test_class_counts_for_images_keeps_the_paper_proportions() -> None:
    assert DEFAULT_IMAGES == 885
    assert class_counts_for_images(885) == PAPER_CLASS_COUNTS
    assert class_counts_for_images(1770) == tuple(2 * c for c in PAPER_CLASS_COUNTS)
    assert class_counts_for_images(7) == (1,) * 7
    for n in (14, 100, 2000, 4321, MAX_IMAGES):
        counts = class_counts_for_images(n)
        assert sum(counts) == n and min(counts) >= 1
        # largest remainder: every class within one image of its exact share
        for count, paper in zip(counts, PAPER_CLASS_COUNTS, strict=True):
            assert abs(count - n * paper / 885) < 1
    # 100 images: shares 11.07 21.13 13.90 12.66 8.14 12.09 21.02 -> floors sum 98, the two
    # largest fractional parts (bottles and boxes .90, kitchen items .66) get the last two
    assert class_counts_for_images(100) == (11, 21, 14, 13, 8, 12, 21)


@pytest.mark.parametrize("bad", [6, 0, -5, MAX_IMAGES + 1, 12.5])
def test_class_counts_for_images_refuses_impossible_sizes(bad: float) -> None:
    with pytest.raises(ValueError, match="number of images"):
        class_counts_for_images(bad)


def test_cache_folder_is_keyed_by_seed_and_size(tmp_path: Path) -> None:
    # the default size keeps the folder name the cache always had
    assert synthetic_cache_folder(0, 885, tmp_path) == tmp_path / "synthetic-v3-seed0"
    assert synthetic_cache_folder(3, 9900, tmp_path) == tmp_path / "synthetic-v3-seed3-n9900"


@pytest.mark.slow
def test_ensure_synthetic_generates_each_size_once(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls = []
    real = writer.generate_synthetic

    def counting_generate(out: Path, seed: int = 0, class_counts=PAPER_CLASS_COUNTS, **_: object) -> Path:
        calls.append((out.name, tuple(class_counts)))
        return real(out, seed=seed, class_counts=class_counts, progress=False)

    monkeypatch.setattr(writer, "generate_synthetic", counting_generate)
    small = ensure_synthetic(seed=1, root=tmp_path, num_images=7)
    larger = ensure_synthetic(seed=1, root=tmp_path, num_images=9)
    assert ensure_synthetic(seed=1, root=tmp_path, num_images=7) == small
    assert calls == [("synthetic-v3-seed1-n7", (1,) * 7), ("synthetic-v3-seed1-n9", (1, 2, 1, 1, 1, 1, 2))]
    assert len(read_cornell(small)) == 7 and len(read_cornell(larger)) == 9
    with pytest.raises(ValueError, match="number of images"):
        ensure_synthetic(seed=1, root=tmp_path, num_images=3)


@pytest.mark.slow
def test_cli_synth_num_images_into_the_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setenv("MTF_GRASP_CACHE", str(tmp_path / "cache"))
    folder = tmp_path / "cache" / "synthetic-v3-seed2-n8"
    assert main(["synth", "--num-images", "8", "--seed", "2", "--quiet"]) == 0
    assert f"wrote 8 images to {folder}" in capsys.readouterr().out
    assert len(read_cornell(folder)) == 8
    assert main(["synth", "--num-images", "8", "--seed", "2", "--quiet"]) == 0
    assert f"8 images already in the cache at {folder}" in capsys.readouterr().out
    assert main(["synth", "--num-images", "3", "--quiet"]) == 2
    assert "number of images must be in [7, 9900]" in capsys.readouterr().err  # one line, as every user error
    assert main(["synth", "--scale", "0.01", "--quiet"]) == 2  # the cache holds --num-images sizes only


def test_metadata_reads_back_what_the_set_was_written_with(small_dataset: Path, tmp_path: Path) -> None:
    assert read_synthetic_metadata(small_dataset) == (5, list(SMALL), 1)
    with pytest.raises(ValueError, match=r"synthetic\.json: no such file"):
        read_synthetic_metadata(tmp_path)
    path = tmp_path / "synthetic.json"
    good = json.loads((small_dataset / "synthetic.json").read_text())
    for key, value, message in [
        ("seed", "5", "key 'seed' must be an integer"),
        ("class_counts", [1, 2], "key 'class_counts' must be 7 counts"),
        ("generator", "mtf_grasp_app.data.synthetic v9", "generator version must be one of"),
        ("generator", "something else", "key 'generator' must read"),
    ]:
        path.write_text(json.dumps({**good, key: value}))
        with pytest.raises(ValueError, match=message) as caught:
            read_synthetic_metadata(tmp_path)
        assert str(path) in str(caught.value)
    path.write_text("{not json")
    with pytest.raises(ValueError, match="not readable JSON"):
        read_synthetic_metadata(tmp_path)

"""The synthetic set rendered by worker processes: the same bytes, errors naming their view, no half set."""

from __future__ import annotations

import dataclasses
import hashlib
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from mtf_grasp_app.data.synthetic import generate_synthetic, writer
from mtf_grasp_app.data.synthetic.scene import planned_objects
from mtf_grasp_app.data.synthetic.writer import SyntheticViewError

SMALL = (2, 3, 2, 2, 2, 2, 3)  # 16 images of 7 classes
REPO = Path(__file__).resolve().parents[2]


def _digest(folder: Path) -> dict[str, str]:
    return {str(f.relative_to(folder)): hashlib.sha256(f.read_bytes()).hexdigest()
            for f in sorted(folder.rglob("*")) if f.is_file()}


@pytest.mark.slow
def test_two_workers_write_the_bytes_one_process_writes(tmp_path: Path) -> None:
    alone = _digest(generate_synthetic(tmp_path / "one", seed=5, class_counts=SMALL, progress=False, workers=1))
    shared = _digest(generate_synthetic(tmp_path / "two", seed=5, class_counts=SMALL, progress=False, workers=2))
    assert len(alone) == 16 * 4 + 3
    assert shared == alone  # file by file, z.txt and categories.csv included


def test_each_objects_views_do_not_depend_on_the_objects_before_it() -> None:
    # What makes the set independent of the order and the process: an object rendered alone, with
    # no texture cached, gives the views it gives in the middle of the whole set.
    from mtf_grasp_app.data.synthetic import iter_synthetic_views
    from mtf_grasp_app.data.synthetic.scene import object_views

    whole = [view for view in iter_synthetic_views(5, SMALL) if view.object_id == 4]
    alone = list(object_views(planned_objects(5, SMALL)[4], {}))
    assert [v.sample_id for v in alone] == [v.sample_id for v in whole] and alone
    for a, b in zip(alone, whole, strict=True):
        assert a.rgb.tobytes() == b.rgb.tobytes() and a.depth.tobytes() == b.depth.tobytes()
        assert a.positives.tobytes() == b.positives.tobytes()


def _planned_with_a_bad_object(seed: int, class_counts, version: int):  # noqa: ANN001, ANN202
    planned = planned_objects(seed, class_counts, version)
    planned[3] = dataclasses.replace(planned[3], category="no such class")  # build_object cannot draw it
    return planned


@pytest.mark.slow
@pytest.mark.parametrize("workers", [1, 2])
def test_an_error_names_the_view_and_leaves_no_folder(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, workers: int
) -> None:
    # The plan is made in this process and sent to the workers: the bad object fails inside one.
    monkeypatch.setattr(writer, "planned_objects", _planned_with_a_bad_object)
    bad = _planned_with_a_bad_object(0, (1,) * 7, 3)[3]
    with pytest.raises(SyntheticViewError) as caught:
        generate_synthetic(tmp_path / "set", class_counts=(1,) * 7, progress=False, workers=workers)
    message = str(caught.value)
    assert f"synthetic view {bad.sample_ids[0]} (object 3, no such class, seed 0, version 3)" in message
    assert "KeyError" in message
    assert list(tmp_path.iterdir()) == []  # neither the set nor its temporary folder


@pytest.mark.slow
def test_the_progress_bar_counts_the_workers_views(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    for forcing in ("FORCE_COLOR", "TTY_COMPATIBLE", "TTY_INTERACTIVE"):  # rich's overrides
        monkeypatch.delenv(forcing, raising=False)
    generate_synthetic(tmp_path / "shown", seed=5, class_counts=SMALL, progress=True, workers=2)
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1 and "synthetic grasp data" in lines[0] and "16/16" in lines[0]


def test_workers_default_to_the_cpus_but_spare_small_sets(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    used = []

    def recording_write_views(folder, planned, advance, workers):  # noqa: ANN001, ANN202
        used.append(workers)
        return [], {}

    monkeypatch.setattr(writer, "_write_views", recording_write_views)
    monkeypatch.setattr(writer, "usable_cpus", lambda: 4)
    for name, counts, workers in (("a", (20,) * 7, None), ("b", (3,) * 7, None), ("c", (1,) * 7, 3),
                                  ("d", (1,) * 7, 50)):
        generate_synthetic(tmp_path / name, class_counts=counts, progress=False, workers=workers)
    # 140 views: all 4 CPUs; 21 views: one process (a worker is worth 24 views); asked for: at most one per object
    assert used == [4, 1, 3, 7]


@pytest.mark.parametrize("workers", [0, -1, 1.5, True])
def test_workers_must_be_a_positive_integer(tmp_path: Path, workers: object) -> None:
    with pytest.raises(ValueError, match="workers must be a positive integer"):
        generate_synthetic(tmp_path / "set", class_counts=(1,) * 7, progress=False, workers=workers)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_a_script_read_from_stdin_renders_in_its_own_process(tmp_path: Path) -> None:
    # Spawned workers import the main script again; one read from stdin has no file to import.
    script = textwrap.dedent(f"""
        from mtf_grasp_app.data.synthetic import generate_synthetic
        out = generate_synthetic({str(tmp_path / "set")!r}, class_counts=(1,) * 7, progress=False, workers=2)
        print(sorted(p.name for p in out.iterdir()))
    """)
    done = subprocess.run([sys.executable, "-"], input=script, capture_output=True, text=True, cwd=REPO,
                          timeout=300, check=False)
    assert done.returncode == 0, done.stderr
    assert "synthetic.json" in done.stdout

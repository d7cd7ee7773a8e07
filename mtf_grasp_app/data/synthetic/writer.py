"""Files of the synthetic dataset: Cornell's layout written atomically, and the cached default set.

:func:`generate_synthetic` writes the views of :func:`~.scene.iter_synthetic_views` in Cornell's
own formats into a temporary sibling folder and renames it into place at the end. Worker processes
render the objects (:func:`~.scene.object_views`) side by side, one object at a time each; the bytes
are the same as in one process.
:func:`ensure_synthetic` is the cache policy: a set is generated once per seed and size under
:func:`~mtf_grasp_app.data.paths.cache_dir` (:func:`synthetic_cache_folder`) and reused after.
"""

from __future__ import annotations

import json
import logging
import multiprocessing
import os
import shutil
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from mtf_grasp_app.data.categories import PAPER_CLASS_COUNTS, PAPER_CLASSES, write_categories_csv
from mtf_grasp_app.data.paths import cache_dir
from mtf_grasp_app.data.specs import DEFAULT_IMAGES  # the paper's class counts, summed
from mtf_grasp_app.data.synthetic.scene import (
    DEFAULT_GENERATOR_VERSION,
    PlannedObject,
    SyntheticView,
    check_generator_version,
    class_counts_for_images,
    object_views,
    planned_objects,
)
from mtf_grasp_app.errors import DataError

__all__ = ["DEFAULT_IMAGES", "SyntheticViewError", "ensure_synthetic", "generate_synthetic", "read_synthetic_metadata",
           "synthetic_cache_folder", "usable_cpus"]

logger = logging.getLogger(__name__)


_PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 5]
# LZW with the floating-point predictor: what Jacquard's depth uses (LZW), fast to write.
_TIFF_PARAMS = [
    cv2.IMWRITE_TIFF_COMPRESSION,
    cv2.IMWRITE_TIFF_COMPRESSION_LZW,
    cv2.IMWRITE_TIFF_PREDICTOR,
    cv2.IMWRITE_TIFF_PREDICTOR_FLOATINGPOINT,
]


# --------------------------------------------------------------------------------------------------
# Cornell's formats
# --------------------------------------------------------------------------------------------------


def _format_number(value: float) -> str:
    text = f"{value:.3f}".rstrip("0").rstrip(".")
    return "0" if text == "-0" else text


def _rectangles_text(corners: np.ndarray) -> str:
    """Cornell's rectangle text: CRLF lines ``x y``, a trailing space on the first three of four."""
    lines = []
    for rectangle in corners:
        for i, (x, y) in enumerate(rectangle):
            lines.append(f"{_format_number(x)} {_format_number(y)}{' ' if i < 3 else ''}\r\n")
    return "".join(lines)


def _write_view(folder: Path, view: SyntheticView) -> None:
    """The four files of one view: ``r.png``, ``d.tiff``, ``cpos.txt``, ``cneg.txt``."""
    stem = folder / view.sample_id
    if not cv2.imwrite(f"{stem}r.png", view.rgb[:, :, ::-1], _PNG_PARAMS):
        raise OSError(f"could not write {stem}r.png")
    if not cv2.imwrite(f"{stem}d.tiff", view.depth, _TIFF_PARAMS):
        raise OSError(f"could not write {stem}d.tiff")
    Path(f"{stem}cpos.txt").write_bytes(_rectangles_text(view.positives).encode("ascii"))
    Path(f"{stem}cneg.txt").write_bytes(_rectangles_text(view.negatives).encode("ascii"))


def _z_txt_line(view: SyntheticView) -> str:
    """Cornell's ``z.txt`` line of a view: image id, object id, description, background id."""
    return f"{view.image_id:04d} {view.object_id} {view.description} {view.background_id}\r\n"


# --------------------------------------------------------------------------------------------------
# Writing a dataset
# --------------------------------------------------------------------------------------------------


@contextmanager
def _progress_bar(total: int, enabled: bool) -> Iterator[Callable[[int], None]]:
    """Yield a function that advances a progress bar on stderr by a number of images.

    Disabled, it does nothing. When stderr is not a terminal (a log file, CI), rich draws the bar
    once, finished, at the end instead of redrawing it.
    """
    if not enabled:
        yield lambda images: None
        return
    columns = (
        TextColumn("synthetic grasp data"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
    )
    with Progress(*columns, console=Console(stderr=True)) as progress:
        task = progress.add_task("images", total=total)
        yield lambda images: progress.advance(task, images)


class SyntheticViewError(RuntimeError):
    """Rendering or writing one view of the synthetic set failed; the message names the view and why."""


#: Views worth one more worker process when ``workers`` is left to :func:`generate_synthetic`. A worker
#: takes about a second to start (a new interpreter and its imports), about what one core needs to render
#: 15-20 views, so small sets (the tests' among them) stay in this process.
_VIEWS_PER_WORKER = 24

# A worker process's table textures, by seed and background id (a texture is the same for every object).
_WORKER_TEXTURES: dict[int, dict[int, np.ndarray]] = {}

# What writing one object's views returns: its z.txt lines and its views' classes by sample id.
_WrittenObject = tuple[list[str], dict[str, str]]


def usable_cpus() -> int:
    """The CPUs this process may run on (its affinity mask, so taskset and container limits count)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # no affinity on this platform
        return os.cpu_count() or 1


def _spawn_can_import_main() -> bool:
    """Whether a spawned process can import this process's main module again, as spawn always does.

    A script read from stdin (``python - <<EOF``) names a file that does not exist, and every worker
    would fail to start; ``python -c``, the prompt and ``python -m`` are fine.
    """
    main = sys.modules.get("__main__")
    if getattr(main, "__spec__", None) is not None:
        return True
    path = getattr(main, "__file__", None)
    return path is None or os.path.isfile(path)


def _describe(planned: PlannedObject, sample_id: str) -> str:
    return (f"synthetic view {sample_id} (object {planned.object_id}, {planned.category}, seed {planned.seed}, "
            f"version {planned.version})")


def _write_object(folder: Path, planned: PlannedObject, textures: dict[int, np.ndarray]) -> _WrittenObject:
    """Render and write one object's views into their hundred's sub-folders.

    Raises
    ------
    SyntheticViewError
        Naming the view that failed, with the error it failed with.
    """
    z_lines: list[str] = []
    categories: dict[str, str] = {}
    views = object_views(planned, textures)
    for sample_id in planned.sample_ids:
        try:
            view = next(views)
            sub_folder = folder / f"{view.image_id // 100:02d}"
            sub_folder.mkdir(exist_ok=True)  # another worker may have made it first
            _write_view(sub_folder, view)
        except Exception as error:
            raise SyntheticViewError(f"{_describe(planned, sample_id)}: {type(error).__name__}: {error}") from error
        categories[view.sample_id] = view.category
        # One z.txt line per rectangle, positive or negative, as in Cornell's.
        z_lines.extend([_z_txt_line(view)] * (len(view.positives) + len(view.negatives)))
    return z_lines, categories


def _write_object_in_worker(folder: Path, planned: PlannedObject) -> _WrittenObject:
    """:func:`_write_object` in a worker process, with the worker's own texture cache."""
    return _write_object(folder, planned, _WORKER_TEXTURES.setdefault(planned.seed, {}))


def _worker_result(future: Future[_WrittenObject], planned: PlannedObject) -> _WrittenObject:
    """A worker's result; a worker process that died is reported with the views it was writing."""
    try:
        return future.result()
    except BrokenProcessPool as error:
        first, last = planned.sample_ids[0], planned.sample_ids[-1]
        raise SyntheticViewError(f"{_describe(planned, first if first == last else f'{first}-{last}')}: "
                                 f"a worker process ended abruptly ({error})") from error


def _write_views(
    folder: Path, planned: Sequence[PlannedObject], advance: Callable[[int], None], workers: int
) -> _WrittenObject:
    """Write every planned object's views; return the z.txt lines and the classes, in the plan's order.

    ``workers`` 1 renders in this process. More start that many worker processes with the ``spawn``
    method: a process started by ``fork`` would inherit the locks and thread pools of whatever threads
    this one runs (Flower's, Ray's, torch's), which can deadlock it; a spawned one starts clean and
    imports only this module and, as spawn always does, the main script (which must therefore guard
    its entry point with ``if __name__ == "__main__"``). Each object's views are the same bytes in any
    process (its own random generator), and the parent puts the results back in plan order, so the
    set does not depend on ``workers``.
    """
    written: list[_WrittenObject] = []
    if workers > 1 and not _spawn_can_import_main():
        logger.info("synthetic dataset: rendering in this process (its main script, read from stdin, "
                    "cannot be imported by worker processes)")
        workers = 1
    if workers == 1:
        textures: dict[int, np.ndarray] = {}
        for entry in planned:
            written.append(_write_object(folder, entry, textures))
            advance(entry.num_views)
    else:
        by_object: dict[int, _WrittenObject] = {}
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"))
        try:
            futures = {pool.submit(_write_object_in_worker, folder, entry): entry for entry in planned}
            for future in as_completed(futures):
                entry = futures[future]
                by_object[entry.object_id] = _worker_result(future, entry)
                advance(entry.num_views)
        finally:
            # On an error or an interrupt: drop the objects not started, wait for the running ones (their
            # files go with the temporary folder), so no worker writes on after this returns.
            pool.shutdown(wait=True, cancel_futures=True)
        written = [by_object[entry.object_id] for entry in planned]
    z_lines = [line for lines, _ in written for line in lines]
    categories = {sample_id: category for _, classes in written for sample_id, category in classes.items()}
    return z_lines, categories


def _metadata(
    seed: int, class_counts: Sequence[int], plan: list[tuple[str, int]], version: int
) -> dict[str, object]:
    """What ``synthetic.json`` records: generator version, seed, class counts, totals."""
    return {
        "generator": f"mtf_grasp_app.data.synthetic v{version}",
        "seed": seed,
        "classes": list(PAPER_CLASSES),
        "class_counts": [int(c) for c in class_counts],
        "images": sum(n for _, n in plan),
        "objects": len(plan),
    }


def read_synthetic_metadata(folder: Path) -> tuple[int, list[int], int]:
    """The seed, class counts and generator version a synthetic set was written with (its ``synthetic.json``).

    What :func:`~.scene.iter_synthetic_views` needs to generate the set's views again, in memory.

    Raises
    ------
    ValueError
        Naming the file and what is missing or wrong in it (also when there is no such file).
    """
    path = Path(folder) / "synthetic.json"
    if not path.is_file():
        raise DataError(f"{path}: no such file (not a set written by `mtf-grasp synth`)")
    try:
        metadata = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise DataError(f"{path}: not readable JSON ({error})") from None
    if not isinstance(metadata, dict):
        raise DataError(f"{path}: not a JSON object")
    seed, counts, generator = metadata.get("seed"), metadata.get("class_counts"), metadata.get("generator")
    if not isinstance(seed, int) or isinstance(seed, bool):
        raise DataError(f"{path}: key 'seed' must be an integer, got {seed!r}")
    if (not isinstance(counts, list) or len(counts) != len(PAPER_CLASSES)
            or not all(isinstance(c, int) and not isinstance(c, bool) and c >= 0 for c in counts)):
        raise DataError(f"{path}: key 'class_counts' must be {len(PAPER_CLASSES)} counts, got {counts!r}")
    prefix = "mtf_grasp_app.data.synthetic v"
    if not isinstance(generator, str) or not generator.startswith(prefix) or not generator[len(prefix):].isdigit():
        raise DataError(f"{path}: key 'generator' must read '{prefix}N', got {generator!r}")
    version = int(generator[len(prefix):])
    try:
        check_generator_version(version)
    except ValueError as error:
        raise DataError(f"{path}: {error}") from None
    return seed, counts, version


def generate_synthetic(
    out: Path,
    seed: int = 0,
    class_counts: Sequence[int] = PAPER_CLASS_COUNTS,
    progress: bool = True,
    version: int = DEFAULT_GENERATOR_VERSION,
    workers: int | None = None,
) -> Path:
    """Write the synthetic dataset to ``out`` (Cornell layout plus ``z.txt`` and ``categories.csv``).

    The files are written into a temporary sibling folder and renamed to ``out`` at the end, so an
    interrupted run never leaves a folder that looks complete. Same seed and counts, same bytes,
    whatever ``workers``.

    Parameters
    ----------
    out : Path
        Dataset folder to create; it must not exist, or be an empty folder.
    seed : int
        Seed of everything random.
    class_counts : sequence of 7 int
        Images per class, in :data:`~mtf_grasp_app.data.categories.PAPER_CLASSES` order
        (default: the paper's 98, 187, 123, 112, 72, 107, 186).
    progress : bool
        Show a progress bar on stderr.
    version : int
        Generator version (:data:`~.scene.GENERATOR_VERSIONS`): 2 labels round rims all around, 3 every
        look-alike grasp.
    workers : int, optional
        Processes that render the views: 1 renders in this process; more start that many worker
        processes (never more than there are objects). Default: :func:`usable_cpus`, but one worker
        per 24 views at most, so that a small set is not slowed by starting processes.

    Returns
    -------
    Path
        ``out``.

    Raises
    ------
    FileExistsError
        ``out`` exists and is not an empty folder, or another process wrote it meanwhile.
    ValueError
        Bad ``class_counts``, ``version`` or ``workers``.
    SyntheticViewError
        A view could not be rendered or written; the message names it.
    """
    check_generator_version(version)
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise FileExistsError(f"{out} already exists and is not an empty folder")
    planned = planned_objects(seed, class_counts, version)  # validates the counts before anything is written
    plan = [(entry.category, entry.num_views) for entry in planned]
    total = sum(n for _, n in plan)
    if workers is None:
        workers = min(usable_cpus(), max(1, total // _VIEWS_PER_WORKER))
    workers = min(workers, len(planned))
    out.parent.mkdir(parents=True, exist_ok=True)
    temp = out.parent / f".{out.name}.partial-{os.getpid()}-{time.monotonic_ns()}"
    temp.mkdir()
    started = time.monotonic()
    try:
        with _progress_bar(total, progress) as advance:
            z_lines, categories = _write_views(temp, planned, advance, workers)
        (temp / "z.txt").write_bytes("".join(z_lines).encode("ascii"))
        write_categories_csv(temp / "categories.csv", categories)
        metadata = _metadata(seed, class_counts, plan, version)
        (temp / "synthetic.json").write_text(json.dumps(metadata, indent=2) + "\n")
        try:
            if out.exists():
                out.rmdir()  # empty, checked above
            temp.rename(out)
        except OSError as error:
            # Another process filled ``out`` while this one wrote: its complete set stays, this one goes.
            if out.is_dir() and any(out.iterdir()):
                raise FileExistsError(f"{out} was written by another process meanwhile") from error
            raise
    except BaseException:
        shutil.rmtree(temp, ignore_errors=True)
        raise
    logger.info(
        "synthetic dataset: %d images of %d objects written to %s in %.1f s (%d worker%s)",
        total, len(plan), out, time.monotonic() - started, workers, "" if workers == 1 else "s",
    )
    return out


def synthetic_cache_folder(seed: int = 0, num_images: int = DEFAULT_IMAGES, root: Path | None = None,
                           version: int = DEFAULT_GENERATOR_VERSION) -> Path:
    """Where :func:`ensure_synthetic` keeps the set of ``num_images`` images for ``seed``.

    ``<root>/synthetic-v<version>-seed<seed>`` for the default 885 images (the name the cache always
    had), ``<root>/synthetic-v<version>-seed<seed>-n<num_images>`` for any other size.
    """
    check_generator_version(version)
    root = Path(root) if root is not None else cache_dir()
    size = "" if num_images == DEFAULT_IMAGES else f"-n{int(num_images)}"
    return root / f"synthetic-v{version}-seed{seed}{size}"


def ensure_synthetic(seed: int = 0, root: Path | None = None, num_images: int = DEFAULT_IMAGES,
                     progress: bool = True, version: int = DEFAULT_GENERATOR_VERSION,
                     workers: int | None = None) -> Path:
    """Return the cached synthetic dataset of ``num_images`` images, generating it the first time.

    Parameters
    ----------
    seed : int
        Seed of the dataset.
    root : Path, optional
        Cache root; default :func:`mtf_grasp_app.data.paths.cache_dir`.
    num_images : int
        Images in the set, split over the classes in the paper's proportions
        (:func:`~.scene.class_counts_for_images`); the default 885 is the paper's own counts.
    progress : bool
        Show a progress bar on stderr while generating.
    version : int
        Generator version (:data:`~.scene.GENERATOR_VERSIONS`).
    workers : int, optional
        Processes that render a set being generated (:func:`generate_synthetic`; default: this
        machine's usable CPUs).

    Returns
    -------
    Path
        :func:`synthetic_cache_folder` of ``seed`` and ``num_images``.

    Raises
    ------
    ValueError
        ``num_images`` outside ``[7, 9900]``.
    """
    class_counts = class_counts_for_images(num_images)  # checked before any folder is named
    target = synthetic_cache_folder(seed, num_images, root, version)
    if target.is_dir() and (target / "synthetic.json").is_file():
        return target
    logger.info("generating the synthetic grasp dataset (%d images, seed %d) into %s, once",
                num_images, seed, target)
    try:
        return generate_synthetic(target, seed=seed, class_counts=class_counts, progress=progress,
                                  version=version, workers=workers)
    except FileExistsError:
        # Another process finished it first (its rename is atomic) -- use that one.
        if (target / "synthetic.json").is_file():
            return target
        raise

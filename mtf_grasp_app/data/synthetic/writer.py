"""Files of the synthetic dataset: Cornell's layout written atomically, and the cached default set.

:func:`generate_synthetic` writes the views of :func:`~.scene.iter_synthetic_views` in Cornell's
own formats into a temporary sibling folder and renames it into place at the end.
:func:`ensure_synthetic` is the cache policy: a set is generated once per seed and size under
:func:`~mtf_grasp_app.data.paths.cache_dir` (:func:`synthetic_cache_folder`) and reused after.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from mtf_grasp_app.data.categories import PAPER_CLASS_COUNTS, PAPER_CLASSES, write_categories_csv
from mtf_grasp_app.data.paths import cache_dir
from mtf_grasp_app.data.synthetic.scene import (
    DEFAULT_GENERATOR_VERSION,
    SyntheticView,
    check_generator_version,
    class_counts_for_images,
    iter_synthetic_views,
    plan_objects,
)

__all__ = ["DEFAULT_IMAGES", "ensure_synthetic", "generate_synthetic", "read_synthetic_metadata",
           "synthetic_cache_folder"]

logger = logging.getLogger(__name__)

#: Images of the default set: the paper's Cornell class counts (98, 187, 123, 112, 72, 107, 186).
DEFAULT_IMAGES = sum(PAPER_CLASS_COUNTS)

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
def _progress_bar(total: int, enabled: bool) -> Iterator[Callable[[], None]]:
    """Yield a function that advances a progress bar on stderr by one image.

    Disabled, it does nothing. When stderr is not a terminal (a log file, CI), rich draws the bar
    once, finished, at the end instead of redrawing it.
    """
    if not enabled:
        yield lambda: None
        return
    columns = (
        TextColumn("synthetic grasp data"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
    )
    with Progress(*columns, console=Console(stderr=True)) as progress:
        task = progress.add_task("images", total=total)
        yield lambda: progress.advance(task)


def _write_views(
    folder: Path, views: Iterable[SyntheticView], advance: Callable[[], None]
) -> tuple[list[str], dict[str, str]]:
    """Write every view into its hundred's sub-folder; return the z.txt lines and the classes."""
    z_lines: list[str] = []
    categories: dict[str, str] = {}
    for view in views:
        sub_folder = folder / f"{view.image_id // 100:02d}"
        sub_folder.mkdir(exist_ok=True)
        _write_view(sub_folder, view)
        categories[view.sample_id] = view.category
        # One z.txt line per rectangle, positive or negative, as in Cornell's.
        z_lines.extend([_z_txt_line(view)] * (len(view.positives) + len(view.negatives)))
        advance()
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
        raise ValueError(f"{path}: no such file (not a set written by `mtf-grasp synth`)")
    try:
        metadata = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ValueError(f"{path}: not readable JSON ({error})") from None
    if not isinstance(metadata, dict):
        raise ValueError(f"{path}: not a JSON object")
    seed, counts, generator = metadata.get("seed"), metadata.get("class_counts"), metadata.get("generator")
    if not isinstance(seed, int) or isinstance(seed, bool):
        raise ValueError(f"{path}: key 'seed' must be an integer, got {seed!r}")
    if (not isinstance(counts, list) or len(counts) != len(PAPER_CLASSES)
            or not all(isinstance(c, int) and not isinstance(c, bool) and c >= 0 for c in counts)):
        raise ValueError(f"{path}: key 'class_counts' must be {len(PAPER_CLASSES)} counts, got {counts!r}")
    prefix = "mtf_grasp_app.data.synthetic v"
    if not isinstance(generator, str) or not generator.startswith(prefix) or not generator[len(prefix):].isdigit():
        raise ValueError(f"{path}: key 'generator' must read '{prefix}N', got {generator!r}")
    version = int(generator[len(prefix):])
    try:
        check_generator_version(version)
    except ValueError as error:
        raise ValueError(f"{path}: {error}") from None
    return seed, counts, version


def generate_synthetic(
    out: Path,
    seed: int = 0,
    class_counts: Sequence[int] = PAPER_CLASS_COUNTS,
    progress: bool = True,
    version: int = DEFAULT_GENERATOR_VERSION,
) -> Path:
    """Write the synthetic dataset to ``out`` (Cornell layout plus ``z.txt`` and ``categories.csv``).

    The files are written into a temporary sibling folder and renamed to ``out`` at the end, so an
    interrupted run never leaves a folder that looks complete. Same seed and counts, same bytes.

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

    Returns
    -------
    Path
        ``out``.

    Raises
    ------
    FileExistsError
        ``out`` exists and is not an empty folder, or another process wrote it meanwhile.
    ValueError
        Bad ``class_counts`` or ``version``.
    """
    check_generator_version(version)
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise FileExistsError(f"{out} already exists and is not an empty folder")
    plan = plan_objects(seed, class_counts)  # validates the counts before anything is written
    total = sum(n for _, n in plan)
    out.parent.mkdir(parents=True, exist_ok=True)
    temp = out.parent / f".{out.name}.partial-{os.getpid()}-{time.monotonic_ns()}"
    temp.mkdir()
    started = time.monotonic()
    try:
        with _progress_bar(total, progress) as advance:
            views = iter_synthetic_views(seed, class_counts, version)
            z_lines, categories = _write_views(temp, views, advance)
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
        "synthetic dataset: %d images of %d objects written to %s in %.1f s",
        total, len(plan), out, time.monotonic() - started,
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
                     progress: bool = True, version: int = DEFAULT_GENERATOR_VERSION) -> Path:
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
                                  version=version)
    except FileExistsError:
        # Another process finished it first (its rename is atomic) -- use that one.
        if (target / "synthetic.json").is_file():
            return target
        raise

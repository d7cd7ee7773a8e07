"""The one entry point to grasp data: read, categorise, preprocess (cached) and split.

Every command and the Flower app call :func:`load_data` with a :class:`DataSpec` (the settings'
``data`` view); nothing else reads datasets.

Datasets and where their categories come from:

* ``"synthetic"`` — the built-in synthetic set of ``synthetic_images`` images labelled by generator
  version ``synthetic_version`` (:func:`~mtf_grasp_app.data.synthetic.ensure_synthetic`, generated into
  the cache the first time, one folder per size and version), or a synthetic folder given as ``data_dir``.
  Categories: its ``categories.csv`` (or the ``categories`` file, when given).
* ``"cornell"`` — :func:`~mtf_grasp_app.data.cornell.read_cornell` on ``data_dir``. Categories: the
  ``categories`` file, picked by its name — ``*.csv`` is a categories CSV, ``z.txt`` (any
  ``*.txt``) Cornell's object table whose descriptions are mapped to the paper's classes; without
  one, ``data_dir/categories.csv`` then ``data_dir/z.txt`` are tried, and failing both each
  sample's object id is its category (with a warning).
* ``"jacquard"`` — :func:`~mtf_grasp_app.data.jacquard.read_jacquard` (perfect depth) on
  ``data_dir``, no crop (the whole image is resized; ``crop_size`` is ignored). Categories: the
  ``categories`` CSV, else ``data_dir/categories.csv``, else the object (ShapeNet) id.
* ``"folder"`` — :func:`~mtf_grasp_app.data.folder.read_folder` on ``data_dir``: a robot's own
  recordings (``<name>_rgb.png``, ``<name>_depth.png|.tiff|.npy``, ``<name>_grasps.cornell.txt|.jacquard.txt``),
  cropped as Cornell's. Categories: the ``categories`` CSV, else ``data_dir/categories.csv``, else the
  object id (the sample's folder name).

The test set is held out first (:mod:`mtf_grasp_app.data.splits`), on the whole dataset; only the
training part is ever partitioned to robots. Results are memoised in-process by their spec (with
its paths resolved), so simulated robots sharing a process load and split the data once.
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mtf_grasp_app.data.categories import (
    PAPER_CLASSES,
    assign_categories,
    categories_from_z_txt,
    object_ids_from_z_txt,
    read_categories_csv,
)
from mtf_grasp_app.data.cornell import read_cornell
from mtf_grasp_app.data.folder import read_folder
from mtf_grasp_app.data.jacquard import read_jacquard
from mtf_grasp_app.data.preprocess import PreparedArrays, prepare
from mtf_grasp_app.data.samples import SampleFiles
from mtf_grasp_app.data.specs import DATASETS, DataSpec
from mtf_grasp_app.data.splits import SPLITS, fold_indices, split_indices
from mtf_grasp_app.data.synthetic import ensure_synthetic
from mtf_grasp_app.errors import DataError

__all__ = ["DATASETS", "DataSpec", "DataSplits", "clear_loaded", "dataset_categories", "dataset_records",
           "fold_object_ids", "fold_unit", "held_out_indices", "load_data"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class DataSplits:
    """A dataset, preprocessed and split.

    Attributes
    ----------
    train, test : PreparedArrays
        The two disjoint parts, each with its ``categories``.
    classes : tuple of str
        Categories present in the dataset: the paper's class order when they are all paper
        classes, else sorted.
    train_categories : list of str
        Category of each training sample (``train.categories``), what robots are partitioned by.
    dataset : str
        Dataset name.
    source : Path
        Folder the samples were read from.
    """

    train: PreparedArrays
    test: PreparedArrays
    classes: tuple[str, ...]
    train_categories: list[str]
    dataset: str
    source: Path


def clear_loaded() -> None:
    """Forget the in-process memo of :func:`load_data` (e.g. after files changed)."""
    _load_resolved.cache_clear()


def _existing_dir(data_dir: str, dataset: str) -> Path:
    if not data_dir:
        raise ValueError(f"dataset {dataset!r} needs data_dir (the dataset folder); none was given")
    path = Path(data_dir).expanduser()
    if not path.is_dir():
        raise FileNotFoundError(f"data_dir for dataset {dataset!r} not found: {path}")
    return path


def _mapping_from_file(path: Path, dataset: str) -> dict[str, str]:
    """Read a categories file, choosing the format by its name."""
    if not path.is_file():
        raise FileNotFoundError(f"categories file for dataset {dataset!r} not found: {path}")
    suffix = path.suffix.lower()
    if suffix == ".csv":
        return read_categories_csv(path)
    z_txt_read = dataset in ("synthetic", "cornell")  # z.txt keys Cornell's pcdXXXX ids
    if suffix == ".txt" and z_txt_read:
        return categories_from_z_txt(path)
    expected = "a .csv file or Cornell's z.txt" if z_txt_read else "a .csv file"
    raise DataError(f"categories file {path}: unknown format, expected {expected}")


def _categories(
    records: list[SampleFiles], dataset: str, root: Path, categories: str
) -> tuple[list[str], str]:
    """Category per record and a description of where they came from."""
    if categories:
        candidates = [Path(categories).expanduser()]
    elif dataset in ("jacquard", "folder"):
        candidates = [root / "categories.csv"]
    else:
        candidates = [root / "categories.csv", root / "z.txt"]
    for path in candidates:
        # An explicit file must exist; the defaults are only tried.
        if categories or path.is_file():
            return assign_categories(records, _mapping_from_file(path, dataset), source=path), str(path)
    if dataset == "synthetic":
        raise FileNotFoundError(f"synthetic dataset {root} has no categories.csv")
    logger.warning("%s: no categories file (%s); each sample's object id is used as its category",
                   root, " or ".join(p.name for p in candidates))
    return [r.object_id for r in records], "object ids"


def _class_order(categories: list[str]) -> tuple[str, ...]:
    present = set(categories)
    if present <= set(PAPER_CLASSES):
        return tuple(c for c in PAPER_CLASSES if c in present)
    return tuple(sorted(present))


def _read_records(spec: DataSpec) -> tuple[list[SampleFiles], Path]:
    dataset, data_dir = spec.dataset, spec.data_dir
    if dataset == "synthetic":
        if not data_dir:
            # Generated into the cache the first time, one folder per size and version (robots
            # sharing a machine find the folder the server or the first robot wrote).
            root = Path(ensure_synthetic(seed=0, num_images=spec.synthetic_images, version=spec.synthetic_version))
        else:
            root = _existing_dir(data_dir, dataset)
        return read_cornell(root), root
    if dataset == "cornell":
        root = _existing_dir(data_dir, dataset)
        return read_cornell(root), root
    if dataset == "jacquard":
        root = _existing_dir(data_dir, dataset)
        return read_jacquard(root, depth="perfect"), root
    if dataset == "folder":
        root = _existing_dir(data_dir, dataset)
        return read_folder(root), root
    raise ValueError(f"unknown dataset {dataset!r}; expected one of {', '.join(DATASETS)}")


def dataset_records(spec: DataSpec) -> tuple[list[SampleFiles], Path]:
    """The records :func:`load_data` prepares for ``spec``, in its order, and their folder.

    Only the files are indexed (no pixels read): what a caller needs to go back from a prepared
    sample (its ``sample_id``) to its image files and its rectangles in original pixels.

    Raises
    ------
    ValueError, FileNotFoundError
        As :func:`load_data`.
    """
    if spec.dataset not in DATASETS:
        raise ValueError(f"unknown dataset {spec.dataset!r}; expected one of {', '.join(DATASETS)}")
    resolved = spec.resolved()
    return _read_records(resolved)


def dataset_categories(spec: DataSpec, records: list[SampleFiles], root: Path) -> tuple[list[str], str]:
    """Each record's category as :func:`load_data` assigns it, and where they came from (a file, or "object ids").

    Raises
    ------
    ValueError, FileNotFoundError
        The categories file is missing (when named), malformed, or lacks a record's sample id.
    """
    return _categories(records, spec.dataset, root, spec.resolved().categories)


def load_data(spec: DataSpec) -> DataSplits:
    """Load a grasp dataset, preprocessed (disk-cached) and split into train and test.

    Parameters
    ----------
    spec : DataSpec
        The dataset, its preprocessing and its split (``RunSettings.data``).

    Returns
    -------
    DataSplits
        The same object for the same spec within one process.

    Raises
    ------
    ValueError
        Unknown dataset or split, missing ``data_dir``, no samples, bad categories file.
    FileNotFoundError
        ``data_dir`` or the categories file does not exist.
    """
    if spec.dataset not in DATASETS:
        raise ValueError(f"unknown dataset {spec.dataset!r}; expected one of {', '.join(DATASETS)}")
    if spec.split not in SPLITS:
        raise ValueError(f"unknown split {spec.split!r}; expected one of {', '.join(SPLITS)}")
    return _load_resolved(spec.resolved())


@functools.cache
def _load_resolved(spec: DataSpec) -> DataSplits:
    records, root = _read_records(spec)
    if not records:
        raise DataError(f"dataset {spec.dataset!r} at {root} has no usable sample")
    labels, label_source = _categories(records, spec.dataset, root, spec.categories)
    prepared = prepare(
        records,
        image_size=spec.image_size,
        crop_size=spec.input_crop_size,
        categories=labels,
    )
    train_idx, test_idx = held_out_indices(spec, prepared)
    train, test = prepared.subset(train_idx), prepared.subset(test_idx)
    data = DataSplits(
        train=train,
        test=test,
        classes=_class_order(labels),
        train_categories=list(train.categories or []),
        dataset=spec.dataset,
        source=root,
    )
    protocol = f"fold {spec.fold + 1} of {spec.folds} by {fold_unit(spec)}" if spec.folds else spec.split
    logger.info("%s data %s: %d train / %d test (%s), %d categories from %s", spec.dataset, root, len(train),
                len(test), protocol, len(data.classes), label_source)
    return data


def fold_unit(spec: DataSpec) -> str:
    """What a fold of ``spec`` keeps together (:data:`~.splits.FOLD_BY`): ``object`` for object-wise splits."""
    return "object" if spec.split == "object-wise" else "image"


def fold_object_ids(spec: DataSpec, images: PreparedArrays) -> list[str]:
    """Each image's object: from ``objects`` or a ``categories`` z.txt when given, else as the reader set it.

    The Cornell reader takes objects from ``data-dir/z.txt``; a ``z.txt`` named as ``objects``, or as
    ``categories`` elsewhere (as in Cornell's own layout, one per sub-folder), names them too. An image
    the file does not list is its own object.
    """
    z_txt = Path(spec.objects).expanduser() if spec.objects else None
    categories = Path(spec.categories).expanduser() if spec.categories else None
    if z_txt is None and categories is not None and categories.suffix.lower() == ".txt":
        z_txt = categories
    if z_txt is not None and spec.dataset in ("synthetic", "cornell"):
        objects = object_ids_from_z_txt(z_txt)
        return [objects.get(sample, own) for sample, own in zip(images.sample_ids, images.object_ids, strict=True)]
    return list(images.object_ids)


def held_out_indices(spec: DataSpec, images: PreparedArrays) -> tuple[np.ndarray, np.ndarray]:
    """``(train_idx, test_idx)`` of ``images``: ``spec``'s split, or with ``folds`` its fold ``fold`` as test set.

    Fold ``k``'s test set is :func:`~.splits.fold_indices` part ``k`` (by image or by object, :func:`fold_unit`,
    objects from :func:`fold_object_ids`); the training set is every other image, so the robots' shares of it
    never hold a test image.

    Raises
    ------
    DataError
        Object-wise folds where no image has an object of its own (no z.txt), or more folds than images
        (objects).
    """
    if not spec.folds:
        return split_indices(spec.split, images.object_ids, spec.test_fraction, spec.seed)
    unit = fold_unit(spec)
    object_ids = fold_object_ids(spec, images)
    if unit == "object" and object_ids == list(images.sample_ids):
        raise DataError("object-wise folds need each image's object: put Cornell's z.txt in data-dir or name it "
                        "as run-config objects (or categories)")
    try:
        parts = fold_indices(unit, object_ids, spec.folds, spec.seed)
    except ValueError as err:
        raise DataError(f"run-config folds = {spec.folds}: {err}") from err
    test_idx = parts[spec.fold]
    return np.setdiff1d(np.arange(len(images)), test_idx).astype(np.int64), test_idx

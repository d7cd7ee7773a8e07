"""Cross-validation folds as a run's held-out set: run-config ``folds`` / ``fold`` / ``objects``."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from mtf_grasp_app.data.loading import fold_object_ids, load_data
from mtf_grasp_app.data.partitioning import shares
from mtf_grasp_app.errors import DataError
from mtf_grasp_app.settings import ConfigError, load_settings

# Four objects of three views each over the fixture's 12 images (pcd0100 .. pcd0111).
OBJECT_OF = {f"{100 + i:04d}": str(i // 3) for i in range(12)}


@pytest.fixture
def z_txt(tmp_path: Path) -> Path:
    path = tmp_path / "z.txt"
    path.write_text("".join(f"{image} {obj} thing{obj} 0\n" for image, obj in OBJECT_OF.items()))
    return path


def _settings(cornell_dir: Path, z_txt: Path, **keys: object):
    # two classes, alternating image by image, so every fold's training set holds both
    categories = z_txt.with_name("categories.csv")
    categories.write_text("sample_id,category\n" + "".join(
        f"pcd{image},{'tools' if int(image) % 2 else 'others'}\n" for image in OBJECT_OF))
    return load_settings({"dataset": "cornell", "data-dir": str(cornell_dir), "objects": str(z_txt),
                          "categories": str(categories), **keys})


@pytest.mark.parametrize(("keys", "key"), [({"folds": 1}, "folds"), ({"folds": -2}, "folds"),
                                           ({"folds": 3, "fold": 3}, "fold"), ({"folds": 3, "fold": -1}, "fold"),
                                           ({"fold": 1}, "fold")])
def test_bad_fold_keys_are_refused_naming_the_key(keys: dict[str, object], key: str) -> None:
    with pytest.raises(ConfigError) as error:
        load_settings(keys)
    assert error.value.key == key


def test_a_missing_objects_file_is_refused_naming_the_key(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as error:
        load_settings({"objects": str(tmp_path / "absent.txt")})
    assert error.value.key == "objects"


@pytest.mark.parametrize("split", ["object-wise", "image-wise"])
def test_every_image_is_in_exactly_one_folds_test_set(cornell_dir: Path, z_txt: Path, split: str) -> None:
    folds = 3
    tested: list[str] = []
    for fold in range(folds):
        data = load_data(_settings(cornell_dir, z_txt, split=split, folds=folds, fold=fold).data)
        assert not set(data.train.sample_ids) & set(data.test.sample_ids)
        assert len(data.train) + len(data.test) == 12
        tested += data.test.sample_ids
    assert sorted(tested) == sorted(f"pcd{image}" for image in OBJECT_OF)


def test_object_folds_never_split_an_object(cornell_dir: Path, z_txt: Path) -> None:
    for fold in range(4):
        data = load_data(_settings(cornell_dir, z_txt, split="object-wise", folds=4, fold=fold).data)
        test_objects = {OBJECT_OF[s[3:]] for s in data.test.sample_ids}
        train_objects = {OBJECT_OF[s[3:]] for s in data.train.sample_ids}
        assert len(test_objects) == 1 and len(data.test) == 3  # four objects of three views: one per fold
        assert not test_objects & train_objects


def test_the_fold_objects_come_from_the_objects_file(cornell_dir: Path, z_txt: Path) -> None:
    spec = _settings(cornell_dir, z_txt, split="object-wise", folds=2).data
    data = load_data(spec)
    assert fold_object_ids(spec, data.test) == [OBJECT_OF[s[3:]] for s in data.test.sample_ids]


@pytest.mark.parametrize("partitioning", ["quantity", "iid"])
def test_the_robots_shares_never_hold_a_test_image(cornell_dir: Path, z_txt: Path, partitioning: str) -> None:
    for fold in range(3):
        settings = _settings(cornell_dir, z_txt, split="object-wise", folds=3, fold=fold, partitioning=partitioning)
        data = load_data(settings.data)
        fleet = shares(data, settings.partition, 3)  # 8 training images: 7 robots would leave some empty
        shared = [data.train.sample_ids[row] for share in fleet for row in share.rows]
        assert sorted(shared) == sorted(data.train.sample_ids)  # the shares partition the training folds
        assert not set(shared) & set(data.test.sample_ids)


def test_folds_zero_keeps_the_usual_split(cornell_dir: Path, z_txt: Path) -> None:
    data = load_data(_settings(cornell_dir, z_txt, **{"test-fraction": 0.25}).data)
    assert len(data.test) == 3


def test_more_folds_than_objects_is_a_data_error(cornell_dir: Path, z_txt: Path) -> None:
    with pytest.raises(DataError, match="folds = 5"):
        load_data(_settings(cornell_dir, z_txt, split="object-wise", folds=5).data)


def test_the_categories_csv_does_not_name_objects(cornell_dir: Path, z_txt: Path) -> None:
    spec = _settings(cornell_dir, z_txt, split="object-wise", folds=2).data
    test = load_data(spec).test
    assert fold_object_ids(dataclasses.replace(spec, objects=""), test) == test.sample_ids


def test_object_folds_without_objects_are_a_data_error(cornell_dir: Path) -> None:
    settings = load_settings({"dataset": "cornell", "data-dir": str(cornell_dir), "split": "object-wise",
                              "folds": 2})
    with pytest.raises(DataError, match="object"):
        load_data(settings.data)


def test_a_fold_is_the_same_for_the_same_seed_and_moves_with_another(cornell_dir: Path, z_txt: Path) -> None:
    def test_ids(seed: int) -> list[str]:
        spec = _settings(cornell_dir, z_txt, split="image-wise", folds=3, seed=seed).data
        return list(load_data(spec).test.sample_ids)

    assert test_ids(0) == test_ids(0)
    assert np.any([test_ids(0) != test_ids(seed) for seed in (1, 2, 3)])

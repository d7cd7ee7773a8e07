"""The built-in synthetic set's size: a run-config key, part of the data's identity."""

from __future__ import annotations

from pathlib import Path

import pytest

import mtf_grasp_app.data.loading as loading
from mtf_grasp_app.settings import ConfigError, RunSettings, load_settings
from tests.helpers import serve_builtin_set_from


def test_synthetic_images_reaches_the_data_spec_and_defaults_to_the_paper_set() -> None:
    assert RunSettings().synthetic_images == 885
    assert RunSettings().data.synthetic_images == 885
    assert load_settings({"synthetic-images": 9900}, check_paths=False).data.synthetic_images == 9900


@pytest.mark.parametrize("bad", [6, 9901])
def test_synthetic_images_out_of_range_names_the_key(bad: int) -> None:
    with pytest.raises(ConfigError, match=r"run config 'synthetic-images': must be in \[7, 9900\]"):
        load_settings({"synthetic-images": bad}, check_paths=False)


def test_each_size_is_its_own_dataset_and_matters_only_for_the_built_in_set(
    tiny_synthetic: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    asked = serve_builtin_set_from(tiny_synthetic, monkeypatch)
    base = load_settings({"image-size": 32}, check_paths=False)
    first = loading.load_data(base.replace(synthetic_images=28).data)
    assert loading.load_data(base.replace(synthetic_images=28).data) is first  # memoised per size
    loading.load_data(base.replace(synthetic_images=29).data)
    assert [size for size, _ in asked] == [28, 29]
    # a synthetic folder of one's own: the size is not asked for and does not split the memo
    own = base.replace(data_dir=str(tiny_synthetic))
    assert loading.load_data(own.replace(synthetic_images=50).data) is loading.load_data(own.data)
    assert len(asked) == 2


def test_synthetic_version_reaches_the_data_spec_and_defaults_to_every_look_alike() -> None:
    assert RunSettings().synthetic_version == 3
    assert RunSettings().data.builtin_version == 3
    assert load_settings({"synthetic-version": 1}, check_paths=False).data.synthetic_version == 1
    # a folder of one's own has its own labels: no built-in version is recorded for it
    assert RunSettings(data_dir="/somewhere").data.builtin_version is None


@pytest.mark.parametrize("bad", [0, 4])
def test_synthetic_version_out_of_range_names_the_key(bad: int) -> None:
    with pytest.raises(ConfigError, match=r"run config 'synthetic-version': must be one of 1, 2, 3"):
        load_settings({"synthetic-version": bad}, check_paths=False)


def test_each_version_is_its_own_dataset_and_matters_only_for_the_built_in_set(
    tiny_synthetic: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    asked = serve_builtin_set_from(tiny_synthetic, monkeypatch)
    base = load_settings({"image-size": 32, "synthetic-images": 28}, check_paths=False)
    first = loading.load_data(base.data)
    version_1 = loading.load_data(base.replace(synthetic_version=1).data)
    assert version_1 is not first and loading.load_data(base.replace(synthetic_version=1).data) is version_1
    assert [version for _, version in asked] == [3, 1]
    own = base.replace(data_dir=str(tiny_synthetic))
    assert loading.load_data(own.replace(synthetic_version=1).data) is loading.load_data(own.data)
    assert len(asked) == 2

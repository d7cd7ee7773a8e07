"""The label ceiling: ground-truth rectangles through target rendering, decoding and the metric.

A perfect model predicts exactly the target maps, so decoding the targets of the held-out images
and scoring them is the best accuracy the pipeline allows. Anything below ~100 % is lost between
an annotation and its score, not by a model (docs/pipeline.md, "The label ceiling").
"""

from __future__ import annotations

import numpy as np
import pytest

from mtf_grasp_app.data.dataset import GraspDataset, mirror_grasps, rotate_grasps
from mtf_grasp_app.data.loading import clear_loaded, load_data
from mtf_grasp_app.grasp.decode import decode_grasps
from mtf_grasp_app.grasp.metric import is_grasp_success
from mtf_grasp_app.grasp.targets import render_targets
from mtf_grasp_app.grasp.training import oracle_accuracy
from tests.helpers import data_spec


@pytest.fixture(autouse=True)
def _forget_loaded():
    yield
    clear_loaded()


# Measured on this 28-image set: 27 at 96 px, 25 at 32 px (the misses are grasps a few pixels
# wide, whose predicted jaw of half the opening covers < 25 % of the annotated jaw). With the plain
# width blur the decoding used before, 32 px gave 20: the test would have caught it.
@pytest.mark.parametrize(("image_size", "at_least"), [(96, 27), (32, 25)])
def test_the_ground_truth_decodes_to_a_success_on_nearly_every_image(tiny_synthetic, image_size: int,
                                                                      at_least: int) -> None:
    data = load_data(data_spec(data_dir=tiny_synthetic, image_size=image_size, test_fraction=0.5))
    successes = sum(round(oracle_accuracy(GraspDataset(split)) * len(split)) for split in (data.train, data.test))
    assert successes >= at_least


@pytest.mark.parametrize("image_size", [96, 32])
def test_the_ceiling_holds_for_every_quarter_turn_of_the_augmentation(tiny_synthetic, image_size: int) -> None:
    data = load_data(data_spec(data_dir=tiny_synthetic, image_size=image_size))
    plain = GraspDataset(data.train)
    for index in range(len(plain)):
        truth = plain.ground_truth(index)
        expected = _oracle_success(truth, image_size)
        for turns in range(1, 4):
            rotated = rotate_grasps(truth, turns, image_size)
            assert _oracle_success(rotated, image_size) == expected, (index, turns)


@pytest.mark.parametrize("image_size", [96, 48, 32])
def test_mirrored_views_keep_the_ceiling(tiny_synthetic, image_size: int) -> None:
    # Not exact per image: a mirrored rectangle's raster differs from the mirrored raster where its
    # edges cross pixel centres, so near-ties between two peaks may flip. That the input moves with
    # its rectangles is pinned in tests/data/test_loading.py.
    data = load_data(data_spec(data_dir=tiny_synthetic, image_size=image_size))
    plain = GraspDataset(data.train)
    truths = [plain.ground_truth(index) for index in range(len(plain))]
    unmirrored = sum(_oracle_success(truth, image_size) for truth in truths)
    for turns in range(4):
        views = [mirror_grasps(rotate_grasps(truth, turns, image_size), image_size) for truth in truths]
        mirrored = sum(_oracle_success(view, image_size) for view in views)
        assert mirrored >= unmirrored - 0.1 * len(truths), (turns, mirrored, unmirrored)


def _oracle_success(truth: np.ndarray, image_size: int) -> bool:
    decoded = decode_grasps(render_targets(truth, image_size))
    return bool(decoded) and is_grasp_success(decoded[0], truth)


@pytest.mark.parametrize("image_size", [96, 32])
def test_every_rectangle_centre_in_the_crop_lies_on_the_object(tiny_synthetic, image_size: int) -> None:
    # The crop and resize move the rectangles with the pixels: each positive's centre (on the object
    # in the original image, tests/data/test_synthetic.py) is nearer than the table in the input.
    data = load_data(data_spec(data_dir=tiny_synthetic, image_size=image_size))
    for split in (data.train, data.test):
        for inputs, rectangles in zip(split.inputs, split.grasps, strict=True):
            depth = inputs[0]
            table = np.median(depth)
            for x, y in np.rint(rectangles.mean(axis=1)).astype(int):
                if 0 <= x < image_size and 0 <= y < image_size:
                    assert depth[y, x] < table, (x, y)

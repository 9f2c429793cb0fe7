"""Object colours borrowed by the empty negatives of a training batch."""
import numpy as np
import pytest

from pointvotenet.config import ConfigError, from_dict
from pointvotenet.training.colour_borrowing import RGB_COLUMNS, borrow_object_colours
from pointvotenet.training.training_data import Examples


def _batch(seed=0):
    rng = np.random.default_rng(seed)
    kinds = np.array([0, 1, 2, 3, 4, 5, 1, 5], np.int8)
    classes = np.isin(kinds, (0, 3, 4)).astype(np.int64)
    features = rng.normal(size=(len(kinds), 40, 10)).astype(np.float32)
    features[..., RGB_COLUMNS] = rng.uniform(0.1, 0.9, (len(kinds), 40, 3))
    labels = np.where(classes[:, None] == 1, rng.integers(0, 4, (len(kinds), 40)), 0)
    labels[2, :10] = 2  # a hard negative holds object points
    features[classes == 1, :, RGB_COLUMNS] = [0.9, 0.1, 0.1]  # the object is red
    features[classes == 1, :3, RGB_COLUMNS] = [0.1, 0.9, 0.1]  # but for a few green points
    return Examples(features, labels, classes, np.zeros(len(kinds), np.int64), kinds)


def test_empty_negatives_take_the_object_colours_of_the_batch_and_nothing_else_changes():
    batch = _batch()
    out = borrow_object_colours(batch, 1.0, np.random.default_rng(0))
    changed = np.flatnonzero(np.any(out.features != batch.features, axis=(1, 2)))
    assert changed.tolist() == [1, 5, 6, 7]  # the easy and mixed negatives, all of them
    assert np.array_equal(out.features[..., :7], batch.features[..., :7])
    assert out.classes is batch.classes
    # Only the positives' object points give colours (red, a few green), not the hard negative's.
    taken = out.features[changed][..., RGB_COLUMNS].reshape(-1, 3)
    red = np.all(np.isclose(taken, [0.9, 0.1, 0.1]), axis=1)
    green = np.all(np.isclose(taken, [0.1, 0.9, 0.1]), axis=1)
    assert (red | green).all() and red.mean() > 0.5


def test_no_borrowing_without_a_share_or_without_colours():
    batch = _batch()
    assert borrow_object_colours(batch, 0.0, np.random.default_rng(0)) is batch
    grey = _batch()
    grey.features = grey.features[..., :7]
    assert borrow_object_colours(grey, 1.0, np.random.default_rng(0)) is grey


def test_the_share_is_a_fraction():
    assert from_dict({"training": {"colour_borrow_fraction": 0.5}}).training.colour_borrow_fraction == 0.5
    with pytest.raises(ConfigError, match="colour_borrow_fraction"):
        from_dict({"training": {"colour_borrow_fraction": 1.5}}, "mine.yaml")


def test_painted_negatives_are_left_out_of_the_segmenter_loss():
    batch = _batch()
    out = borrow_object_colours(batch, 1.0, np.random.default_rng(0))
    assert (out.labels[[1, 5, 6, 7]] == -100).all() and np.array_equal(out.labels[[0, 2, 3, 4]], batch.labels[[0, 2, 3, 4]])

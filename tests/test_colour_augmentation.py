"""The photometric augmentation of training batches."""
import numpy as np
import pytest

from pointvotenet.colour_augmentation import RGB_COLUMNS, augment_colours, is_active
from pointvotenet.config import ConfigError, TrainingConfig, from_dict


def _features(count=6, points=50, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(count, points, 10)).astype(np.float32)
    x[..., RGB_COLUMNS] = rng.uniform(0.1, 0.9, (count, points, 3))
    return x


def _strong() -> TrainingConfig:
    return TrainingConfig(colour_brightness_sigma=0.3, colour_channel_sigma=0.15, colour_saturation_min=0.3,
                          colour_saturation_max=1.3)


def test_the_defaults_change_nothing():
    x = _features()
    assert not is_active(TrainingConfig())
    assert augment_colours(x, TrainingConfig(), np.random.default_rng(0)) is x


def test_only_colours_change_each_example_its_own_way_and_stay_in_range():
    x = _features()
    out = augment_colours(x, _strong(), np.random.default_rng(1))
    assert np.array_equal(out[..., :7], x[..., :7])
    assert out.min() >= -10 and (out[..., RGB_COLUMNS] >= 0).all() and (out[..., RGB_COLUMNS] <= 1).all()
    assert not np.allclose(out[..., RGB_COLUMNS], x[..., RGB_COLUMNS], atol=0.02)
    # One change per example: the ratio of new to old red is nearly constant inside an example
    # (saturation moves it a little), and differs between examples.
    ratio = np.median(out[..., 7] / x[..., 7], axis=1)
    assert np.ptp(ratio) > 0.1
    again = augment_colours(x, _strong(), np.random.default_rng(1))
    assert np.array_equal(out, again)


def test_saturation_zero_leaves_the_grey_of_each_point():
    x = _features()
    grey = TrainingConfig(colour_saturation_min=0.0, colour_saturation_max=0.0)
    out = augment_colours(x, grey, np.random.default_rng(2))[..., RGB_COLUMNS]
    assert np.allclose(out[..., 0], out[..., 1]) and np.allclose(out[..., 1], out[..., 2])
    luma = x[..., RGB_COLUMNS] @ np.array([0.299, 0.587, 0.114], np.float32)
    assert np.allclose(out[..., 0], luma, atol=1e-6)


def test_features_without_colour_are_returned_as_they_are():
    x = _features()[..., :7]
    assert augment_colours(x, _strong(), np.random.default_rng(0)) is x


def test_a_saturation_range_upside_down_is_refused():
    with pytest.raises(ConfigError, match="colour_saturation_min"):
        from_dict({"training": {"colour_saturation_min": 1.2, "colour_saturation_max": 0.8}})


def _batch(seed=0):
    from pointvotenet.training_data import Examples

    rng = np.random.default_rng(seed)
    kinds = np.array([0, 1, 2, 3, 4, 5, 1, 5], np.int8)
    classes = np.isin(kinds, (0, 3, 4)).astype(np.int64)
    features = _features(len(kinds), 40, seed)
    labels = np.where(classes[:, None] == 1, rng.integers(0, 4, (len(kinds), 40)), 0)
    labels[2, :10] = 2  # a hard negative holds object points
    features[classes == 1, :, RGB_COLUMNS] = [0.9, 0.1, 0.1]  # the object is red
    features[classes == 1, :3, RGB_COLUMNS] = [0.1, 0.9, 0.1]  # but for a few green points
    return Examples(features, labels, classes, np.zeros(len(kinds), np.int64), kinds)


def test_empty_negatives_take_the_object_colours_of_the_batch_and_nothing_else_changes():
    from pointvotenet.colour_augmentation import borrow_object_colours

    batch = _batch()
    out = borrow_object_colours(batch, TrainingConfig(colour_borrow_fraction=1.0), np.random.default_rng(0))
    changed = np.flatnonzero(np.any(out.features != batch.features, axis=(1, 2)))
    assert changed.tolist() == [1, 5, 6, 7]  # the easy and mixed negatives, all of them
    assert np.array_equal(out.features[..., :7], batch.features[..., :7])
    assert out.labels is batch.labels and out.classes is batch.classes
    # Only the positives' object points give colours (red, a few green), not the hard negative's.
    taken = out.features[changed][..., RGB_COLUMNS].reshape(-1, 3)
    red = np.all(np.isclose(taken, [0.9, 0.1, 0.1]), axis=1)
    green = np.all(np.isclose(taken, [0.1, 0.9, 0.1]), axis=1)
    assert (red | green).all() and red.mean() > 0.5


def test_no_borrowing_without_a_share_or_without_colours():
    from pointvotenet.colour_augmentation import borrow_object_colours

    batch = _batch()
    assert borrow_object_colours(batch, TrainingConfig(), np.random.default_rng(0)) is batch
    grey = _batch()
    grey.features = grey.features[..., :7]
    assert borrow_object_colours(grey, TrainingConfig(colour_borrow_fraction=1.0), np.random.default_rng(0)) is grey

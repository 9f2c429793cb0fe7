"""Colour changes of training batches (ours; the paper trains on the colours as given).

On the real LINEMOD frame a classifier trained on renders fires on clutter that holds the
mixture of its object's colours, whatever its shape (docs/design.md, "Object colours on
clutter"). Two changes, both drawn afresh every time an example is batched, so the cached
examples stay as built; both were measured there and neither is on in a preset.

A photometric change per example (:func:`augment_colours`), on its RGB columns:

- saturation: each colour moves towards or away from its grey (luminance) by a factor drawn
  uniformly from ``[colour_saturation_min, colour_saturation_max]``;
- white balance: each channel is scaled by ``exp(N(0, colour_channel_sigma))``;
- brightness: all channels are scaled by ``exp(N(0, colour_brightness_sigma))``;

then clipped to [0, 1]. Geometry columns are not touched.

And object colours on clutter (:func:`borrow_object_colours`): a share
``colour_borrow_fraction`` of the negatives that hold no object point (easy and mixed ones)
take their colours from the object points of a positive of the same batch, each point the
colour of the nearest object point once both are centred and the object is turned at random.
Such a negative has the object's colours in coherent patches on a geometry that is not the
object's, so colour alone cannot make a sphere the object. With the default values nothing
changes.
"""
from __future__ import annotations

import numpy as np

from pointvotenet.config import TrainingConfig
from pointvotenet.synth.palette import LUMA
from pointvotenet.training_data import Examples

# The grey a saturation change moves towards: the luma of each colour.
_LUMA32 = LUMA.astype(np.float32)
# Point rows are xyz, normal, curvature, then r, g, b (training_data).
RGB_COLUMNS = slice(7, 10)


def is_active(training: TrainingConfig) -> bool:
    """Does ``training``'s photometric change do anything?"""
    return (training.colour_brightness_sigma > 0 or training.colour_channel_sigma > 0
            or (training.colour_saturation_min, training.colour_saturation_max) != (1.0, 1.0))


def augment_colours(features: np.ndarray, training: TrainingConfig, rng: np.random.Generator) -> np.ndarray:
    """A copy of ``(B, N, C)`` example features with each example's colours changed at random.

    Features without colour columns (``C`` = 7, trained with ``--no-rgb``) come back unchanged.
    """
    if features.shape[-1] < RGB_COLUMNS.stop or not is_active(training):
        return features
    count = len(features)
    out = np.array(features, np.float32, copy=True)
    rgb = out[..., RGB_COLUMNS]
    grey = rgb @ _LUMA32
    saturation = rng.uniform(training.colour_saturation_min, training.colour_saturation_max, (count, 1, 1))
    gain = np.exp(rng.normal(0.0, training.colour_channel_sigma, (count, 1, 3))
                  + rng.normal(0.0, training.colour_brightness_sigma, (count, 1, 1)))
    rgb = (grey[..., None] + saturation * (rgb - grey[..., None])) * gain
    out[..., RGB_COLUMNS] = np.clip(rgb, 0.0, 1.0)
    return out


# Example kinds without any object point (training_data.Examples.kinds): easy and mixed negatives.
_EMPTY_KINDS = (1, 5)


def borrow_object_colours(batch: Examples, training: TrainingConfig, rng: np.random.Generator) -> Examples:
    """``batch`` with some of its empty negatives painted in the colours of its positives' object
    points (a new features array; the batch's other fields are shared). Unchanged without colour
    columns, without positives or with ``colour_borrow_fraction`` 0."""
    from scipy.spatial import cKDTree
    from scipy.spatial.transform import Rotation

    features = batch.features
    if training.colour_borrow_fraction <= 0 or features.shape[-1] < RGB_COLUMNS.stop:
        return batch
    donors = [i for i in np.flatnonzero(batch.classes == 1) if (batch.labels[i] > 0).any()]
    empty = np.flatnonzero(np.isin(batch.kinds, _EMPTY_KINDS))
    takers = empty[rng.random(len(empty)) < training.colour_borrow_fraction]
    if not donors or not len(takers):
        return batch
    out = np.array(features, np.float32, copy=True)
    for taker in takers:
        donor = donors[rng.integers(len(donors))]
        on_object = batch.labels[donor] > 0
        xyz = features[donor, on_object, :3].astype(np.float64)
        xyz = Rotation.random(random_state=rng).apply(xyz - xyz.mean(axis=0))
        own = features[taker, :, :3].astype(np.float64)
        nearest = cKDTree(xyz).query(own - own.mean(axis=0), workers=1)[1]
        out[taker, :, RGB_COLUMNS] = features[donor, on_object][nearest][:, RGB_COLUMNS]
    return Examples(out, batch.labels, batch.classes, batch.groups, batch.kinds)

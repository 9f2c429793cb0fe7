"""Object colours on clutter: negatives painted in the colours of the object (ours).

On the real LINEMOD frame a classifier trained on renders fires on clutter that holds the
mixture of its object's colours, whatever its shape (docs/design.md, "Object colours on
clutter"). Here a share ``colour_borrow_fraction`` of a batch's negatives that hold no object
point (easy and mixed ones) take their colours from the object points of a positive of the
same batch: each point the colour of the nearest object point, once both are centred and the
object is turned at random. Such a negative has the object's colours in coherent patches on
a geometry that is not the object's, so colour alone cannot make a sphere the object. Drawn
afresh every time a batch is made, so the cached examples stay as built.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from pointvotenet.training.training_data import Examples

# Point rows are xyz, normal, curvature, then r, g, b (training_data).
RGB_COLUMNS = slice(7, 10)
# Example kinds without any object point (Examples.kinds): easy and mixed negatives.
EMPTY_KINDS = (1, 5)
# The experiment of session 38: the painted negatives' points left out of the segmenter's loss.
SEGMENTER_IGNORES = True
IGNORED = -100  # torch's cross_entropy ignore_index


def borrow_object_colours(batch: Examples, fraction: float, rng: np.random.Generator) -> Examples:
    """``batch`` with a share ``fraction`` of its empty negatives painted in the colours of its
    positives' object points (a new features array; the other fields are shared). Unchanged
    without colour columns, without positives or with ``fraction`` 0."""
    features = batch.features
    if fraction <= 0 or features.shape[-1] < RGB_COLUMNS.stop:
        return batch
    donors = [i for i in np.flatnonzero(batch.classes == 1) if (batch.labels[i] > 0).any()]
    empty = np.flatnonzero(np.isin(batch.kinds, EMPTY_KINDS))
    takers = empty[rng.random(len(empty)) < fraction]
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
    labels = batch.labels
    if SEGMENTER_IGNORES:  # the classifier learns from them, the segmenter's labels do not
        labels = np.array(labels, copy=True)
        labels[takers] = IGNORED
    return Examples(out, labels, batch.classes, batch.groups, batch.kinds)

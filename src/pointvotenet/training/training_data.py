"""Training-set generation exactly as the paper describes it (section 2.2, "Training").

Per annotated instance: scene points within 1 cm of the posed model are foreground (label:
the nearest keypoint), beyond 2 cm background, the band between is discarded. 20 positives
(spheres of 0.6 x the bounding-box diagonal around random visible foreground points), 20 easy
negatives (spheres holding no foreground point), 10 hard negatives (near the object, labels
kept, class 0); then 60 augmented examples: 20 positives on a swapped background (object
shifted a little, keypoint segments removed, background shifted by up to half the diagonal,
cut to the sphere), 20 positives without background, 20 negatives of mixed backgrounds.
Every example holds N points, centred on its centroid, jittered with Gaussian noise.

Point rows while building: ``[x, y, z, nx, ny, nz, curvature, (r, g, b,) label]``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from pointvotenet.config import SamplingConfig, TrainingConfig
from pointvotenet.geometry.features import SceneCloud
from pointvotenet.geometry.neighbourhoods import RadiusIndex, sphere_neighbourhoods
from pointvotenet.geometry.transforms import apply
from pointvotenet.model.keypoints import ObjectModel


@dataclass
class Examples:
    """A set of training examples.

    Attributes:
        features: ``(E, N, C) float32``: centred xyz (m), normal, curvature[, rgb].
        labels: ``(E, N) int64``: 0 background, 1..K keypoint labels.
        classes: ``(E,) int64``: 1 object present, 0 not.
        groups: ``(E,) int64``: the source frame's index (for frame-wise validation splits).
        kinds: ``(E,) int8``: 0 positive, 1 easy, 2 hard negative, 3 swapped, 4 no background, 5 mixed.
    """

    features: np.ndarray
    labels: np.ndarray
    classes: np.ndarray
    groups: np.ndarray
    kinds: np.ndarray

    def __len__(self) -> int:
        return len(self.classes)

    @staticmethod
    def concatenate(parts: list["Examples"]) -> "Examples":
        return Examples(*(np.concatenate([getattr(p, f) for p in parts]) for f in ("features", "labels", "classes", "groups", "kinds")))

    def subset(self, index: np.ndarray) -> "Examples":
        return Examples(self.features[index], self.labels[index], self.classes[index], self.groups[index], self.kinds[index])


@dataclass
class Segmentation:
    """Per-scene-point labels for one frame: ``labels`` (N,) 0 bg / 1..K, ``keep`` (N,) bool (not in the band)."""

    labels: np.ndarray
    keep: np.ndarray

    @property
    def foreground(self) -> np.ndarray:
        return self.keep & (self.labels > 0)


def label_scene(scene: SceneCloud, model: ObjectModel, T_cam_models: list[np.ndarray], fg_m: float, bg_m: float) -> Segmentation:
    """Foreground/background/band labels of scene points for all instances of one object."""
    posed = np.concatenate([apply(T, model.surface_points) for T in T_cam_models])
    labels = np.tile(model.surface_labels, len(T_cam_models))
    distance, nearest = cKDTree(posed).query(scene.points, distance_upper_bound=bg_m, workers=-1)
    fg = distance < fg_m
    out = np.zeros(len(scene), np.int64)
    out[fg] = labels[nearest[fg]]
    keep = fg | ~np.isfinite(distance)  # beyond bg_m: the query found nothing
    return Segmentation(out, keep)


def instance_examples(
    scene: SceneCloud,
    segmentation: Segmentation,
    model: ObjectModel,
    training: TrainingConfig,
    sampling: SamplingConfig,
    use_rgb: bool,
    rng: np.random.Generator,
    group: int = 0,
) -> Examples | None:
    """The 50 + 60 examples of one annotated instance (None when it has no visible foreground)."""
    keep = segmentation.keep
    rows = np.concatenate([scene.point_features(use_rgb)[keep], segmentation.labels[keep, None].astype(np.float32)], axis=1)
    points = rows[:, :3].astype(np.float64)
    fg = np.flatnonzero(rows[:, -1] > 0)
    if len(fg) == 0:
        return None
    radius = sampling.radius_diagonal_factor * model.diagonal_m
    n = sampling.num_points
    # Only whether a point lies within the radius (or 0.3 of it) of the object is asked: the
    # search stops at the radius (inf beyond), much faster than the exact distance of every point.
    distance_to_object = cKDTree(points[fg]).query(points, distance_upper_bound=radius, workers=-1)[0]
    index = RadiusIndex(points, radius)  # one for the three kinds of sphere

    def spheres(candidates: np.ndarray, count: int) -> list[np.ndarray]:
        if len(candidates) == 0 or count == 0:
            return []
        centres = points[rng.choice(candidates, count, replace=len(candidates) < count)]
        nb = sphere_neighbourhoods(points, centres, radius, n, rng, index=index)
        return [rows[idx] for idx in nb.indices]

    positives = spheres(fg, training.positives_per_instance)
    easy = spheres(np.flatnonzero(distance_to_object > radius), training.easy_negatives_per_instance)
    # Hard negatives: centred off the object but near enough that the sphere holds part of it.
    hard = spheres(np.flatnonzero((distance_to_object > 0.3 * radius) & (distance_to_object < radius)),
                   training.hard_negatives_per_instance)
    for example in easy:
        example[:, -1] = 0  # no foreground by construction; be explicit
    built: list[tuple[np.ndarray, int, int]] = [(e, 1, 0) for e in positives]
    built += [(e, 0, 1) for e in easy] + [(e, 0, 2) for e in hard]
    shift = training.background_shift_diagonal_factor * model.diagonal_m
    # The object's points of each positive (a sphere sample can miss a sliver of foreground).
    objects = [o for o in (p[p[:, -1] > 0] for p in positives) if len(o)]
    if objects and easy:
        for k in range(training.background_swap_positives * training.background_swap_repeats):
            obj = objects[k % len(objects)]
            centre = obj[:, :3].mean(axis=0)
            obj = _remove_segments(obj, training.keypoint_segments_removed, rng)
            obj = _translate(obj, rng.uniform(-1, 1, 3) * training.object_shift_m)
            background = easy[rng.integers(len(easy))]
            background = _translate(background, centre - background[:, :3].mean(axis=0) + rng.uniform(-shift, shift, 3))
            mixed = _cut(np.concatenate([obj, background]), centre, radius)
            built.append((mixed, 1, 3))
    for k in range(training.no_background_positives if objects else 0):
        built.append((objects[k % len(objects)], 1, 4))
    for _ in range(training.mixed_background_negatives if len(easy) >= 2 else 0):
        a, b = (easy[i] for i in rng.choice(len(easy), 2, replace=False))
        a = _translate(a, -a[:, :3].mean(axis=0) + rng.uniform(-shift, shift, 3))
        b = _translate(b, -b[:, :3].mean(axis=0) + rng.uniform(-shift, shift, 3))
        built.append((_cut(np.concatenate([a, b]), np.zeros(3), radius), 0, 5))
    built = [(e, c, kind) for e, c, kind in built if len(e) > 0]
    features = np.stack([_finish(e, n, training, rng) for e, _, _ in built])
    return Examples(
        features=features[..., :-1].astype(np.float32),
        labels=features[..., -1].round().astype(np.int64),
        classes=np.array([c for _, c, _ in built], np.int64),
        groups=np.full(len(built), group, np.int64),
        kinds=np.array([k for _, _, k in built], np.int8),
    )


def _translate(rows: np.ndarray, offset: np.ndarray) -> np.ndarray:
    out = rows.copy()
    out[:, :3] += offset
    return out


def _cut(rows: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray:
    return rows[np.linalg.norm(rows[:, :3] - centre, axis=1) <= radius]


def _remove_segments(rows: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    present = np.unique(rows[:, -1])
    if count <= 0 or len(present) <= count:
        return rows
    gone = rng.choice(present, count, replace=False)
    return rows[~np.isin(rows[:, -1], gone)]


def _finish(rows: np.ndarray, n: int, training: TrainingConfig, rng: np.random.Generator) -> np.ndarray:
    """Resample to exactly n rows, centre xyz, jitter every feature column (not the label)."""
    pick = rng.choice(len(rows), n, replace=len(rows) < n)
    out = rows[pick].astype(np.float64)
    out[:, :3] -= out[:, :3].mean(axis=0)
    out[:, :3] += rng.normal(0.0, training.jitter_xyz_m, (n, 3))
    out[:, 3:-1] += rng.normal(0.0, training.jitter_feature, (n, out.shape[1] - 4))
    return out

"""Sphere neighbourhoods around many anchors at once, each resampled to exactly N points."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from pointvotenet.errors import InputError


@dataclass
class Neighbourhoods:
    """Attributes:
    indices: ``(A, N) int64`` indices into the scene points; rows with ``counts == 0`` are -1.
    counts: ``(A,) int64`` how many distinct scene points lay in each sphere (the real ones).
    """

    indices: np.ndarray
    counts: np.ndarray


def sphere_neighbourhoods(
    tree: cKDTree,
    anchors: np.ndarray,
    radius: float,
    num_points: int,
    rng: np.random.Generator,
) -> Neighbourhoods:
    """Draw exactly ``num_points`` indices uniformly from each anchor's sphere.

    Spheres holding at least ``num_points`` points are sampled without replacement; smaller
    ones with replacement (every real point kept once, the rest drawn at random).

    Args:
        tree: k-d tree over the scene points ``(M, 3)``, metres.
        anchors: ``(A, 3)`` sphere centres in the same frame.
        radius: sphere radius in metres (paper: 0.6 x the model's bounding-box diagonal).
        num_points: N, points per sample (paper: 2048).
        rng: the random generator (explicit, for reproducibility).

    Returns:
        :class:`Neighbourhoods`.
    """
    anchors = np.asarray(anchors, dtype=np.float64).reshape(-1, 3)
    if num_points < 1 or not radius > 0:
        raise InputError(f"need num_points >= 1 and radius > 0, got {num_points} and {radius}")
    lists = tree.query_ball_point(anchors, r=radius, workers=-1) if len(anchors) else []
    indices = np.full((len(anchors), num_points), -1, dtype=np.int64)
    counts = np.fromiter((len(l) for l in lists), dtype=np.int64, count=len(anchors))
    for a, members in enumerate(lists):
        c = counts[a]
        if c == 0:
            continue
        members = np.asarray(members, dtype=np.int64)
        if c >= num_points:
            indices[a] = members[rng.choice(c, num_points, replace=False)]
        else:
            indices[a, :c] = members
            indices[a, c:] = members[rng.integers(0, c, num_points - c)]
            indices[a] = indices[a, rng.permutation(num_points)]
    return Neighbourhoods(indices, counts)

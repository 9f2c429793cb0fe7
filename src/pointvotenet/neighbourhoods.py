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
    subset_oversample: float = 0.0,
) -> Neighbourhoods:
    """Draw exactly ``num_points`` indices uniformly from each anchor's sphere.

    Spheres holding at least ``num_points`` points are sampled without replacement; smaller
    ones with replacement (every real point kept once, the rest drawn at random).

    With ``subset_oversample`` > 0, large spheres are drawn from a random subset of the
    scene (each point kept with the probability that leaves about ``subset_oversample x
    num_points`` points in the median sphere): N points drawn without replacement from the
    subset's share of a sphere are a uniform N-subset of the sphere, so the samples are the
    same in distribution, while the k-d tree returns several times fewer indices. Spheres
    whose share falls short of N are queried in full.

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
    indices = np.full((len(anchors), num_points), -1, dtype=np.int64)
    if len(anchors) == 0:
        return Neighbourhoods(indices, np.zeros(0, dtype=np.int64))
    lists: list = [None] * len(anchors)
    if subset_oversample > 0:
        counts = np.asarray(tree.query_ball_point(anchors, r=radius, workers=-1, return_length=True), dtype=np.int64)
        typical = float(np.median(counts[counts > 0])) if (counts > 0).any() else 0.0
        fraction = subset_oversample * num_points / typical if typical > 0 else 1.0
        if fraction < 0.5:
            kept = np.flatnonzero(rng.random(tree.n) < fraction)
            shares = cKDTree(tree.data[kept]).query_ball_point(anchors, r=radius, workers=-1)
            for a, share in enumerate(shares):
                if len(share) >= num_points:
                    lists[a] = kept[np.asarray(share, dtype=np.int64)]
    rest = [a for a in range(len(anchors)) if lists[a] is None]
    if rest:
        for a, members in zip(rest, tree.query_ball_point(anchors[rest], r=radius, workers=-1)):
            lists[a] = np.asarray(members, dtype=np.int64)
    if subset_oversample <= 0:
        counts = np.fromiter((len(m) for m in lists), dtype=np.int64, count=len(anchors))
    for a, members in enumerate(lists):
        c = len(members)
        if c == 0:
            continue
        if c >= num_points:
            indices[a] = members[rng.choice(c, num_points, replace=False)]
        else:
            indices[a, :c] = members
            indices[a, c:] = members[rng.integers(0, c, num_points - c)]
            indices[a] = indices[a, rng.permutation(num_points)]
    return Neighbourhoods(indices, counts)

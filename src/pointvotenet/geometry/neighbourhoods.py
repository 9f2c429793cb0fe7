"""Sphere neighbourhoods around many anchors at once, each resampled to exactly N points.

Vectorised end to end: one multi-threaded fixed-radius search (Open3D's hash grid) returns
every (anchor, point) pair as flat arrays, and the sampling is a handful of array operations
on them, with no loop over anchors.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from pointvotenet.errors import InputError

# Spheres are searched first in a random share of the scene holding about this many times N
# points per typical sphere: 2 measured fastest on cluttered LM-O renders (70 ms against
# 107 ms at 4 and 130 ms with no subset, 1,500 anchors of 256 points, docs/results.md).
SUBSET_OVERSAMPLE = 2.0
# Fewer anchors than this are searched in the scene's own index at once: for the 16 spheres
# of the segmenter, the probe and the index of a random share cost more than the pairs they
# save (the segmentation stage of the eight LM-O objects 54-55 against 121-122 ms a frame).
SUBSET_MIN_ANCHORS = 64


@dataclass
class Neighbourhoods:
    """Attributes:
    indices: ``(A, N) int64`` indices into the scene points; rows with ``counts == 0`` are -1.
    counts: ``(A,) int64`` distinct scene points in each row: N, or all of a smaller sphere's.
    """

    indices: np.ndarray
    counts: np.ndarray


@dataclass
class RadiusPairs:
    """Every (query, point) pair closer than a radius, flat.

    Attributes:
        members: ``(P,) int64`` point indices; query q's are ``members[splits[q]:splits[q + 1]]``,
            in no particular order.
        splits: ``(Q + 1,) int64`` row offsets into ``members``.
    """

    members: np.ndarray
    splits: np.ndarray

    @property
    def counts(self) -> np.ndarray:
        """``(Q,) int64`` points per query."""
        return np.diff(self.splits)

    @property
    def rows(self) -> np.ndarray:
        """``(P,) int64`` the query of each pair."""
        return np.repeat(np.arange(len(self.splits) - 1), self.counts)


class RadiusIndex:
    """Open3D's multi-threaded fixed-radius search over one point set, built once and searched
    at any radius (exact at every radius: the cell size only moves the cost, and little).

    Building it is the expensive part (about 40 ms for the 120,000 points of a thinned
    cluttered frame; a search of 16 spheres then takes 0.3 ms), so a scene keeps one for all
    its searches.
    """

    def __init__(self, points: np.ndarray, cell_m: float = 0.01):
        import open3d as o3d

        self._o3d = o3d
        self.points = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        self._search = None
        if len(self.points):
            self._search = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(self.points))
            self._search.fixed_radius_index(cell_m)

    def __len__(self) -> int:
        return len(self.points)

    def pairs(self, queries: np.ndarray, radius: float) -> RadiusPairs:
        """All points strictly within ``radius`` (metres) of each query."""
        queries = np.ascontiguousarray(queries, dtype=np.float64).reshape(-1, 3)
        if self._search is None or len(queries) == 0:
            return RadiusPairs(np.zeros(0, np.int64), np.zeros(len(queries) + 1, np.int64))
        members, _, splits = self._search.fixed_radius_search(self._o3d.core.Tensor(queries), radius, sort=False)
        return RadiusPairs(members.numpy().astype(np.int64, copy=False), splits.numpy().astype(np.int64, copy=False))


def radius_pairs(points: np.ndarray, queries: np.ndarray, radius: float) -> RadiusPairs:
    """All points strictly within ``radius`` of each query (metres, one frame), from a
    :class:`RadiusIndex` built for this one search."""
    return RadiusIndex(points, radius).pairs(queries, radius)


def member_covariances(points: np.ndarray, pairs: RadiusPairs) -> np.ndarray:
    """``(Q, 3, 3)`` covariance (divided by the count; 0 for no member) of each query's member
    points, from one sparse product of the query-by-point incidence matrix: the sums of the
    members and of the six distinct entries of their outer products, on points relative to
    their mean (which keeps the cancellation in ``E[pp^T] - E[p]E[p]^T`` below 1e-10 of a
    millimetre-sized covariance)."""
    import torch

    centred = points - points.mean(axis=0)
    i, j = np.triu_indices(3)  # the six distinct entries of the symmetric outer products
    moments = torch.from_numpy(np.concatenate([centred, centred[:, i] * centred[:, j]], axis=1))
    # torch's CSR product takes the index arrays as they are (SciPy's copies and narrows them
    # first, which was most of its time on the millions of pairs of the anchor pruning that
    # this served until session 40; now the scene's normals).
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")
        S = torch.sparse_csr_tensor(torch.from_numpy(pairs.splits), torch.from_numpy(pairs.members),
                                    torch.ones(len(pairs.members), dtype=torch.float64),
                                    size=(len(pairs.splits) - 1, len(points)), check_invariants=False)
    sums = (S @ moments).numpy() / np.maximum(pairs.counts, 1)[:, None]
    mean = sums[:, :3]
    second = sums[:, 3:] - mean[:, i] * mean[:, j]
    cov = np.empty((len(second), 3, 3))
    cov[:, i, j] = second
    cov[:, j, i] = second
    return cov


def sphere_neighbourhoods(
    points: np.ndarray,
    anchors: np.ndarray,
    radius: float,
    num_points: int,
    rng: np.random.Generator,
    subset_oversample: float = SUBSET_OVERSAMPLE,
    index: RadiusIndex | None = None,
) -> Neighbourhoods:
    """Draw exactly ``num_points`` indices uniformly from each anchor's sphere.

    Spheres holding at least ``num_points`` points are sampled without replacement: each
    sphere's points are put in a random order (one sort of random keys over all pairs) and the
    first N are kept. Smaller spheres keep every real point once and are padded by points
    drawn at random, in a random order.

    With ``subset_oversample`` > 0 (the default) and at least ``SUBSET_MIN_ANCHORS`` anchors,
    spheres are first searched in a random subset of the scene (each point kept with the
    probability that leaves about ``subset_oversample x N`` points in the typical sphere,
    judged on a small probe): N points drawn without replacement from the subset's share of a
    sphere are a uniform N-subset of the sphere, so the samples are the same in distribution,
    while the search and the sort handle several times fewer pairs. Spheres whose share falls
    short of N are searched in full. Each sphere's draw from its share is its own: overlapping
    spheres do not take the same points (the proposal ranks anchors by the best of their
    samples' scores, which shared draws would change; docs/design.md).

    Args:
        points: ``(M, 3)`` scene points, metres.
        anchors: ``(A, 3)`` sphere centres in the same frame.
        radius: sphere radius in metres (paper: 0.6 x the model's bounding-box diagonal).
        num_points: N, points per sample (paper: 2048).
        rng: the random generator (explicit, for reproducibility).
        index: a :class:`RadiusIndex` over ``points`` (the scene's own) for the full searches;
            None builds one.

    Returns:
        :class:`Neighbourhoods`.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    anchors = np.asarray(anchors, dtype=np.float64).reshape(-1, 3)
    if num_points < 1 or not radius > 0:
        raise InputError(f"need num_points >= 1 and radius > 0, got {num_points} and {radius}")
    indices = np.full((len(anchors), num_points), -1, dtype=np.int64)
    counts = np.zeros(len(anchors), dtype=np.int64)
    rest = np.arange(len(anchors))
    if subset_oversample > 0 and len(anchors) >= SUBSET_MIN_ANCHORS and len(points):
        fraction = subset_oversample * num_points / _typical_count(points, anchors, radius, rng)
        if fraction < 1.0:
            kept = np.flatnonzero(rng.random(len(points)) < fraction)
            pairs = radius_pairs(points[kept], anchors, radius)
            enough = pairs.counts >= num_points
            indices[enough], counts[enough] = _draw(pairs, kept, enough, num_points, rng)
            rest = np.flatnonzero(~enough)
    if len(rest):
        if index is None:
            index = RadiusIndex(points, radius)
        elif len(index) != len(points):
            raise InputError(f"the radius index holds {len(index)} points, the scene {len(points)}")
        pairs = index.pairs(anchors[rest], radius)
        indices[rest], counts[rest] = _draw(pairs, None, np.ones(len(rest), bool), num_points, rng)
    return Neighbourhoods(indices, counts)


def _typical_count(points: np.ndarray, anchors: np.ndarray, radius: float, rng: np.random.Generator,
                   probes: int = 64, thinning: int = 16) -> float:
    """The median number of points in an anchor's sphere, estimated from ``probes`` anchors
    in a 1/``thinning`` random share of the points (cheap; only the subset's size depends on it)."""
    share = points[rng.random(len(points)) < 1.0 / thinning]
    probe = anchors[rng.choice(len(anchors), min(probes, len(anchors)), replace=False)]
    found = radius_pairs(share, probe, radius).counts
    return float(np.median(found[found > 0])) * thinning if (found > 0).any() else float("inf")


def _shuffled_within_rows(members: np.ndarray, pairs: RadiusPairs, rng: np.random.Generator) -> np.ndarray:
    """``members`` (the pairs' point indices, row by row) in a uniformly random order within
    each row, the rows where they were.

    One sort of 64-bit keys (row, random bits, member) carries each member with its key, which
    is faster than an argsort followed by a gather. Where the row and member numbers need more
    than 39 bits together (fewer than 24 would be left for the random part), an argsort of
    row + U(0, 1) does it instead. Members of one row with equal random bits (at 500 pairs a
    row and 34 random bits, about one row in 10^5 holds such a pair) keep their index order.
    """
    rows = pairs.rows
    row_bits = max(int(len(pairs.splits) - 1).bit_length(), 1)
    member_bits = max(int(members.max(initial=0)).bit_length(), 1)
    random_bits = 63 - row_bits - member_bits
    if random_bits < 24:
        return members[np.argsort(rows + rng.random(len(members)))]
    keys = (rows << (random_bits + member_bits)) | (rng.integers(0, 1 << random_bits, len(members)) << member_bits)
    keys |= members
    keys.sort()
    return keys & ((1 << member_bits) - 1)


def _draw(pairs: RadiusPairs, members_of: np.ndarray | None, rows: np.ndarray, num_points: int,
          rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``(indices (R, N), real points per row (R,))`` for the queries where ``rows`` is true.

    ``members_of`` maps the pairs' point indices to scene indices (None: they already are).
    """
    counts = pairs.counts
    indices = np.full((len(counts), num_points), -1, dtype=np.int64)
    filled = np.flatnonzero(rows & (counts > 0))
    if len(filled):
        members = pairs.members if members_of is None else members_of[pairs.members]
        shuffled = _shuffled_within_rows(members, pairs, rng)
        c = counts[filled]
        column = np.arange(num_points)
        full = c >= num_points
        indices[filled[full]] = shuffled[pairs.splits[filled[full], None] + column]  # the first N of each
        short = np.flatnonzero(~full)
        if len(short):  # every point of a short sphere, the other columns repeating them at random
            cs = c[short, None]
            offsets = np.where(column < cs, column, (rng.random((len(short), num_points)) * cs).astype(np.int64))
            drawn = shuffled[pairs.splits[filled[short], None] + offsets]
            order = np.argsort(rng.random((len(short), num_points)), axis=1)  # the repeats anywhere in the row
            indices[filled[short]] = np.take_along_axis(drawn, order, axis=1)
    return indices[rows], np.minimum(counts, num_points)[rows]

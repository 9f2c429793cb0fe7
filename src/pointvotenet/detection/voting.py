"""Rotational subgroup voting (Buch, Kiforenko, Kraft, ICCV 2017), in PyTorch, many anchors at once.

A correspondence pairs a model oriented point (p, n) with a scene oriented point (p', n').
Aligning n with n' fixes the pose up to a rotation about n': a one-parameter subgroup of
SE(3). Each correspondence casts N votes along that subgroup (angles 2 pi j / N); a vote is
the rotation R and the position t that the model centroid c would take. Votes are scored by
a kernel density in SE(3): sum over neighbours of exp(-|t_i - t_k|^2 / 2 sigma_t^2) *
exp(-theta_ik^2 / 2 sigma_R^2), theta the geodesic angle; the densest vote is the pose and
its density is s_KDE. Voting for the centroid makes translation distances between votes
independent of rotation. Two stages for speed: every vote is ranked by the population of its
cell in a 6-D grid (translation and rotation-vector cells of one sigma), and the exact
density is computed only for the best candidates, against every vote of the same anchor
(batched matrix products for the distances and the traces; the kernel is zero beyond the
translation and rotation cut-offs). Pairs of votes from the same correspondence are ignored.

Every anchor of a scene votes in one batch (padded to the largest), on the CPU or a GPU: the
votes, the kernel and the mean shift in float64, the screening of candidate-vote pairs in
float32.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pointvotenet.config import VotingConfig
from pointvotenet.errors import InputError
from pointvotenet.geometry.transforms import make_transform
from pointvotenet.model.keypoints import ObjectModel, keypoint_normal_sets

# Candidates x votes pairs per block of anchors (bounds the memory: a few float32 arrays of
# this many entries at a time).
BLOCK_ENTRIES = 4_000_000


@dataclass
class VotingResult:
    """The densest vote.

    Attributes:
        T_cam_model: ``(4, 4)`` pose (camera frame, metres).
        density: s_KDE, the kernel density of the winning vote (correspondence-weighted count).
        num_correspondences: how many correspondences voted.
        num_votes: correspondences x angles.
        alternatives: the next modes of the same votes (``vote_batch(modes=...)``), densest
            first, each outside the kernel's reach of the modes before it.
    """

    T_cam_model: np.ndarray
    density: float
    num_correspondences: int
    num_votes: int
    alternatives: list["VotingResult"] = field(default_factory=list)


@dataclass
class Correspondences:
    """One anchor's correspondences: ``(M, 3)`` model points and unit normals (model frame)
    paired with scene points and normals (camera frame)."""

    model_points: np.ndarray
    model_normals: np.ndarray
    scene_points: np.ndarray
    scene_normals: np.ndarray

    def __len__(self) -> int:
        return len(self.scene_points)

    def subsample(self, limit: int | None, rng: np.random.Generator | None) -> "Correspondences":
        """At most ``limit`` of them, drawn without replacement (all when None or fewer)."""
        if limit is None or len(self) <= limit:
            return self
        pick = (rng or np.random.default_rng(0)).choice(len(self), limit, replace=False)
        return Correspondences(self.model_points[pick], self.model_normals[pick], self.scene_points[pick],
                               self.scene_normals[pick])


def _perpendicular(n):
    """``(..., 3)`` unit vectors perpendicular to unit vectors ``n (..., 3)`` (torch)."""
    import torch

    helper = torch.zeros_like(n)
    x_ok = n[..., 0].abs() < 0.9
    helper[..., 0] = x_ok.to(n.dtype)
    helper[..., 1] = (~x_ok).to(n.dtype)
    u = torch.linalg.cross(n, helper, dim=-1)
    return u / torch.linalg.norm(u, dim=-1, keepdim=True)


def _cast(model_points, model_normals, scene_points, scene_normals, centroid, num_angles: int):
    """Votes of ``(..., M, 3)`` correspondences: ``R (..., M, N, 3, 3)`` and ``t (..., M, N, 3)`` (torch)."""
    import torch

    n = model_normals / torch.linalg.norm(model_normals, dim=-1, keepdim=True)
    n_s = scene_normals / torch.linalg.norm(scene_normals, dim=-1, keepdim=True)
    to_c = centroid - model_points
    d = (to_c * n).sum(dim=-1)
    r = to_c - d[..., None] * n
    length = torch.linalg.norm(r, dim=-1)
    r_unit = torch.where(length[..., None] > 1e-9, r / length.clamp_min(1e-12)[..., None], _perpendicular(n))
    s_unit = torch.linalg.cross(n, r_unit, dim=-1)  # the model frame's columns: r_unit, s_unit, n
    u0 = _perpendicular(n_s)
    v0 = torch.linalg.cross(n_s, u0, dim=-1)
    # The scene frame at angle theta has columns x = cos u0 + sin v0, n_s x x = cos v0 - sin u0
    # and n_s, so R = F_s F_m^T = cos P + sin Q + n_s n^T with P = u0 r^T + v0 s^T and
    # Q = v0 r^T - u0 s^T: three per-correspondence matrices, then one pass over the angles.
    outer = lambda a, b: a[..., :, None] * b[..., None, :]  # noqa: E731
    P = outer(u0, r_unit) + outer(v0, s_unit)
    Q = outer(v0, r_unit) - outer(u0, s_unit)
    theta = 2.0 * np.pi * torch.arange(num_angles, dtype=n.dtype, device=n.device) / num_angles
    cos, sin = torch.cos(theta)[:, None, None], torch.sin(theta)[:, None, None]
    R = cos * P[..., None, :, :] + sin * Q[..., None, :, :] + outer(n_s, n)[..., None, :, :]  # (..., M, N, 3, 3)
    x = cos[..., 0] * u0[..., None, :] + sin[..., 0] * v0[..., None, :]  # (..., M, N, 3)
    t = (scene_points + d[..., None] * n_s)[..., None, :] + length[..., None, None] * x
    return R, t


def cast_votes(
    model_points: np.ndarray,
    model_normals: np.ndarray,
    scene_points: np.ndarray,
    scene_normals: np.ndarray,
    centroid: np.ndarray,
    num_angles: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Votes of oriented-point correspondences.

    Args:
        model_points, model_normals: ``(M, 3)`` model side (model frame, unit normals).
        scene_points, scene_normals: ``(M, 3)`` scene side (camera frame).
        centroid: ``(3,)`` model centroid c.
        num_angles: N samples of the rotation about each scene normal.

    Returns:
        ``R (M, N, 3, 3)`` rotations and ``t (M, N, 3)`` centroid positions in the camera frame.
    """
    import torch

    as_t = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float64))  # noqa: E731
    R, t = _cast(as_t(model_points), as_t(model_normals), as_t(scene_points), as_t(scene_normals), as_t(centroid),
                 num_angles)
    return R.numpy(), t.numpy()


def _rotation_vectors(R):
    """Axis-angle vectors ``(..., 3)`` (angle in radians) of rotations ``(..., 3, 3)`` (torch)."""
    import torch

    cos = ((R.diagonal(dim1=-2, dim2=-1).sum(dim=-1) - 1.0) / 2.0).clamp(-1.0, 1.0)
    angle = torch.arccos(cos)
    axis = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], dim=-1)
    norm = torch.linalg.norm(axis, dim=-1, keepdim=True)
    return torch.where(norm > 1e-9, axis / norm.clamp_min(1e-12), torch.zeros_like(axis)) * angle[..., None]


def vote_batch(
    batch: list[Correspondences],
    centroid: np.ndarray,
    num_angles: int = 60,
    sigma_translation: float = 0.01,
    sigma_rotation_deg: float = 22.5,
    translation_cutoff_sigmas: float = 2.0,
    rotation_cutoff_deg: float = 45.0,
    candidates: int = 2000,
    average: bool = True,
    mean_shift_iterations: int = 3,
    device: str = "cpu",
    modes: int = 1,
) -> list[VotingResult]:
    """The pose of highest kernel density among each anchor's votes, every anchor in one batch.

    Args:
        batch: one :class:`Correspondences` per anchor (at least one correspondence each).
        centroid: model centroid ``(3,)`` (model frame).
        num_angles: N, votes per correspondence (public setting: 60).
        sigma_translation: sigma_t of the translation kernel, metres.
        sigma_rotation_deg: sigma_R of the rotation kernel, degrees.
        translation_cutoff_sigmas: votes farther apart in translation do not count.
        rotation_cutoff_deg: votes farther apart in rotation do not count.
        candidates: how many of each anchor's most populated cells get the exact density (one
            vote each, the cell's first).
        average: refine each winner by mean shift: the kernel-weighted mean of its neighbours,
            ``mean_shift_iterations`` times.
        device: where the tensors live (``cpu``, ``cuda``).
        modes: also the next ``modes - 1`` densest votes (of positive density), each outside
            both cut-offs of the ones taken before, as the result's ``alternatives``.
    """
    import torch

    if any(len(c) == 0 for c in batch):
        raise InputError("voting needs at least one correspondence")
    if not batch:
        return []
    A, M = len(batch), max(len(c) for c in batch)
    f64 = dict(dtype=torch.float64, device=device)

    def padded(name: str, fill: tuple[float, float, float]):
        out = torch.tensor(fill, **f64).repeat(A, M, 1)
        for a, c in enumerate(batch):
            out[a, : len(c)] = torch.as_tensor(np.asarray(getattr(c, name), dtype=np.float64), device=device)
        return out

    # Padding: a harmless correspondence (unit normals) whose votes are masked out below.
    R, t = _cast(padded("model_points", (0, 0, 0)), padded("model_normals", (0, 0, 1)),
                 padded("scene_points", (0, 0, 1)), padded("scene_normals", (0, 0, -1)),
                 torch.as_tensor(np.asarray(centroid, dtype=np.float64), device=device), num_angles)
    V = M * num_angles
    R, t = R.reshape(A, V, 9), t.reshape(A, V, 3)
    counts = torch.tensor([len(c) for c in batch], device=device)
    valid = torch.arange(V, device=device)[None, :] < (counts * num_angles)[:, None]  # (A, V)
    owner = torch.arange(V, device=device) // num_angles
    sigma_r = np.deg2rad(sigma_rotation_deg)
    top, top_valid = _populated_cells(R, t, valid, sigma_translation, sigma_r, candidates)  # (A, C)

    radius2 = (translation_cutoff_sigmas * sigma_translation) ** 2
    cos_cut = float(np.cos(np.deg2rad(rotation_cutoff_deg)))
    trace_cut = 2.0 * cos_cut + 1.0

    def weight(d2, trace):
        """The SE(3) kernel's value from |t_i - t_k|^2 (at least 0) and trace(R_i^T R_k),
        the cut-offs not applied."""
        cos = ((trace - 1.0) / 2.0).clamp(-1.0, 1.0)
        return torch.exp(-d2 / (2 * sigma_translation**2) - torch.arccos(cos) ** 2 / (2 * sigma_r**2))

    def kernel(d2, trace, mask=None):
        """The SE(3) kernel from |t_i - t_k|^2 (below 0 by rounding counts as 0) and
        trace(R_i^T R_k); 0 beyond the cut-offs and where ``mask`` is false. Evaluated only
        within the cut-offs (a few per cent of the pairs)."""
        d2 = d2.clamp_min(0.0)
        near = _within_reach(d2, trace, radius2, trace_cut)
        if mask is not None:
            near &= mask
        w = torch.zeros_like(d2)
        w[near] = weight(d2[near], trace[near])
        return w

    def vote_side(t_v):
        """``(a, 5, v)`` [-2 t_v, 1, |t_v|^2] of votes ``(a, v, 3)``, for :func:`squared_distances`."""
        return torch.cat([-2.0 * t_v, torch.ones_like(t_v[..., :1]), (t_v * t_v).sum(-1, keepdim=True)], dim=-1).transpose(1, 2)

    def squared_distances(t_c, votes):
        """``(a, c, v)`` |t_c - t_v|^2 of candidates ``(a, c, 3)`` and votes (their
        :func:`vote_side`), as one batched product: [t_c, |t_c|^2, 1] . [-2 t_v, 1, |t_v|^2]."""
        left = torch.cat([t_c, (t_c * t_c).sum(-1, keepdim=True), torch.ones_like(t_c[..., :1])], dim=-1)
        return left @ votes  # may dip below 0 by rounding; the kernel clamps

    # Stage 2: the exact density of each candidate over the other correspondences' votes. The
    # squared distances and the traces trace(R_c^T R_v) of all candidate-vote pairs are
    # batched products in float32, on positions relative to each anchor's mean vote (padding
    # votes sent far away); the kernel is evaluated only on the pairs within both cut-offs (a
    # few per cent).
    mean = (t * valid[:, :, None]).sum(dim=1) / (counts * num_angles)[:, None]
    t32 = torch.where(valid[:, :, None], t - mean[:, None], torch.full_like(t, 1e3)).float()
    R32 = R.float()
    density = torch.zeros(top.shape, **f64)
    block = max(1, BLOCK_ENTRIES // max(1, top.shape[1] * V))
    rows = torch.arange(A, device=device)[:, None]
    for lo in range(0, A, block):
        a = slice(lo, lo + block)
        cand = top[a]
        here = rows[: cand.shape[0]]
        d2 = squared_distances(t32[a][here, cand], vote_side(t32[a]))
        trace = R32[a][here, cand] @ R32[a].transpose(1, 2)
        ai, ci, vi = torch.nonzero(_within_reach(d2, trace, radius2, trace_cut), as_tuple=True)
        other = owner[cand[ai, ci]] != owner[vi]  # a correspondence's own votes do not count
        ai, ci, vi = ai[other], ci[other], vi[other]
        w = kernel(d2[ai, ci, vi].double(), trace[ai, ci, vi].double())
        density[a] = density[a].index_put((ai, ci), w, accumulate=True)
    density = torch.where(top_valid, density, torch.full_like(density, -1.0))
    chosen, found = _modes(density, R[rows, top], t[rows, top], max(1, modes), radius2, trace_cut)  # (A, H)
    best_density = torch.gather(density, 1, chosen).clamp_min(0.0)
    best = torch.gather(top, 1, chosen)
    H = chosen.shape[1]
    R_best, t_best = R[rows, best].reshape(A, H, 3, 3), t[rows, best]
    active = (best_density > 0) & found if average else torch.zeros((A, H), dtype=torch.bool, device=device)
    t_side = vote_side(t) if average else None
    for _ in range(mean_shift_iterations if average else 0):
        # Mean shift in SE(3): re-centre on the kernel-weighted mean of the neighbours (the
        # traces and the weighted sums as batched products over the votes).
        trace = R_best.reshape(A, H, 9) @ R.transpose(1, 2)  # (A, H, V)
        w = kernel(squared_distances(t_best, t_side), trace, valid[:, None, :])
        active &= (w > 0).any(dim=2)
        if not active.any():
            break
        total = w.sum(dim=2).clamp_min(1e-300)
        moved_t = (w @ t) / total[..., None]
        U, _, Vt = torch.linalg.svd((w @ R).reshape(A, H, 3, 3))
        flip = torch.ones(A, H, 3, **f64)
        flip[..., 2] = torch.sign(torch.linalg.det(U @ Vt))
        moved_R = U @ (flip[..., :, None] * Vt)
        t_best = torch.where(active[..., None], moved_t, t_best)
        R_best = torch.where(active[..., None, None], moved_R, R_best)
    R_best, t_best = R_best.cpu().numpy(), t_best.cpu().numpy()
    densities, found = best_density.cpu().numpy(), found.cpu().numpy()

    def result(a: int, h: int, c: Correspondences) -> VotingResult:
        return VotingResult(make_transform(R_best[a, h], t_best[a, h] - R_best[a, h] @ centroid), float(densities[a, h]),
                            len(c), len(c) * num_angles)

    results = []
    for a, c in enumerate(batch):
        first = result(a, 0, c)
        first.alternatives = [result(a, h, c) for h in range(1, H) if found[a, h] and densities[a, h] > 0]
        results.append(first)
    return results


def _within_reach(d2, trace, radius2: float, trace_cut: float):
    """Whether pose pairs lie within both cut-offs of the kernel: ``d2`` their squared
    translation distance against ``radius2``, ``trace`` = trace(R_i^T R_k) against ``trace_cut``."""
    return (d2 <= radius2) & (trace >= trace_cut)


def _modes(density, R_c, t_c, modes: int, radius2: float, trace_cut: float):
    """``(chosen (A, H), found (A, H))``: per anchor the candidate columns of the ``modes``
    densest candidates, each outside both cut-offs (translation ``radius2`` squared, rotation
    trace ``trace_cut``) of the ones chosen before it; ``found`` is false where none was left
    (its column is then any suppressed one). ``R_c (A, C, 9)``, ``t_c (A, C, 3)``: the candidates' votes."""
    import torch

    A = density.shape[0]
    rows = torch.arange(A, device=density.device)
    left = density.clone()
    chosen, found = [], []
    count = min(modes, density.shape[1])
    for h in range(count):
        j = left.argmax(dim=1)  # the first mode: all zero (every vote alone, no consensus) gives the first
        chosen.append(j)
        found.append(left[rows, j] >= 0 if h else torch.ones(A, dtype=torch.bool, device=density.device))
        if h + 1 == count:  # nothing is chosen after the last mode: no suppression to compute
            break
        d2 = ((t_c - t_c[rows, j][:, None]) ** 2).sum(dim=-1)
        trace = (R_c * R_c[rows, j][:, None]).sum(dim=-1)
        left = torch.where(_within_reach(d2, trace, radius2, trace_cut), torch.full_like(left, -1.0), left)
    return torch.stack(chosen, dim=1), torch.stack(found, dim=1)


def _populated_cells(R, t, valid, sigma_translation: float, sigma_r: float, candidates: int):
    """Stage 1: each anchor's votes ranked by the population of their cell in a 6-D grid
    (translation cells of sigma_t, rotation-vector cells of sigma_R), a linear-time stand-in
    for the density. Returns ``(A, C)`` vote indices (the first vote of each of the ``C`` most
    populated cells, ties in the cells' lexicographic order) and which of them exist."""
    import torch

    A, V = valid.shape
    anchor, vote_index = torch.nonzero(valid, as_tuple=True)  # row-major: each anchor's votes in order
    # The grid on every vote slot (padding included, as cheap as gathering the rotations first).
    grid = torch.cat([t / sigma_translation, _rotation_vectors(R.reshape(A, V, 3, 3)) / sigma_r], dim=-1)
    cells = torch.floor(grid[valid]).long()
    lowest = torch.full((A, 6), torch.iinfo(torch.int64).max, dtype=torch.long, device=R.device)
    lowest = lowest.scatter_reduce(0, anchor[:, None].expand(-1, 6), cells, "amin")
    cells = cells - lowest[anchor]
    radix = cells.max(dim=0).values + 1
    # Cells numbered in the order of (anchor, cell coordinates), so they come grouped by anchor.
    if float(np.prod(radix.cpu().numpy().astype(np.float64))) * A < 2.0**62:
        key = anchor.clone()  # a mixed-radix key, anchor first
        for column in range(6):
            key = key * radix[column] + cells[:, column]
        _, cell, population = torch.unique(key, return_inverse=True, return_counts=True)
    else:
        _, cell, population = torch.unique(torch.cat([anchor[:, None], cells], dim=1), dim=0, return_inverse=True,
                                           return_counts=True)
    position = torch.arange(len(cell), device=R.device)
    first = torch.full((len(population),), len(cell), dtype=torch.long, device=R.device)
    first = first.scatter_reduce(0, cell, position, "amin")  # each cell's first vote
    cell_anchor = anchor[first]  # non-decreasing
    most = population.max()
    # Grouped by anchor, the most populated first, ties in cell order: one stable sort.
    order = torch.sort(cell_anchor * (most + 1) + (most - population), stable=True).indices
    group_start = torch.searchsorted(cell_anchor[order], torch.arange(A, device=R.device))
    rank = torch.arange(len(order), device=R.device) - group_start[cell_anchor[order]]
    keep = order[rank < candidates]
    C = int(min(candidates, int(torch.bincount(cell_anchor, minlength=A).max())))
    top = torch.zeros((A, C), dtype=torch.long, device=R.device)
    top_valid = torch.zeros((A, C), dtype=torch.bool, device=R.device)
    slot = rank[rank < candidates]
    top[cell_anchor[keep], slot] = vote_index[first[keep]]
    top_valid[cell_anchor[keep], slot] = True
    return top, top_valid


class Voter:
    """Stage 6: each anchor's pose from its correspondences, by rotational subgroup voting,
    every anchor of a scene in one batch.

    Built once per model from the ``voting`` config section: the keypoints, their sets of
    normals (one vote set per normal), the centroid the votes are cast for, and the device.
    """

    def __init__(self, config: VotingConfig, model: ObjectModel, device: str = "cpu") -> None:
        self.config, self.device = config, device
        self.keypoints = model.keypoints
        self.centroid = model.centroid
        self.keypoint_normals = keypoint_normal_sets(model, config.normals_per_keypoint, config.normal_min_share,
                                                     config.normal_min_angle_deg)

    def correspondences(self, keys: np.ndarray, scene_points: np.ndarray, scene_normals: np.ndarray,
                        rng: np.random.Generator) -> Correspondences:
        """One anchor's correspondences from keypoint rows ``keys (M,)`` and scene points and
        normals ``(M, 3)`` (camera frame): one per keypoint normal, at most ``max_correspondences``."""
        rows, normals = self.keypoint_normals.expand(keys)
        c = Correspondences(self.keypoints[keys[rows]], normals, scene_points[rows], scene_normals[rows])
        return c.subsample(self.config.max_correspondences, rng)

    def matches(self, labels: np.ndarray, indices: np.ndarray, scene_points: np.ndarray, scene_normals: np.ndarray,
                rng: np.random.Generator) -> tuple[list[int], list[Correspondences]]:
        """The segmented anchors that can vote and their correspondences: the rows of
        ``labels (A, N)`` (0 background, k + 1 keypoint k, for the scene points ``indices (A, N)``)
        with at least 3 foreground points."""
        rows, matches = [], []
        for a in range(len(labels)):
            foreground = labels[a] > 0
            if foreground.sum() >= 3:
                scene_idx = indices[a][foreground]
                rows.append(a)
                matches.append(self.correspondences(labels[a][foreground] - 1, scene_points[scene_idx],
                                                    scene_normals[scene_idx], rng))
        return rows, matches

    def __call__(self, batch: list[Correspondences]) -> list[VotingResult]:
        """The densest pose of each anchor's correspondences (with ``voting.modes`` > 1, the
        next modes as its alternatives)."""
        v = self.config
        return vote_batch(batch, self.centroid, v.num_angles, v.sigma_translation_m, v.sigma_rotation_deg,
                          v.translation_cutoff_sigmas, v.rotation_cutoff_deg, v.two_stage_candidates,
                          v.average_neighbours, device=self.device, modes=v.modes)

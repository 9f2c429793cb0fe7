"""Verification against the whole depth image: render each pose, compare it pixel by pixel.

Not in the paper (its l_loc pairs each visible model point with its nearest scene point and
so never sees what the image says where the model is not). The posed model's dense surface
samples are splatted into the frame's camera as a z-buffer on a grid of ``stride``-pixel cells
(the stride chosen so that the samples cover every cell of the silhouette), and each cell of
the silhouette is read against the observed depth at its sample's pixel:

- *inlier*: observed within ``depth_tolerance_m`` of the rendered depth;
- *violation*: observed clearly behind the model (free space: the camera sees through where
  the object would be);
- *occluded*: observed clearly in front (something hides the model there);
- *missing*: no depth.

Its edge is read too: at each edge cell of the silhouette the observed depth a little outside
it is probed (``boundary_probe_m``). Where the observed surface goes on at the model's depth
(and is not the support plane the objects stand on), the image shows no end where the model
ends: a pose inside a larger surface (a box's face, a wall, a pile of clutter) has such edges
all round, a right one only where it touches a neighbour.

The share explained is ``sum(w) / (inliers + violations + w_occ * occluded + w_miss * missing)``,
each inlier weighted by how well the observed normal and colour agree with the model's, times
``(1 - continued / probes) ** boundary_exponent``.
Occluded cells count in the denominator, so a pose mostly "hidden" behind clutter, or seeing
through walls, cannot explain much. The colour weight compares the model's albedo, times one
gain per channel fitted over the inliers (white balance and exposure, bounded), with the
observed colour, times the per-pixel brightness that fits it best (shading, bounded): a real
camera's colour balance does not change it, a different colour does. Related work: BOP's
visible-surface discrepancy, the free-space checks of PPF refinements (Hinterstoisser et al.
2016, Vidal et al. 2018).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from pointvotenet.config import VerificationConfig
from pointvotenet.geometry.plane import Plane
from pointvotenet.geometry.visibility import visible_model_points_each
from pointvotenet.io.cloud import back_project, project

# Cells of this many pixels square record which pixels a pose claims (for the decision
# across objects: two poses that claim the same pixels cannot both be right).
CLAIM_CELL_PX = 4
# The silhouette's cells are closed over this many cells before its edges are read, and
# smoothed over as many for the outward direction of each edge.
EDGE_CLOSING = 2
# Cells of the silhouette's mirror image around each pose's box: the smoothing's reach
# (scipy's Gaussian of sigma EDGE_CLOSING reaches 4 sigma), as a filter on the box alone extends it.
SMOOTHING_REACH = 4 * EDGE_CLOSING
# Pixels of the brightness fit per inlier: the observed colour is compared at
# scale s * model, s bounded to [1 / SHADING_RANGE, SHADING_RANGE] (shading on a curved surface).
SHADING_RANGE = 1.5


@dataclass
class ObservedImage:
    """What the camera saw, per pixel, in its own frame: depth (metres, 0 where none) and RGB
    in [0, 1] (``has_color`` False where unknown), with the intrinsics ``K``; normals are
    estimated where asked for (:func:`depth_normals`)."""

    K: np.ndarray
    depth: np.ndarray
    colors: np.ndarray | None = None
    has_color: np.ndarray | None = None

    @property
    def size(self) -> tuple[int, int]:
        return self.depth.shape[1], self.depth.shape[0]

    @staticmethod
    def build(K: np.ndarray, depth_m: np.ndarray | None, points: np.ndarray, colors: np.ndarray | None,
              pixels: np.ndarray | None, width: int, height: int) -> "ObservedImage":
        """From a depth image (or, without one, the z-buffer of the camera-frame ``points``),
        with the ``colors`` of the points at their ``pixels`` (or at their projections)."""
        K = np.asarray(K, dtype=np.float64)
        if depth_m is None or pixels is None:
            depth_m, pixels, kept = _zbuffer(points, K, width, height)
            points = points[kept]
            colors = None if colors is None else colors[kept]
        depth = np.where(np.isfinite(depth_m) & (depth_m > 0), depth_m, 0.0).astype(np.float32)
        image, known = None, None
        if colors is not None:
            image = np.zeros(depth.shape + (3,), np.float32)
            known = np.zeros(depth.shape, bool)
            image[pixels[:, 0], pixels[:, 1]] = colors
            known[pixels[:, 0], pixels[:, 1]] = True
        return ObservedImage(K, depth, image, known)


def _zbuffer(points: np.ndarray, K: np.ndarray, width: int, height: int):
    """The nearest point per pixel: depth image, (row, column) of each kept point, its index."""
    z = points[:, 2]
    front = np.flatnonzero(z > 1e-6)
    u, v = np.round(project(points[front], K)).astype(np.int64).T
    inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
    front, u, v = front[inside], u[inside], v[inside]
    flat = v * width + u
    order = np.lexsort((z[front], flat))
    _, first = np.unique(flat[order], return_index=True)
    kept = front[order[first]]
    depth = np.zeros((height, width))
    depth[v[order[first]], u[order[first]]] = z[kept]
    return depth, np.stack([v[order[first]], u[order[first]]], axis=1), kept


def depth_normals(depth: np.ndarray, K: np.ndarray, v: np.ndarray, u: np.ndarray, step: int = 2,
                  max_jump_m: float = 0.02) -> np.ndarray:
    """``(N, 3)`` unit normals of a depth image (metres) at the pixels (``v`` rows, ``u``
    columns), by central differences over ``step`` pixels, facing the camera; 0 where a
    neighbour lies outside the image, has no depth or lies across a jump of more than
    ``max_jump_m``."""
    h, w = depth.shape

    def point(rows, cols):
        inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
        return back_project(cols, rows, np.where(inside, depth[np.clip(rows, 0, h - 1), np.clip(cols, 0, w - 1)], 0.0), K)

    left, right = point(v, u - step), point(v, u + step)
    up, down = point(v - step, u), point(v + step, u)
    du, dv = right - left, down - up
    n = np.cross(du, dv)
    norm = np.linalg.norm(n, axis=1)
    valid = ((left[:, 2] > 0) & (right[:, 2] > 0) & (up[:, 2] > 0) & (down[:, 2] > 0)
             & (np.abs(du[:, 2]) < max_jump_m) & (np.abs(dv[:, 2]) < max_jump_m) & (norm > 0))
    n = n / np.where(valid, norm, 1.0)[:, None]
    centre = (left + right) / 2
    n[np.einsum("ij,ij->i", n, centre) > 0] *= -1  # a normal must face the camera at the origin
    return np.where(valid[:, None], n, 0.0)


@dataclass
class _Cells:
    """The occupied cells of several poses' silhouettes, in pose-then-cell order: each one's
    pose (``owner``), cell (``rows``, ``cols``, in cells of its pose's stride) and front sample
    (``nearest``), and each pose's box of them (``top``, ``left``, ``box_rows``, ``box_cols``;
    0 for a pose without cells), over every pose of the check (:func:`_front_cells`)."""

    owner: np.ndarray
    rows: np.ndarray
    cols: np.ndarray
    nearest: np.ndarray
    top: np.ndarray
    left: np.ndarray
    box_rows: np.ndarray
    box_cols: np.ndarray

    @property
    def count(self) -> int:
        """The poses, those without cells included."""
        return len(self.top)


def _front_cells(pose: np.ndarray, rows: np.ndarray, cols: np.ndarray, z: np.ndarray, count: int) -> _Cells:
    """The cells of samples in pose order (each one's ``pose``, cell ``rows``, ``cols`` and
    depth ``z``), each with its sample of least depth (the first of equals, as a stable sort by
    cell and depth picks it), from a dense index over each pose's own box of cells: two
    ``minimum.at`` passes instead of a sort."""
    top, left = np.zeros(count, np.int64), np.zeros(count, np.int64)
    box_rows, box_cols = np.zeros(count, np.int64), np.zeros(count, np.int64)
    shown = np.flatnonzero(np.bincount(pose, minlength=count))
    if len(shown):  # one reduction per run of a pose
        starts = np.searchsorted(pose, shown)
        top[shown], left[shown] = np.minimum.reduceat(rows, starts), np.minimum.reduceat(cols, starts)
        box_rows[shown] = np.maximum.reduceat(rows, starts) - top[shown] + 1
        box_cols[shown] = np.maximum.reduceat(cols, starts) - left[shown] + 1
    # Every pose's box as one run of a flat index, row by row: its order is pose then cell.
    offset = np.concatenate([[0], np.cumsum(box_rows * box_cols)])
    flat = offset[pose] + (rows - top[pose]) * box_cols[pose] + cols - left[pose]
    least = np.full(int(offset[-1]), np.inf)
    np.minimum.at(least, flat, z)
    ties = np.flatnonzero(z == least[flat])
    first = np.full(int(offset[-1]), len(pose))
    np.minimum.at(first, flat[ties], ties)
    occupied = np.flatnonzero(first < len(pose))
    owner = np.searchsorted(offset, occupied, side="right") - 1
    local, width = occupied - offset[owner], np.maximum(box_cols[owner], 1)
    return _Cells(owner, top[owner] + local // width, left[owner] + local % width, first[occupied],
                  top, left, box_rows, box_cols)


@dataclass
class DepthCheck:
    """How a posed model agrees with the observed depth image (module docstring).

    ``cells``: silhouette cells inside the image; ``inliers``, ``violations``, ``occluded``,
    ``missing``: their counts (they sum to ``cells``); ``weighted``: the inliers weighted by
    normal and colour agreement; ``explained``: the share explained, in [0, 1]; ``stride``: the
    cell size in pixels; ``probes``: the probes outside the silhouette's edge with depth, not on
    the support plane, and ``continued`` those where the observed surface goes on at the
    model's depth (both 0 unless ``boundary_exponent`` > 0); ``claimed``: the flat indices of the :data:`CLAIM_CELL_PX` cells that hold
    its inliers."""

    cells: int
    inliers: int
    violations: int
    occluded: int
    missing: int
    weighted: float
    explained: float
    stride: int
    probes: int = 0
    continued: int = 0
    claimed: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64), repr=False)


class DepthChecker:
    """Scores poses of one model against observed images (module docstring).

    Built once per model from the ``verification`` config section and the model's dense
    surface samples (``points``, ``normals``, ``colors`` or None, model frame, metres).
    """

    def __init__(self, config: VerificationConfig, points: np.ndarray, normals: np.ndarray,
                 colors: np.ndarray | None, seed: int = 0) -> None:
        self.config = config
        rng = np.random.default_rng(seed)
        pick = rng.choice(len(points), min(config.depth_points, len(points)), replace=False)
        self.points = points[pick].astype(np.float64)
        self.normals = normals[pick].astype(np.float64)
        self.colors = None if colors is None else colors[pick].astype(np.float32)
        # The mean spacing of the samples sets the cell size: the samples cover every cell.
        spacing, _ = cKDTree(self.points).query(self.points, k=2)
        self.cell_m = config.depth_cell_spacings * float(np.median(spacing[:, 1]))

    def __call__(self, T_cam_model: np.ndarray, observed: ObservedImage, support: Plane | None = None) -> DepthCheck:
        """The comparison of one pose with the image; ``support``: the plane the objects stand
        on, whose surface going on beyond an edge says nothing."""
        return self.check_each(np.asarray(T_cam_model)[None], observed, support)[0]

    def check_each(self, T_cam_models: np.ndarray, observed: ObservedImage, support: Plane | None = None) -> list[DepthCheck]:
        """:meth:`__call__` of every pose of ``T_cam_models (C, 4, 4)`` at once: one pass of
        array operations over all their samples (each pose's cells indexed apart), the same
        comparisons as one pose at a time."""
        f, K = self.config, observed.K
        width, height = observed.size
        T = np.asarray(T_cam_models, dtype=np.float64).reshape(-1, 4, 4)
        count = len(T)
        R = T[:, :3, :3]
        facing, p = visible_model_points_each(T, self.points, self.normals, None, 0.0)  # (P, C), (P, C, 3) camera frame
        pose, sample = np.nonzero((facing & (p[..., 2] > 1e-3)).T)  # the front samples, pose by pose
        p = p[sample, pose]
        z = p[:, 2]
        fronts = np.bincount(pose, minlength=count)
        # The cell size of each pose from its own median depth (one pose's samples are contiguous).
        median_z = np.array([np.median(part) if len(part) else 1.0 for part in np.split(z, np.cumsum(fronts)[:-1])])
        strides = np.maximum(1, np.ceil(self.cell_m * K[0, 0] / median_z)).astype(np.int64)
        ui, vi = np.round(project(p, K)).astype(np.int64).T
        inside = np.flatnonzero((ui >= 0) & (ui < width) & (vi >= 0) & (vi < height))
        stride = strides[pose[inside]]
        cells = _front_cells(pose[inside], vi[inside] // stride, ui[inside] // stride, z[inside], count)
        nearest, owner = inside[cells.nearest], cells.owner  # each silhouette cell's front sample, by pose then cell
        zr, uu, vv = z[nearest], ui[nearest], vi[nearest]
        zo = observed.depth[vv, uu]
        missing = zo <= 0
        tolerance = f.depth_tolerance_m
        inlier = ~missing & (np.abs(zo - zr) <= tolerance)
        violation = ~missing & (zo > zr + tolerance)
        occluded = ~missing & (zo < zr - tolerance)
        seen = nearest[inlier]
        normals = np.einsum("nij,nj->ni", R[pose[seen]], self.normals[sample[seen]])
        weights = self._normal_weights(normals, depth_normals(observed.depth, K, vv[inlier], uu[inlier]))
        if self.colors is not None and observed.colors is not None:
            weights *= self._color_weights(self.colors[sample[seen]], observed.colors[vv[inlier], uu[inlier]],
                                           observed.has_color[vv[inlier], uu[inlier]], owner[inlier], count)

        def per_pose(mask: np.ndarray, values: np.ndarray | None = None) -> np.ndarray:
            return np.bincount(owner[mask], values, minlength=count)

        silhouette = np.bincount(owner, minlength=count)
        counts = per_pose(inlier), per_pose(violation), per_pose(occluded), per_pose(missing)
        weighted = per_pose(inlier, weights)
        denominator = counts[0] + counts[1] + f.occluded_weight * counts[2] + f.missing_weight * counts[3]
        enough = (silhouette >= f.min_depth_cells) & (denominator > 0)
        explained = np.where(enough, weighted / np.where(enough, denominator, 1.0), 0.0)
        probes = continued = np.zeros(count, np.int64)
        if f.boundary_exponent > 0:  # not in the paper: the silhouette's edge read against the image
            probes, continued = self._edges(cells, strides, zr, uu, vv, observed, support)
            ends = probes > 0
            explained[ends] *= (1.0 - continued[ends] / probes[ends]) ** f.boundary_exponent
        claim_row = width // CLAIM_CELL_PX + 1
        span = (height // CLAIM_CELL_PX + 1) * claim_row
        claims = np.unique(owner[inlier] * span + (vv[inlier] // CLAIM_CELL_PX) * claim_row + uu[inlier] // CLAIM_CELL_PX)
        claim_bounds = np.searchsorted(claims, np.arange(count + 1) * span)
        checks = []
        for c in range(count):
            if silhouette[c] == 0:
                checks.append(_empty(int(strides[c]) if fronts[c] else 1))
                continue
            checks.append(DepthCheck(int(silhouette[c]), *(int(k[c]) for k in counts), float(weighted[c]),
                                     float(explained[c]), int(strides[c]), int(probes[c]), int(continued[c]),
                                     claimed=claims[claim_bounds[c]:claim_bounds[c + 1]] - c * span))
        return checks

    def _edges(self, cells: _Cells, strides: np.ndarray, zr: np.ndarray, uu: np.ndarray, vv: np.ndarray,
               observed: ObservedImage, support: Plane | None) -> tuple[np.ndarray, np.ndarray]:
        """Per pose, the probes of the observed depth ``boundary_probe_m`` outside each edge of
        its silhouette (the occupied ``cells``, their front samples at depth ``zr``, pixels
        ``uu``, ``vv``): how many have depth, off the support plane and outside the silhouette,
        and how many of those lie within ``depth_tolerance_m`` of the edge's depth.

        The samples do not fill every cell, so the silhouette is the occupied cells closed
        (:data:`EDGE_CLOSING` cells): a gap between samples is not an edge. Each pose's
        silhouette is a plane of one stack, its cells :data:`EDGE_CLOSING` + 1 inside its own
        box and its box in :data:`SMOOTHING_REACH` cells of the box's mirror image (how a
        filter on the box alone would extend it), so that the stack's filters give each pose
        what they give its box alone."""
        f, K = self.config, observed.K
        width, height, count = observed.size[0], observed.size[1], cells.count
        pad, reach_cells = EDGE_CLOSING + 1, SMOOTHING_REACH
        owner, rows, cols = cells.owner, cells.rows - cells.top[cells.owner] + pad, cells.cols - cells.left[cells.owner] + pad
        boxes = np.stack([cells.box_rows + 2 * pad, cells.box_cols + 2 * pad], axis=1)  # each pose's box, padded
        shown = np.flatnonzero(np.bincount(owner, minlength=count))
        if len(shown) == 0:
            return np.zeros(count, np.int64), np.zeros(count, np.int64)
        stack = np.zeros((count, *(boxes[shown].max(axis=0) + 2 * reach_cells)), bool)
        stack[owner, rows + reach_cells, cols + reach_cells] = True
        # Closing keeps every occupied cell: they lie more than EDGE_CLOSING cells inside the padding.
        closed = ndimage.binary_closing(stack, ndimage.generate_binary_structure(2, 1)[None], iterations=EDGE_CLOSING)
        smooth = np.zeros(stack.shape, np.float32)
        for c in shown:
            h, w = boxes[c]
            box = closed[c, reach_cells:reach_cells + h, reach_cells:reach_cells + w]
            smooth[c, :h + 2 * reach_cells, :w + 2 * reach_cells] = np.pad(box, reach_cells, mode="symmetric")
        rows, cols = rows + reach_cells, cols + reach_cells
        edge = np.flatnonzero(~(closed[owner, rows, cols + 1] & closed[owner, rows, cols - 1]
                                & closed[owner, rows + 1, cols] & closed[owner, rows - 1, cols]))
        # Outward: down the gradient of the smoothed silhouette, not along the grid's axes.
        down_rows, down_cols = np.gradient(ndimage.gaussian_filter(smooth, (0, EDGE_CLOSING, EDGE_CLOSING)), axis=(1, 2))
        at = owner[edge], rows[edge], cols[edge]
        out = -np.stack([down_rows[at], down_cols[at]], axis=1)
        norm = np.linalg.norm(out, axis=1)
        defined = norm > 1e-3
        edge, out = edge[defined], out[defined] / norm[defined, None]
        stride = strides[owner[edge]]
        reach = np.maximum(2 * stride, f.boundary_probe_m * K[0, 0] / zr[edge])
        pv = np.round(vv[edge] + out[:, 0] * reach).astype(np.int64)
        pu = np.round(uu[edge] + out[:, 1] * reach).astype(np.int64)
        keep = (pv >= 0) & (pv < height) & (pu >= 0) & (pu < width)
        pv, pu, edge, stride = pv[keep], pu[keep], edge[keep], stride[keep]
        pose = owner[edge]
        mr = pv // stride - cells.top[pose] + pad
        mc = pu // stride - cells.left[pose] + pad
        within = (mr >= 0) & (mr < boxes[pose, 0]) & (mc >= 0) & (mc < boxes[pose, 1])
        within[within] = closed[pose[within], mr[within] + reach_cells, mc[within] + reach_cells]
        zo = observed.depth[pv, pu]
        keep = (zo > 0) & ~within  # with depth, and outside the silhouette
        if support is not None:
            keep &= np.abs(support.signed_distance(back_project(pu, pv, zo, K))) > f.support_plane_distance_m
        continued = keep & (np.abs(zo - zr[edge]) <= f.depth_tolerance_m)
        return np.bincount(pose[keep], minlength=count), np.bincount(pose[continued], minlength=count)

    def _normal_weights(self, rendered: np.ndarray, observed: np.ndarray) -> np.ndarray:
        """1 for agreeing normals, falling linearly to 0 at ``depth_normal_max_angle_deg``;
        1 where the image has no normal (no evidence against)."""
        c = np.cos(np.radians(self.config.depth_normal_max_angle_deg))
        cos = np.einsum("ij,ij->i", rendered, observed)
        known = np.any(observed != 0, axis=1)
        return np.where(known, np.clip((cos - c) / (1.0 - c), 0.0, 1.0), 1.0)

    def _color_weights(self, model: np.ndarray, observed: np.ndarray, known: np.ndarray, owner: np.ndarray,
                       count: int) -> np.ndarray:
        """Gaussian weights of the colour residual after one gain per channel and pose (fitted
        over the pose's inliers, ``owner`` the pose of each of ``count``, bounded by
        ``color_gain_min``/``max``) and a per-pixel brightness (bounded by
        :data:`SHADING_RANGE`); 1 where the colour is unknown."""
        f = self.config
        weights = np.ones(len(model))
        if not known.any():
            return weights
        m, o, owner = model[known].astype(np.float64), observed[known].astype(np.float64), owner[known]
        energy = np.stack([np.bincount(owner, m[:, k] * m[:, k], minlength=count) for k in range(3)], axis=1)
        fit = np.stack([np.bincount(owner, m[:, k] * o[:, k], minlength=count) for k in range(3)], axis=1)
        gain = np.where(energy > 0, fit / np.maximum(energy, 1e-12), 1.0)
        g = m * np.clip(gain, f.color_gain_min, f.color_gain_max)[owner]
        norm = np.sum(g * g, axis=1)
        scale = np.clip(np.sum(g * o, axis=1) / np.maximum(norm, 1e-12), 1.0 / SHADING_RANGE, SHADING_RANGE)
        residual = np.linalg.norm(scale[:, None] * g - o, axis=1)
        weights[known] = np.exp(-0.5 * (residual / f.depth_color_sigma) ** 2)
        return weights


def _empty(stride: int) -> DepthCheck:
    return DepthCheck(0, 0, 0, 0, 0, 0.0, 0.0, stride)


def claims_overlap(a: DepthCheck, b: DepthCheck) -> float:
    """The share of the smaller claim (cells of inliers) that the other also claims."""
    smaller = min(len(a.claimed), len(b.claimed))
    if smaller == 0:
        return 0.0
    return len(np.intersect1d(a.claimed, b.claimed, assume_unique=True)) / smaller

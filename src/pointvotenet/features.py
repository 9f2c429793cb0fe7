"""Per-point surface features: unit normals oriented towards the camera, and curvature.

As PCL computes them (paper 2.2): the covariance of the neighbours within a support radius;
the normal is the eigenvector of the smallest eigenvalue, the curvature (surface variation,
Pauly et al. 2002) is the smallest eigenvalue over the sum of the three.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pointvotenet.errors import InputError


@dataclass
class SurfaceFeatures:
    """Attributes:
    normals: ``(N, 3) float64`` unit normals, oriented so that ``dot(n, viewpoint - p) >= 0``.
    curvature: ``(N,) float64`` in [0, 1/3]; 0 on a plane.
    """

    normals: np.ndarray
    curvature: np.ndarray


def estimate_normals(
    points: np.ndarray,
    radius: float = 0.01,
    viewpoint: np.ndarray = (0.0, 0.0, 0.0),
    max_neighbours: int = 64,
) -> SurfaceFeatures:
    """Normals and curvature from the covariance of each point's radius neighbourhood.

    Args:
        points: ``(N, 3)`` points in the camera frame, metres.
        radius: support radius in metres (paper: 1 cm).
        viewpoint: ``(3,)`` camera centre in the frame of ``points``; normals face it.
        max_neighbours: use at most this many nearest neighbours inside the radius (bounds the
            cost in dense regions).

    Returns:
        :class:`SurfaceFeatures`. A point with fewer than 3 neighbours gets the unit vector
        towards the viewpoint as its normal and curvature 0.
    """
    import open3d as o3d

    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"expected points of shape (N, 3), got {points.shape}")
    if not np.all(np.isfinite(points)):
        raise InputError("points contain NaN or inf; drop invalid points first")
    if len(points) == 0:
        return SurfaceFeatures(np.zeros((0, 3)), np.zeros(0))
    cov, count = radius_covariances(points, radius)
    crowded = np.flatnonzero(count > max_neighbours)
    if len(crowded):  # the nearest max_neighbours only, as PCL and Open3D's hybrid search take them
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        cloud.estimate_covariances(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=max_neighbours))
        cov[crowded] = np.asarray(cloud.covariances)[crowded]
    few = count < 3
    normals, curvature = smallest_eigenvector(cov)
    to_view = np.asarray(viewpoint, dtype=np.float64) - points
    to_view_unit = to_view / np.maximum(np.linalg.norm(to_view, axis=1, keepdims=True), 1e-12)
    normals[few] = to_view_unit[few]
    curvature[few] = 0.0
    flip = np.einsum("ij,ij->i", normals, to_view) < 0
    normals[flip] *= -1.0
    return SurfaceFeatures(normals, np.clip(curvature, 0.0, 1.0 / 3.0))


def radius_covariances(points: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """``(N, 3, 3)`` covariance (divided by the count) of each point's neighbours strictly
    within ``radius`` (itself included), and ``(N,)`` their count.

    From one flat radius search: the neighbour sums are products of the sparse incidence
    matrix with the points and their outer products, on points relative to their mean (which
    keeps the cancellation in ``E[pp^T] - E[p]E[p]^T`` below 1e-10 of a millimetre-sized
    covariance).
    """
    from scipy.sparse import csr_matrix

    from pointvotenet.neighbourhoods import radius_pairs

    centred = points - points.mean(axis=0)
    pairs = radius_pairs(centred, centred, radius)
    count = pairs.counts
    S = csr_matrix((np.ones(len(pairs.members)), pairs.members, pairs.splits), shape=(len(points), len(points)))
    n = np.maximum(count, 1)[:, None]
    mean = (S @ centred) / n
    outer = (centred[:, :, None] * centred[:, None, :]).reshape(-1, 9)
    cov = ((S @ outer) / n).reshape(-1, 3, 3) - mean[:, :, None] * mean[:, None, :]
    return cov, count


def estimate_normals_from_depth(
    points: np.ndarray,
    depth_m: np.ndarray,
    K: np.ndarray,
    radius: float = 0.01,
    window: int = 7,
    chunk: int = 32768,
) -> SurfaceFeatures:
    """Normals and curvature from the organised depth image, without a k-d tree.

    For each point, a ``window x window`` grid of pixels spans the square that a sphere of
    ``radius`` covers in the image at the point's depth (half-width ``radius * f / z`` pixels);
    the back-projected pixels that lie within ``radius`` of the point are its neighbours, and
    their covariance gives the normal and curvature as in :func:`estimate_normals`. The window
    is a fixed number of pixels whatever the depth, so the cost is ``window^2`` per point.

    Args:
        points: ``(N, 3)`` camera-frame points, metres, seen by this image (any points near its
            surface: a thinned cloud's centroids are fine).
        depth_m: ``(H, W)`` depth along the optical axis, metres; 0 or non-finite is no depth.
        K: ``(3, 3)`` intrinsics of ``depth_m``, pixels.
        radius: support radius in metres (paper: 1 cm).
        window: pixels per side of the sampling grid.
        chunk: points per block (bounds memory: about ``chunk * window^2 * 40`` bytes).

    Returns:
        :class:`SurfaceFeatures`, normals towards the camera at the origin. A point with fewer
        than 3 neighbours gets the unit vector towards the camera and curvature 0.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"expected points of shape (N, 3), got {points.shape}")
    if not np.all(points[:, 2] > 0):
        raise InputError("points must lie in front of the camera (z > 0) to be looked up in its depth image")
    depth = np.where(np.isfinite(depth_m) & (depth_m > 0), depth_m, 0.0).astype(np.float32)
    height, width = depth.shape
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    steps = np.linspace(-1.0, 1.0, window)
    cov = np.zeros((len(points), 3, 3))
    count = np.zeros(len(points), dtype=np.int64)
    for lo in range(0, len(points), chunk):
        q = points[lo:lo + chunk]
        z = q[:, 2]
        u = fx * q[:, 0] / z + cx
        v = fy * q[:, 1] / z + cy
        cols = np.rint(u[:, None] + (radius * fx / z)[:, None] * steps).astype(np.int64)  # (n, w)
        rows = np.rint(v[:, None] + (radius * fy / z)[:, None] * steps).astype(np.int64)
        inside_u, inside_v = (cols >= 0) & (cols < width), (rows >= 0) & (rows < height)
        cols, rows = np.clip(cols, 0, width - 1), np.clip(rows, 0, height - 1)
        d = depth[rows[:, :, None], cols[:, None, :]]  # (n, w, w)
        d = np.where(inside_v[:, :, None] & inside_u[:, None, :], d, 0.0)
        # Offsets from the point, float32 (centimetre-sized numbers).
        dx = ((cols[:, None, :] - cx) * d / fx - q[:, 0, None, None]).astype(np.float32)
        dy = ((rows[:, :, None] - cy) * d / fy - q[:, 1, None, None]).astype(np.float32)
        dz = (d - q[:, 2, None, None]).astype(np.float32)
        near = (d > 0) & (dx * dx + dy * dy + dz * dz < radius * radius)
        w = near.reshape(len(q), -1).astype(np.float32)
        n = w.sum(axis=1)
        offsets = [a.reshape(len(q), -1) for a in (dx, dy, dz)]
        safe = np.maximum(n, 1.0)
        mean = [np.einsum("nk,nk->n", w, a) / safe for a in offsets]
        block = cov[lo:lo + chunk]
        for i in range(3):
            for j in range(i, 3):
                block[:, i, j] = block[:, j, i] = np.einsum("nk,nk,nk->n", w, offsets[i], offsets[j]) / safe - mean[i] * mean[j]
        count[lo:lo + chunk] = n
    normals, curvature = smallest_eigenvector(cov)
    to_view = -points / np.linalg.norm(points, axis=1, keepdims=True)
    few = count < 3
    normals[few] = to_view[few]
    curvature[few] = 0.0
    flip = np.einsum("ij,ij->i", normals, to_view) < 0
    normals[flip] *= -1.0
    return SurfaceFeatures(normals, np.clip(curvature, 0.0, 1.0 / 3.0))


def smallest_eigenvector(cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form eigen-analysis of symmetric positive semi-definite ``(N, 3, 3)`` matrices.

    Smith's trigonometric solution (Comm. ACM 4(4), 1961) for the smallest eigenvalue, its
    eigenvector from the largest cross product of two rows of ``A - lambda I``; several times
    faster than ``numpy.linalg.eigh`` on millions of 3x3 matrices.

    Returns:
        ``(N, 3)`` unit eigenvectors of the smallest eigenvalue, and ``(N,)`` that eigenvalue
        divided by the trace (0 where the trace is 0).
    """
    cov = np.asarray(cov, dtype=np.float64)
    trace = np.einsum("nii->n", cov)
    scale = np.where(trace > 0, trace, 1.0)
    A = cov / scale[:, None, None]  # eigenvalues now sum to 1 (or 0)
    q = np.einsum("nii->n", A) / 3.0
    p1 = A[:, 0, 1] ** 2 + A[:, 0, 2] ** 2 + A[:, 1, 2] ** 2
    p2 = (A[:, 0, 0] - q) ** 2 + (A[:, 1, 1] - q) ** 2 + (A[:, 2, 2] - q) ** 2 + 2.0 * p1
    p = np.sqrt(p2 / 6.0)
    isotropic = p < 1e-12
    B = (A - q[:, None, None] * np.eye(3)) / np.where(isotropic, 1.0, p)[:, None, None]
    r = np.clip(np.linalg.det(B) / 2.0, -1.0, 1.0)
    phi = np.arccos(r) / 3.0
    smallest = np.where(isotropic, q, q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0))
    M = A - smallest[:, None, None] * np.eye(3)
    crosses = np.stack(
        [np.cross(M[:, 0], M[:, 1]), np.cross(M[:, 0], M[:, 2]), np.cross(M[:, 1], M[:, 2])], axis=1
    )
    norms = np.linalg.norm(crosses, axis=2)
    best = np.argmax(norms, axis=1)
    vec = crosses[np.arange(len(cov)), best]
    good = norms[np.arange(len(cov)), best] > 1e-10
    vec[good] /= norms[np.arange(len(cov)), best][good, None]
    if not np.all(good):  # repeated smallest eigenvalue (a line or a point): fall back to eigh
        _, evecs = np.linalg.eigh(cov[~good])
        vec[~good] = evecs[:, :, 0]
    curvature = np.where(trace > 0, smallest, 0.0)
    return vec, np.maximum(curvature, 0.0)


@dataclass
class SceneCloud:
    """A scene ready for sampling: points with normals, curvature and (optional) colours.

    Attributes:
        points: ``(N, 3) float64`` camera frame, metres.
        normals: ``(N, 3) float64`` unit, towards the camera.
        curvature: ``(N,) float64``.
        colors: ``(N, 3) float64`` RGB in [0, 1], or None.
    """

    points: np.ndarray
    normals: np.ndarray
    curvature: np.ndarray
    colors: np.ndarray | None

    def __len__(self) -> int:
        return len(self.points)

    def point_features(self, use_rgb: bool) -> np.ndarray:
        """``(N, 7)`` or ``(N, 10)`` float32: xyz, normal, curvature[, rgb] (xyz not yet centred)."""
        parts = [self.points, self.normals, self.curvature[:, None]]
        if use_rgb:
            if self.colors is None:
                raise InputError("colour features were asked for but the scene has no RGB")
            parts.append(self.colors)
        return np.concatenate(parts, axis=1).astype(np.float32)


def prepare_scene(points: np.ndarray, colors: np.ndarray | None, radius: float, max_neighbours: int = 64,
                  voxel: float = 0.0) -> SceneCloud:
    """Features of a camera-frame cloud (camera at the origin): normals and curvature over ``radius``.

    With ``voxel`` > 0 the cloud is first thinned to one centroid (and mean colour) per voxel.
    """
    if voxel > 0:
        from pointvotenet.voxel import voxel_downsample

        grid = voxel_downsample(points, voxel, colors)
        points, colors = grid.points, grid.attributes
    feats = estimate_normals(points, radius=radius, viewpoint=np.zeros(3), max_neighbours=max_neighbours)
    return SceneCloud(np.asarray(points, dtype=np.float64), feats.normals, feats.curvature, colors)

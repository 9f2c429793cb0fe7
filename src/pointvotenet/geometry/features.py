"""Per-point surface features: unit normals oriented towards the camera, and curvature.

As PCL computes them (paper 2.2): the covariance of the neighbours within a support radius;
the normal is the eigenvector of the smallest eigenvalue, the curvature (surface variation,
Pauly et al. 2002) is the smallest eigenvalue over the sum of the three.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pointvotenet.errors import InputError
from pointvotenet.geometry.neighbourhoods import RadiusIndex, member_covariances
from pointvotenet.geometry.voxel import voxel_downsample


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
    index: RadiusIndex | None = None,
) -> SurfaceFeatures:
    """Normals and curvature from the covariance of each point's radius neighbourhood.

    Args:
        points: ``(N, 3)`` points in the camera frame, metres.
        radius: support radius in metres (paper: 1 cm).
        viewpoint: ``(3,)`` camera centre in the frame of ``points``; normals face it.
        max_neighbours: use at most this many nearest neighbours inside the radius (bounds the
            cost in dense regions).
        index: a :class:`~pointvotenet.geometry.neighbourhoods.RadiusIndex` over ``points``, if one
            is kept for later searches (None builds one for this search).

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
    def nearest_only() -> np.ndarray:  # the nearest max_neighbours in the radius, as PCL and Open3D take them
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        cloud.estimate_covariances(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=max_neighbours))
        return np.asarray(cloud.covariances)

    if typical_neighbours(points, radius, index) > max_neighbours:  # dense (unthinned) clouds
        cov = nearest_only()
        # Open3D gives the identity to points with fewer than 3 neighbours; a real covariance
        # within a radius r has trace <= r^2, far below 3 for any radius under a metre.
        few = np.abs(np.einsum("nii->n", cov) - 3.0) < 1e-9
    else:  # thinned clouds: every neighbour from one flat search, the crowded few again
        cov, count = radius_covariances(points, radius, index)
        crowded = np.flatnonzero(count > max_neighbours)
        if len(crowded):
            cov[crowded] = nearest_only()[crowded]
        few = count < 3
    normals, curvature = smallest_eigenvector(cov)
    to_view = np.asarray(viewpoint, dtype=np.float64) - points
    to_view_unit = to_view / np.maximum(np.linalg.norm(to_view, axis=1, keepdims=True), 1e-12)
    normals[few] = to_view_unit[few]
    curvature[few] = 0.0
    flip = np.einsum("ij,ij->i", normals, to_view) < 0
    normals[flip] *= -1.0
    return SurfaceFeatures(normals, np.clip(curvature, 0.0, 1.0 / 3.0))


def typical_neighbours(points: np.ndarray, radius: float, index: RadiusIndex | None = None,
                       probes: int = 1000, indexed: int = 20000) -> float:
    """The mean number of points within ``radius`` of a point, from ``probes`` evenly spread
    points searched in ``index`` (over ``points``) or, without one, in a fixed random share of
    the points (about ``indexed`` of them; the counts scaled up by the share)."""
    probe = points[:: max(1, len(points) // probes)]
    if index is not None:
        return float(index.pairs(probe, radius).counts.mean())
    share = min(1.0, indexed / max(len(points), 1))
    kept = points[np.random.default_rng(0).random(len(points)) < share]
    return float(RadiusIndex(kept, radius).pairs(probe, radius).counts.mean()) / share


def radius_covariances(points: np.ndarray, radius: float,
                       index: RadiusIndex | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(N, 3, 3)`` covariance (divided by the count) of each point's neighbours strictly
    within ``radius`` (itself included), and ``(N,)`` their count, from one flat radius search
    (in ``index``, a :class:`RadiusIndex` over ``points``, when given)."""
    pairs = (index if index is not None else RadiusIndex(points, radius)).pairs(points, radius)
    return member_covariances(points, pairs), pairs.counts


def smallest_eigenvector(cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form eigen-analysis of symmetric positive semi-definite ``(N, 3, 3)`` matrices.

    Smith's trigonometric solution (Comm. ACM 4(4), 1961) for the smallest eigenvalue, its
    eigenvector from the largest cross product of two rows of ``A - lambda I``. Each of the six
    distinct entries is one flat array, so every step is a pass over ``N`` numbers: several
    times faster than ``numpy.linalg.eigh`` (and than the same algebra on ``(N, 3, 3)`` arrays)
    on the 100,000 matrices of a frame.

    Returns:
        ``(N, 3)`` unit eigenvectors of the smallest eigenvalue, and ``(N,)`` that eigenvalue
        divided by the trace (0 where the trace is 0).
    """
    cov = np.asarray(cov, dtype=np.float64)
    trace = cov[:, 0, 0] + cov[:, 1, 1] + cov[:, 2, 2]
    inverse = 1.0 / np.where(trace > 0, trace, 1.0)  # eigenvalues then sum to 1 (or 0)
    xx, yy, zz, xy, xz, yz = (cov[:, i, j] * inverse for i, j in ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)))
    q = (xx + yy + zz) / 3.0
    p1 = xy * xy + xz * xz + yz * yz
    p = np.sqrt(((xx - q) ** 2 + (yy - q) ** 2 + (zz - q) ** 2 + 2.0 * p1) / 6.0)
    isotropic = p < 1e-12
    # det(B) / 2 for B = (A - q I) / p, written out for a symmetric matrix.
    bx, by, bz = xx - q, yy - q, zz - q
    det = bx * (by * bz - yz * yz) - xy * (xy * bz - yz * xz) + xz * (xy * yz - by * xz)
    r = np.clip(det / (2.0 * np.where(isotropic, 1.0, p) ** 3), -1.0, 1.0)
    smallest = np.where(isotropic, q, q + 2.0 * p * np.cos(np.arccos(r) / 3.0 + 2.0 * np.pi / 3.0))
    mx, my, mz = xx - smallest, yy - smallest, zz - smallest  # the diagonal of M = A - lambda I
    # The cross products of M's rows (x, y, z): x by y, x by z, y by z; the longest is the most
    # accurate eigenvector (the first of equals, as argmax takes it).
    crosses = ((xy * yz - xz * my, xz * xy - mx * yz, mx * my - xy * xy),
               (xy * mz - xz * yz, xz * xz - mx * mz, mx * yz - xy * xz),
               (my * mz - yz * yz, yz * xz - xy * mz, xy * yz - my * xz))
    n0, n1, n2 = (a * a + b * b + c * c for a, b, c in crosses)
    first, second = (n0 >= n1) & (n0 >= n2), n1 >= n2
    vec = np.stack([np.where(first, c0, np.where(second, c1, c2)) for c0, c1, c2 in zip(*crosses)], axis=1)
    norm = np.sqrt(np.where(first, n0, np.where(second, n1, n2)))
    good = norm > 1e-10
    vec[good] /= norm[good, None]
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
        index: the :class:`~pointvotenet.geometry.neighbourhoods.RadiusIndex` over the points, built
            once for the features and kept for the spheres' searches.
    """

    points: np.ndarray
    normals: np.ndarray
    curvature: np.ndarray
    colors: np.ndarray | None
    index: RadiusIndex | None = field(default=None, repr=False, compare=False)
    _thinned: dict = field(default_factory=dict, repr=False, compare=False)

    def radius_index(self) -> RadiusIndex:
        """The scene's radius index (built now if the scene came without one)."""
        if self.index is None:
            self.index = RadiusIndex(self.points)
        return self.index

    def thinned(self, voxel_m: float) -> np.ndarray:
        """The points thinned to one centroid per ``voxel_m`` cube (the anchor grid), computed
        once per size."""
        if voxel_m not in self._thinned:
            self._thinned[voxel_m] = voxel_downsample(self.points, voxel_m).points
        return self._thinned[voxel_m]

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
        grid = voxel_downsample(points, voxel, colors)
        points, colors = grid.points, grid.attributes
    index = RadiusIndex(points, radius)
    feats = estimate_normals(index.points, radius=radius, viewpoint=np.zeros(3), max_neighbours=max_neighbours, index=index)
    return SceneCloud(index.points, feats.normals, feats.curvature, colors, index)

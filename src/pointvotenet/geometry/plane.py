"""The dominant plane of a scene (RANSAC): the table or floor objects stand on."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Plane:
    """``normal . x + offset = 0``, the unit normal pointing to the camera's side (the origin);
    ``inliers`` indexes the points it was fitted to."""

    normal: np.ndarray
    offset: float
    inliers: np.ndarray

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """Metres; positive on the camera's side, negative behind (inside) the plane."""
        return points @ self.normal + self.offset


def dominant_plane(points: np.ndarray, distance_m: float, min_fraction: float = 0.0, iterations: int = 200,
                   seed: int = 0, max_points: int | None = None) -> Plane | None:
    """The plane with the most points within ``distance_m`` (Open3D's RANSAC, seeded), or None
    when it holds fewer than ``min_fraction`` of the points (or there are fewer than 3).

    With ``max_points``, RANSAC runs on a random subset of that many points (faster, about the
    same plane) and the inliers are then all points within ``distance_m`` of it."""
    import open3d as o3d

    if len(points) < 3:
        return None
    points = np.asarray(points, dtype=np.float64)
    subset = points
    if max_points is not None and len(points) > max_points:
        subset = points[np.random.default_rng(seed).choice(len(points), max_points, replace=False)]
    o3d.utility.random.seed(seed)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(subset))
    (a, b, c, d), inliers = cloud.segment_plane(distance_threshold=distance_m, ransac_n=3, num_iterations=iterations)
    normal, offset = np.array([a, b, c], dtype=np.float64), float(d)
    scale = np.linalg.norm(normal)
    normal, offset = normal / scale, offset / scale
    if offset < 0:  # the origin (the camera) must lie on the positive side
        normal, offset = -normal, -offset
    plane = Plane(normal, offset, np.asarray(inliers, dtype=np.int64))
    if subset is not points:
        plane.inliers = np.flatnonzero(np.abs(plane.signed_distance(points)) <= distance_m)
    if len(plane.inliers) < max(min_fraction * len(points), 3):
        return None
    return plane

"""What the camera can see of a posed model: the observed surface as a z-buffer, and the model
points that face the camera and lie in front of it. Shared by ICP (the side to align) and
verification (the points to score)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pointvotenet.geometry.plane import Plane
from pointvotenet.geometry.transforms import apply, apply_each, rotate, rotate_each


@dataclass
class DepthBuffer:
    """The observed surface as a z-buffer: for each pixel of a pinhole camera, the nearest depth.

    Built from the scene points, so it works for point clouds as well as depth images.
    """

    K: np.ndarray
    depth: np.ndarray
    # Points that project outside the image are hidden (True) or in plain view (False).
    outside_hides: bool = False

    @staticmethod
    def from_depth(K: np.ndarray, depth_m: np.ndarray, missing_hides: bool = False,
                   outside_hides: bool = False) -> "DepthBuffer":
        """The buffer of a depth image ``(H, W)`` in metres. Pixels without depth (0) block
        nothing, or with ``missing_hides`` hide every point on their ray: where the sensor
        returned nothing (grazing or dark surfaces), a model point can be neither confirmed
        nor refuted. Likewise, with ``outside_hides``, for points outside the image: the
        camera did not look there."""
        return DepthBuffer(K, np.where(depth_m > 0, depth_m, 0.0 if missing_hides else np.inf), outside_hides)

    @staticmethod
    def from_points(points_cam: np.ndarray, K: np.ndarray, width: int, height: int) -> "DepthBuffer":
        z = points_cam[:, 2]
        front = z > 1e-6
        u = np.round(K[0, 0] * points_cam[front, 0] / z[front] + K[0, 2]).astype(np.int64)
        v = np.round(K[1, 1] * points_cam[front, 1] / z[front] + K[1, 2]).astype(np.int64)
        inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
        depth = np.full(height * width, np.inf)
        np.minimum.at(depth, v[inside] * width + u[inside], z[front][inside])
        return DepthBuffer(K, depth.reshape(height, width))

    def occluded(self, points_cam: np.ndarray, tolerance: float) -> np.ndarray:
        """``(N,) bool``: points farther than the observed surface (plus tolerance) on their ray,
        and with ``outside_hides`` those outside the image."""
        h, w = self.depth.shape
        z = points_cam[:, 2]
        safe = np.where(z > 1e-6, z, 1.0)
        u = np.round(self.K[0, 0] * points_cam[:, 0] / safe + self.K[0, 2]).astype(np.int64)
        v = np.round(self.K[1, 1] * points_cam[:, 1] / safe + self.K[1, 2]).astype(np.int64)
        inside = (u >= 0) & (u < w) & (v >= 0) & (v < h) & (z > 1e-6)
        observed = np.full(len(points_cam), -np.inf if self.outside_hides else np.inf)
        observed[inside] = self.depth[v[inside], u[inside]]
        return z > observed + tolerance


def visible_model_points(
    T_cam_model: np.ndarray, points_model: np.ndarray, normals_model: np.ndarray, buffer: DepthBuffer | None, tolerance: float,
    support: Plane | None = None, max_view_angle_deg: float = 90.0,
) -> np.ndarray:
    """``(M,) bool``: model points that face the camera and are not behind the observed surface.

    With a ``support`` plane (not in the paper), a pose that reaches more than ``tolerance``
    out in front of it keeps its points more than ``tolerance`` behind it: they are not hidden
    by the table but inside it, and count against the pose. (A pose wholly behind the plane,
    as behind a wall, is hidden by it as usual.) With ``max_view_angle_deg`` under 90 (not in
    the paper), points whose normal is more than that from the ray to the camera are hidden
    too: seen nearly edge-on, a surface covers few pixels, and a pose a few millimetres off
    puts its points beside them, on whatever lies behind."""
    points_cam = apply(T_cam_model, points_model)
    return _visible(points_cam[:, None], rotate(T_cam_model, normals_model)[:, None], buffer, tolerance, support,
                    max_view_angle_deg)[:, 0]


def visible_model_points_each(
    T_cam_models: np.ndarray, points_model: np.ndarray, normals_model: np.ndarray, buffer: DepthBuffer | None,
    tolerance: float, support: Plane | None = None, max_view_angle_deg: float = 90.0,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`visible_model_points` of each pose of ``T_cam_models (C, 4, 4)`` at once: the
    ``(M, C) bool`` visibility and the posed points ``(M, C, 3)``."""
    points_cam = apply_each(T_cam_models, points_model)
    normals_cam = rotate_each(T_cam_models, normals_model)
    return _visible(points_cam, normals_cam, buffer, tolerance, support, max_view_angle_deg), points_cam


def _visible(points_cam: np.ndarray, normals_cam: np.ndarray, buffer: DepthBuffer | None, tolerance: float,
             support: Plane | None, max_view_angle_deg: float) -> np.ndarray:
    """``(M, C) bool`` of posed points and normals ``(M, C, 3)`` (:func:`visible_model_points`)."""
    # Camera at the origin. Column by column: NumPy sums over an axis of three several times
    # slower, in the same order.
    towards = -(normals_cam[..., 0] * points_cam[..., 0] + normals_cam[..., 1] * points_cam[..., 1]
                + normals_cam[..., 2] * points_cam[..., 2])
    if max_view_angle_deg < 90.0:
        facing = towards > np.cos(np.radians(max_view_angle_deg)) * np.linalg.norm(points_cam, axis=2)
    else:
        facing = towards > 0
    if buffer is not None:
        flat = points_cam.reshape(-1, 3)
        hidden = buffer.occluded(flat, tolerance).reshape(facing.shape)
        if support is not None:
            height = support.signed_distance(flat).reshape(facing.shape)
            # Only a pose that reaches out in front of the plane keeps what lies inside it.
            hidden &= (height >= -tolerance) | ~np.any(height > tolerance, axis=0)
        facing &= ~hidden
    return facing

"""Pose verification by the multi-modal localisation loss (paper 2.1).

The model's points are posed in the scene; occluded ones are removed (facing away from the
camera, or behind the observed surface along their viewing ray); each remaining point is
paired with its nearest scene point (k-d tree). l_geometric is the RMS of the 3-D distances,
l_color the RMS of the RGB distances (1 when colour is not used), and
l_loc = l_geometric * l_color / s_KDE: the lower, the better. Optionally (not in the paper)
l_loc is also divided by a power of the fraction of the anchor's segmented foreground points
that the posed model explains (:func:`explained_fraction`) and by a power of the anchor's
object probability, model points inside the scene's dominant plane are not removed as hidden
by it, nearly edge-on model points and those outside the depth image are
(:func:`visible_model_points`, :class:`DepthBuffer`), and the model colours are scaled by the
brightness gain that fits the scene's best (:func:`color_loss`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from pointvotenet.plane import Plane
from pointvotenet.transforms import apply, rotate


@dataclass
class Verification:
    """Attributes: ``l_geometric`` (m), ``l_color`` (RGB in [0, 1], 1 without colour), ``l_loc``,
    ``visible`` (number of model points left after occlusion removal)."""

    l_geometric: float
    l_color: float
    l_loc: float
    visible: int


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
    normals_cam = rotate(T_cam_model, normals_model)
    towards = -np.einsum("ij,ij->i", normals_cam, points_cam)  # camera at the origin
    if max_view_angle_deg < 90.0:
        facing = towards > np.cos(np.radians(max_view_angle_deg)) * np.linalg.norm(points_cam, axis=1)
    else:
        facing = towards > 0
    if buffer is not None:
        hidden = buffer.occluded(points_cam, tolerance)
        if support is not None:
            height = support.signed_distance(points_cam)
            if np.any(height > tolerance):
                hidden &= height >= -tolerance
        facing &= ~hidden
    return facing


def explained_fraction(T_cam_model: np.ndarray, model_tree: cKDTree, scene_points: np.ndarray, distance: float) -> float:
    """Fraction of ``scene_points`` (camera frame) within ``distance`` of the posed model
    surface (``model_tree``: a k-d tree of dense model-frame surface samples, every side).

    Given the segmented foreground of the anchor a pose came from, it measures what the
    model-side losses cannot see: a pose that turns part of the object into or behind the
    supporting surface hides that part from the occlusion test (so l_geometric stays low),
    but leaves the scene points of the real part unexplained."""
    if len(scene_points) == 0:
        return 0.0
    R, t = T_cam_model[:3, :3], T_cam_model[:3, 3]
    # One thread: for a few hundred points, starting more costs more than it saves.
    nearest, _ = model_tree.query((scene_points - t) @ R, distance_upper_bound=distance)
    return float(np.mean(nearest <= distance))


def color_loss(colors_model: np.ndarray, colors_scene: np.ndarray, gain_min: float = 1.0, gain_max: float = 1.0) -> float:
    """RMS RGB distance between paired ``(N, 3)`` colours in [0, 1] after scaling the model's by
    the one gain in [gain_min, gain_max] that fits the scene's best (least squares, clipped).

    The gain absorbs what the model's albedo cannot know: exposure and light strength. It is
    one number for the whole pose, so a striped object still differs from a plain one, and
    bounded, so that a dark object does not explain a black one. At least 1e-3: a perfect match
    must not zero l_loc."""
    energy = float(np.sum(colors_model * colors_model))
    best = float(np.sum(colors_model * colors_scene)) / energy if energy > 0 else gain_min
    gain = min(max(best, gain_min), gain_max)
    return max(float(np.sqrt(np.mean(np.sum((gain * colors_model - colors_scene) ** 2, axis=1)))), 1e-3)


def verify(
    T_cam_model: np.ndarray,
    points_model: np.ndarray,
    normals_model: np.ndarray,
    colors_model: np.ndarray | None,
    scene_tree: cKDTree,
    scene_colors: np.ndarray | None,
    s_kde: float,
    buffer: DepthBuffer | None,
    occlusion_tolerance: float = 0.01,
    min_visible: int = 30,
    explained: float = 1.0,
    explained_exponent: float = 0.0,
    support: Plane | None = None,
    color_gain: tuple[float, float] = (1.0, 1.0),
    max_view_angle_deg: float = 90.0,
    probability: float = 1.0,
    probability_exponent: float = 0.0,
) -> Verification:
    """The localisation loss of one pose (see the module docstring).

    With ``explained_exponent`` > 0 (not in the paper) l_loc is further divided by
    ``explained`` (see :func:`explained_fraction`) to that power, and with
    ``probability_exponent`` > 0 by ``probability`` (the object probability the classifier gave
    the anchor the pose came from) to that power; with a ``support`` plane, model points inside
    it count, and ``max_view_angle_deg`` hides the nearly edge-on ones (see
    :func:`visible_model_points`); ``color_gain`` bounds the brightness gain of
    :func:`color_loss` ((1, 1): the paper's plain RGB distance)."""
    keep = visible_model_points(T_cam_model, points_model, normals_model, buffer, occlusion_tolerance, support,
                                max_view_angle_deg)
    n = int(keep.sum())
    if n < min_visible or s_kde <= 0:
        return Verification(float("inf"), float("inf"), float("inf"), n)
    distance, nearest = scene_tree.query(apply(T_cam_model, points_model[keep]))  # one thread: see explained_fraction
    l_geometric = float(np.sqrt(np.mean(distance**2)))
    l_color = 1.0
    if colors_model is not None and scene_colors is not None:
        l_color = color_loss(colors_model[keep], scene_colors[nearest], *color_gain)
    l_loc = l_geometric * l_color / s_kde
    if explained_exponent > 0:
        l_loc /= max(explained, 1e-3) ** explained_exponent
    if probability_exponent > 0:
        l_loc /= max(probability, 1e-3) ** probability_exponent
    return Verification(l_geometric, l_color, l_loc, n)

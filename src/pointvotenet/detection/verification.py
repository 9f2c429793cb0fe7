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
brightness gain that fits the scene's best (:func:`color_loss`). With
``verification.depth_exponent`` (not in the paper), l_loc is divided by a power of the share
of the pose's rendered silhouette that the depth image explains (:mod:`pointvotenet.detection.depth_check`).
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np
from scipy.spatial import cKDTree

from pointvotenet.config import VerificationConfig
from pointvotenet.detection.depth_check import DepthCheck, DepthChecker, ObservedImage
from pointvotenet.geometry.plane import Plane
from pointvotenet.geometry.visibility import DepthBuffer, visible_model_points_each
from pointvotenet.threads import cpu_threads

if TYPE_CHECKING:  # the scene stage's output, only named here
    from pointvotenet.detection.scene import SceneFeatures


class NearestPoints(Protocol):
    """What the loss asks of the scene: its nearest point to each of ``(N, 3)`` points, as
    :meth:`scipy.spatial.cKDTree.query` answers, ``(distances (N,), indices (N,))`` (a k-d tree,
    or the scene's :class:`~pointvotenet.detection.icp.SceneIcp`)."""

    def query(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


@dataclass
class Verification:
    """Attributes: ``l_geometric`` (m), ``l_color`` (RGB in [0, 1], 1 without colour), ``l_loc``,
    ``visible`` (number of model points left after occlusion removal), ``explained`` (the
    fraction of the anchor's foreground points near the pose) and ``depth`` (the comparison
    with the depth image, :class:`~pointvotenet.detection.depth_check.DepthCheck`, when it was made)."""

    l_geometric: float
    l_color: float
    l_loc: float
    visible: int
    explained: float = 1.0
    depth: DepthCheck | None = None


def explained_fraction(T_cam_model: np.ndarray, model_tree: cKDTree, scene_points: np.ndarray, distance: float) -> float:
    """Fraction of ``scene_points`` (camera frame) within ``distance`` of the posed model
    surface (``model_tree``: a k-d tree of dense model-frame surface samples, every side).

    Given the segmented foreground of the anchor a pose came from, it measures what the
    model-side losses cannot see: a pose that turns part of the object into or behind the
    supporting surface hides that part from the occlusion test (so l_geometric stays low),
    but leaves the scene points of the real part unexplained."""
    return float(explained_fractions(np.asarray(T_cam_model)[None], model_tree, [scene_points], distance)[0])


def explained_fractions(T_cam_models: np.ndarray, model_tree: cKDTree, scene_points: list[np.ndarray],
                        distance: float) -> np.ndarray:
    """:func:`explained_fraction` of each pose ``(C, 4, 4)`` and its own scene points, in one
    k-d tree query; ``(C,)``, 0 for a pose without points."""
    counts = np.array([len(points) for points in scene_points])
    if counts.sum() == 0:
        return np.zeros(len(counts))
    # Each pose's points in the model frame: (p - t) R.
    local = np.concatenate([(points - T[:3, 3]) @ T[:3, :3] for T, points in zip(T_cam_models, scene_points)])
    nearest, _ = model_tree.query(local, distance_upper_bound=distance, workers=cpu_threads())
    near = np.bincount(np.repeat(np.arange(len(counts)), counts), nearest <= distance, minlength=len(counts))
    return near / np.maximum(counts, 1)


def color_loss(colors_model: np.ndarray, colors_scene: np.ndarray, gain_min: float = 1.0, gain_max: float = 1.0) -> float:
    """RMS RGB distance between paired ``(N, 3)`` colours in [0, 1] after scaling the model's by
    the one gain in [gain_min, gain_max] that fits the scene's best (least squares, clipped).

    The gain absorbs what the model's albedo cannot know: exposure and light strength. It is
    one number for the whole pose, so a striped object still differs from a plain one, and
    bounded, so that a dark object does not explain a black one. At least 1e-3: a perfect match
    must not zero l_loc."""
    return float(color_losses(colors_model, colors_scene, np.zeros(len(colors_model), np.int64), 1, gain_min, gain_max)[0])


def color_losses(colors_model: np.ndarray, colors_scene: np.ndarray, pose: np.ndarray, count: int,
                 gain_min: float = 1.0, gain_max: float = 1.0) -> np.ndarray:
    """:func:`color_loss` of each of ``count`` poses, ``pose`` naming the pose of each pair;
    ``(count,)``, 1e-3 for a pose without pairs."""
    energy = np.bincount(pose, np.sum(colors_model * colors_model, axis=1), minlength=count)
    fit = np.bincount(pose, np.sum(colors_model * colors_scene, axis=1), minlength=count)
    gain = np.clip(np.where(energy > 0, fit / np.where(energy > 0, energy, 1.0), gain_min), gain_min, gain_max)
    residual = np.sum((gain[pose, None] * colors_model - colors_scene) ** 2, axis=1)
    pairs = np.bincount(pose, minlength=count)
    return np.maximum(np.sqrt(np.bincount(pose, residual, minlength=count) / np.maximum(pairs, 1)), 1e-3)


def verify_each(
    T_cam_models: np.ndarray,
    points_model: np.ndarray,
    normals_model: np.ndarray,
    colors_model: np.ndarray | None,
    scene_tree: NearestPoints,
    scene_colors: np.ndarray | None,
    s_kde: Sequence[float],
    buffer: DepthBuffer | None,
    occlusion_tolerance: float = 0.01,
    min_visible: int = 30,
    explained: Sequence[float] | None = None,
    explained_exponent: float = 0.0,
    support: Plane | None = None,
    color_gain: tuple[float, float] = (1.0, 1.0),
    max_view_angle_deg: float = 90.0,
    probability: Sequence[float] | None = None,
    probability_exponent: float = 0.0,
) -> list[Verification]:
    """The localisation loss of each pose of ``T_cam_models (C, 4, 4)`` (see the module
    docstring), with its own ``s_kde``, ``explained`` and ``probability`` (sequences of C; the
    last two 1 by default): the visibility of every pose in one pass and their nearest scene
    points in one query.

    With ``explained_exponent`` > 0 (not in the paper) l_loc is further divided by
    ``explained`` (see :func:`explained_fraction`) to that power, and with
    ``probability_exponent`` > 0 by ``probability`` (the object probability the classifier gave
    the anchor the pose came from) to that power; with a ``support`` plane, model points inside
    it count, and ``max_view_angle_deg`` hides the nearly edge-on ones (see
    :func:`~pointvotenet.geometry.visibility.visible_model_points`); ``color_gain`` bounds the
    brightness gain of :func:`color_loss` ((1, 1): the paper's plain RGB distance)."""
    count = len(T_cam_models)
    s_kde = np.asarray(s_kde, dtype=np.float64)
    explained = np.ones(count) if explained is None else np.asarray(explained, dtype=np.float64)
    probability = np.ones(count) if probability is None else np.asarray(probability, dtype=np.float64)
    keep, posed = visible_model_points_each(T_cam_models, points_model, normals_model, buffer, occlusion_tolerance,
                                            support, max_view_angle_deg)
    visible = keep.sum(axis=0)
    scored = (visible >= min_visible) & (s_kde > 0)
    pose, point = np.nonzero(keep.T & scored[:, None])  # pose by pose
    distance, nearest = scene_tree.query(posed[point, pose])
    pairs = np.maximum(np.bincount(pose, minlength=count), 1)
    l_geometric = np.sqrt(np.bincount(pose, distance**2, minlength=count) / pairs)
    l_color = np.ones(count)
    if colors_model is not None and scene_colors is not None:
        l_color = color_losses(colors_model[point], scene_colors[nearest], pose, count, *color_gain)
    l_loc = l_geometric * l_color / np.where(scored, s_kde, 1.0)
    if explained_exponent > 0:
        l_loc /= np.maximum(explained, 1e-3) ** explained_exponent
    if probability_exponent > 0:
        l_loc /= np.maximum(probability, 1e-3) ** probability_exponent
    inf = float("inf")
    return [Verification(float(l_geometric[c]), float(l_color[c]), float(l_loc[c]), int(visible[c]), float(explained[c]))
            if scored[c] else Verification(inf, inf, inf, int(visible[c]), float(explained[c])) for c in range(count)]


class Verifier:
    """Stage 8: the localisation loss of each pose, and the threshold that accepts it.

    Built once per model from the ``verification`` config section: the model points it scores
    (with normals and, for a colour model, colours), a k-d tree of the whole surface for the
    explained fraction, and the :class:`~pointvotenet.detection.depth_check.DepthChecker` of the dense
    surface. :meth:`scene` prepares what every pose of one scene shares.
    """

    def __init__(self, config: VerificationConfig, points: np.ndarray, normals: np.ndarray, colors: np.ndarray | None,
                 surface_points: np.ndarray, seed: int = 0, surface_normals: np.ndarray | None = None,
                 surface_colors: np.ndarray | None = None) -> None:
        self.config = config
        self.points, self.normals, self.colors = points, normals, colors
        self.model_tree = cKDTree(surface_points)
        self.seed = seed
        self.depth_checker = DepthChecker(config, surface_points, surface_normals, surface_colors, seed) \
            if surface_normals is not None else None

    @property
    def uses_depth(self) -> bool:
        """Whether l_loc reads the depth image (divided by the share it explains)."""
        return self.config.depth_exponent > 0

    def scene(self, prepared: SceneFeatures, buffer: DepthBuffer, observed: ObservedImage | None = None) -> "SceneVerifier":
        """What the poses of one scene share: its points, colours and k-d tree, its surface as a
        z-buffer, its support plane (the prepared scene's, fitted once for every object) and,
        when l_loc reads it, the observed image."""
        f, scene = self.config, prepared.scene
        support = prepared.support_plane(f.support_plane_distance_m, f.support_plane_min_fraction,
                                         self.seed) if f.support_plane else None
        if self.uses_depth and (observed is None or self.depth_checker is None):
            raise ValueError("verification.depth_exponent needs the observed image and the model's surface normals")
        return SceneVerifier(self, scene.points, scene.colors, prepared.icp(), buffer, support, observed)


@dataclass
class SceneVerifier:
    """A :class:`Verifier` with one scene prepared."""

    verifier: Verifier
    scene_points: np.ndarray
    scene_colors: np.ndarray | None
    scene_tree: NearestPoints
    buffer: DepthBuffer
    support: Plane | None
    observed: ObservedImage | None = None

    def each(self, T_cam_models: np.ndarray, foregrounds: list[np.ndarray], s_kdes: Sequence[float],
             probabilities: Sequence[float]) -> list[Verification]:
        """The loss of each pose ``(C, 4, 4)``, voted from an anchor whose segmented foreground
        points are the scene points ``foregrounds[c]`` (indices), with density ``s_kdes[c]`` and
        object probability ``probabilities[c]``, and its comparison with the depth image
        whenever the scene has one: all the poses in one pass of each kind."""
        v, f = self.verifier, self.verifier.config
        T_cam_models = np.asarray(T_cam_models, dtype=np.float64).reshape(-1, 4, 4)
        if len(T_cam_models) == 0:
            return []
        explained = explained_fractions(T_cam_models, v.model_tree, [self.scene_points[i] for i in foregrounds],
                                        f.explained_distance_m)
        checks = verify_each(T_cam_models, v.points, v.normals, v.colors, self.scene_tree, self.scene_colors, s_kdes,
                             self.buffer, occlusion_tolerance=f.occlusion_tolerance_m, min_visible=f.min_visible_points,
                             explained=explained, explained_exponent=f.explained_exponent, support=self.support,
                             color_gain=(f.color_gain_min, f.color_gain_max), max_view_angle_deg=f.max_view_angle_deg,
                             probability=probabilities, probability_exponent=f.probability_exponent)
        if self.observed is not None and v.depth_checker is not None:
            for check, depth in zip(checks, v.depth_checker.check_each(T_cam_models, self.observed, self.support)):
                check.depth = depth
                if f.depth_exponent > 0:  # not in the paper: l_loc divided by the share the depth image explains
                    check.l_loc /= max(depth.explained, 1e-3) ** f.depth_exponent
        return checks

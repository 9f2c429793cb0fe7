"""A configurable RGB-D sensor model, so that networks trained on renders work on real frames.

Depth: axial noise growing with distance as measured for the Kinect (Nguyen, Izadi, Lovell,
3DIMPVT 2012: sigma_z = 1.2 mm + 1.9 mm (z - 0.4 m)^2 / m^2), a 4 m range, quantisation of a structured-light
disparity (1/8 pixel steps over the baseline), missing pixels at depth discontinuities and
at grazing angles, random dropout. Colour: a per-frame gain and Gaussian noise.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class SensorModel:
    """Settings of :func:`apply_sensor`; ``SensorModel(enabled=False)`` gives perfect data."""

    enabled: bool = True
    max_range_m: float = 4.0  # beyond it a Kinect-like sensor returns nothing (applied even when disabled)
    noise_base_m: float = 0.0012
    noise_quadratic_m: float = 0.0019
    focal_baseline_m: float = 572.0 * 0.075  # fx (px) times the projector-camera baseline (m)
    disparity_step_px: float = 1.0 / 8.0
    edge_jump_m: float = 0.02
    edge_dropout: float = 0.6
    grazing_angle_deg: float = 78.0
    dropout: float = 0.003
    color_noise: float = 0.02


def apply_sensor(depth_m: np.ndarray, normals_cam: np.ndarray, rays_cam: np.ndarray, rgb: np.ndarray,
                 rng: np.random.Generator, model: SensorModel) -> tuple[np.ndarray, np.ndarray]:
    """Degrade a perfect rendering like a real sensor.

    Args:
        depth_m: ``(H, W)`` ideal depth in metres, 0 for no hit.
        normals_cam: ``(H, W, 3)`` unit normals facing the camera.
        rays_cam: ``(H, W, 3)`` viewing rays (any length).
        rgb: ``(H, W, 3)`` colour in [0, 1].
        rng: random generator.
        model: the sensor settings.

    Returns:
        Depth ``(H, W)`` in metres with 0 for missing pixels, and ``(H, W, 3) uint8`` colour.
    """
    depth_m = np.where(depth_m <= model.max_range_m, depth_m, 0.0)
    if not model.enabled:
        return depth_m, np.round(rgb * 255).astype(np.uint8)
    depth = depth_m.copy()
    valid = depth > 0
    sigma = model.noise_base_m + model.noise_quadratic_m * (depth - 0.4) ** 2
    depth[valid] += sigma[valid] * rng.standard_normal(int(valid.sum()))
    valid &= depth > 0.05  # noise cannot move a surface behind the camera
    if model.disparity_step_px > 0:
        disparity = model.focal_baseline_m / np.where(valid, depth, 1.0)
        disparity = np.maximum(np.round(disparity / model.disparity_step_px), 1) * model.disparity_step_px
        depth = np.where(valid, model.focal_baseline_m / disparity, 0.0)
    drop = np.zeros(depth.shape, dtype=bool)
    # Depth discontinuities: structured light loses pixels along occluding edges.
    padded = np.pad(depth_m, 1, mode="edge")
    jump = np.zeros(depth.shape)
    for dv, du in ((0, 1), (2, 1), (1, 0), (1, 2)):
        jump = np.maximum(jump, np.abs(padded[dv:dv + depth.shape[0], du:du + depth.shape[1]] - depth_m))
    drop |= (jump > model.edge_jump_m) & (rng.random(depth.shape) < model.edge_dropout)
    # Grazing angles: little light comes back from surfaces seen edge-on.
    unit = rays_cam / np.linalg.norm(rays_cam, axis=-1, keepdims=True)
    cos = np.abs(np.einsum("hwc,hwc->hw", normals_cam, unit))
    drop |= cos < np.cos(np.deg2rad(model.grazing_angle_deg))
    drop |= rng.random(depth.shape) < model.dropout
    depth[drop] = 0.0
    gain = rng.uniform(0.85, 1.15) * rng.uniform(0.93, 1.07, 3)
    noisy = rgb * gain + model.color_noise * rng.standard_normal(rgb.shape)
    return depth, np.round(np.clip(noisy, 0, 1) * 255).astype(np.uint8)


@dataclass
class StructuredLightModel:
    """A Kinect v1-like structured-light sensor, each setting with its source.

    - ``baseline_m``: the IR projector sits 7.5 cm beside the IR camera (Khoshelham and Oude
      Elberink, Sensors 12(2), 2012); points it cannot light give no depth (the shadow beside
      near edges). ``projector_left_probability``: the side, drawn per frame (0.5: unknown).
    - ``disparity_step_px``: disparities are measured in 1/8 pixel (Konolige and Mihelich 2011).
    - ``noise_base_m``, ``noise_quadratic_m``: axial noise 1.2 mm + 1.9 mm (z - 0.4 m)^2 / m^2
      (Nguyen, Izadi and Lovell, 3DIMPVT 2012), scaled per frame by ``noise_scale``.
    - ``smoothing_px``: depth is correlated over image windows (9 x 9 pixels, Konolige and
      Mihelich, Technical description of Kinect calibration, ROS wiki, 2011), which smooths it; a Gaussian of this sigma (drawn per frame)
      applied to disparity, across depth jumps too: that leaves flying pixels between the two
      surfaces, of which ``edge_missing`` are lost. Nguyen et al. measure a lateral noise of
      0.6-0.8 pixels at 0.5-2 m.
    - ``dark_albedo``: holes where too little projected light comes back (low IR reflectance,
      grazing angle, distance; Mallick, Das and Majumdar, IEEE Sensors Journal 14(6), 2014): a
      pixel is lost when reflectance x cos(angle) x (1 m / z)^2 falls below this level, drawn per
      frame; the reflectance is the surface's infrared one where the scene gives it, else the
      mean of its visible albedo.
    - ``specular_angle_deg``: on glossy surfaces seen within this angle of their normal the
      projected pattern saturates: a pixel loses its depth with probability 0.5 x the
      surface's glossiness (same review).
    - ``hole_fraction``: a share of the frame, drawn per frame, lost in smooth blobs (the review's
      holes from interference and ambient IR).
    - ``max_range_m``: the Kinect v1 range of 0.5-4 m (Khoshelham and Oude Elberink).
    - Colour: ``exposure`` (a global gain), ``white_balance`` (a gain per channel), ``gamma``, all
      drawn per frame, and Gaussian noise ``color_noise``: the camera's own settings, randomised.
    """

    baseline_m: float = 0.075
    projector_left_probability: float = 0.5
    disparity_step_px: float = 1.0 / 8.0
    noise_base_m: float = 0.0012
    noise_quadratic_m: float = 0.0019
    noise_scale: tuple[float, float] = (0.7, 1.8)
    smoothing_px: tuple[float, float] = (0.5, 1.2)
    edge_jump_m: float = 0.02
    edge_missing: float = 0.5
    dark_albedo: tuple[float, float] = (0.02, 0.08)
    specular_angle_deg: float = 8.0
    hole_fraction: tuple[float, float] = (0.0, 0.01)
    min_range_m: float = 0.4
    max_range_m: float = 4.0
    exposure: tuple[float, float] = (0.6, 1.5)
    white_balance: tuple[float, float] = (0.85, 1.15)
    gamma: tuple[float, float] = (0.8, 1.25)
    color_noise: float = 0.02

    def projector_cam(self, rng: np.random.Generator) -> np.ndarray:
        """The projector's position in the camera frame for one frame."""
        side = -1.0 if rng.random() < self.projector_left_probability else 1.0
        return np.array([side * self.baseline_m, 0.0, 0.0])


def apply_structured_light(rendering, fx: float, rng: np.random.Generator,
                           model: StructuredLightModel) -> tuple[np.ndarray, np.ndarray]:
    """Degrade a perfect rendering like a structured-light sensor (see :class:`StructuredLightModel`).

    Args:
        rendering: a :class:`pointvotenet.synth.render.Rendering` with albedo, glossiness and
            the projector's visibility.
        fx: focal length in pixels (disparity = fx x baseline / depth).
        rng: random generator.
        model: the sensor settings.

    Returns:
        Depth ``(H, W)`` in metres with 0 for missing pixels, and ``(H, W, 3) uint8`` colour.
    """
    from scipy.ndimage import gaussian_filter

    ideal = rendering.depth_m
    valid = (ideal >= model.min_range_m) & (ideal <= model.max_range_m)
    if rendering.projector_visible is not None:
        valid &= rendering.projector_visible
    # Smoothing in disparity over a few pixels; normalised over valid pixels only.
    fb = fx * model.baseline_m
    disparity = np.where(valid, fb / np.maximum(ideal, 1e-6), 0.0)
    sigma = rng.uniform(*model.smoothing_px)
    weight = gaussian_filter(valid.astype(np.float64), sigma, mode="nearest")
    smooth = gaussian_filter(disparity, sigma, mode="nearest") / np.maximum(weight, 1e-6)
    depth = np.where(valid, fb / np.maximum(smooth, 1e-9), 0.0)
    # Pixels the smoothing mixed across a depth jump: flying pixels, some of them lost.
    mixed = valid & (np.abs(depth - ideal) > model.edge_jump_m)
    valid &= ~(mixed & (rng.random(ideal.shape) < model.edge_missing))
    # Axial noise, drawn per frame, then the disparity quantisation.
    scale = rng.uniform(*model.noise_scale)
    sigma_z = scale * (model.noise_base_m + model.noise_quadratic_m * (depth - 0.4) ** 2)
    depth = depth + sigma_z * rng.standard_normal(ideal.shape)
    valid &= depth > model.min_range_m * 0.5
    disparity = fb / np.where(valid, depth, 1.0)
    disparity = np.maximum(np.round(disparity / model.disparity_step_px), 1) * model.disparity_step_px
    depth = fb / disparity
    # Too little light back: dark, grazing or far surfaces.
    unit = rendering.rays_cam / np.linalg.norm(rendering.rays_cam, axis=-1, keepdims=True)
    cos = np.abs(np.einsum("hwc,hwc->hw", rendering.normals_cam, unit))
    reflectance = rendering.albedo.mean(axis=-1) if rendering.albedo is not None else np.full(ideal.shape, 0.5)
    if rendering.ir_reflectance is not None:  # surfaces with an infrared return of their own
        reflectance = np.where(np.isnan(rendering.ir_reflectance), reflectance, rendering.ir_reflectance)
    signal = reflectance * cos / np.maximum(ideal, 1e-3) ** 2
    valid &= signal >= rng.uniform(*model.dark_albedo)
    # Saturated pattern on glossy surfaces seen nearly head-on.
    if rendering.glossy is not None:
        head_on = cos > np.cos(np.deg2rad(model.specular_angle_deg))
        valid &= ~(head_on & (rng.random(ideal.shape) < 0.5 * rendering.glossy))
    # Blobs of holes: smooth noise thresholded at the frame's hole fraction.
    fraction = rng.uniform(*model.hole_fraction)
    if fraction > 0:
        blobs = gaussian_filter(rng.standard_normal(ideal.shape), 6.0)
        valid &= blobs < np.quantile(blobs, 1.0 - fraction)
    depth = np.where(valid, depth, 0.0)
    # Colour: exposure, white balance, gamma and noise.
    gain = rng.uniform(*model.exposure) * rng.uniform(*model.white_balance, 3)
    rgb = np.clip(rendering.rgb * gain, 0.0, 1.0) ** rng.uniform(*model.gamma)
    rgb = rgb + model.color_noise * rng.standard_normal(rgb.shape)
    return depth, np.round(np.clip(rgb, 0, 1) * 255).astype(np.uint8)

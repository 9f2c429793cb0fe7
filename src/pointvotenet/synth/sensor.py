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

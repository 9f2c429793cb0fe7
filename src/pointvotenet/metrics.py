"""Pose errors: ADD and ADD-S (Hinterstoisser et al., ACCV 2012), in metres."""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from pointvotenet.transforms import apply


def add_error(T_est: np.ndarray, T_gt: np.ndarray, points_model: np.ndarray) -> float:
    """Mean distance between model points ``(N, 3)`` under the estimated and the true pose."""
    return float(np.linalg.norm(apply(T_est, points_model) - apply(T_gt, points_model), axis=1).mean())


def adds_error(T_est: np.ndarray, T_gt: np.ndarray, points_model: np.ndarray) -> float:
    """Mean distance from each truly posed model point to the closest estimated one (symmetric objects)."""
    return float(cKDTree(apply(T_est, points_model)).query(apply(T_gt, points_model), workers=-1)[0].mean())


def pose_error(T_est: np.ndarray, T_gt: np.ndarray, points_model: np.ndarray, symmetric: bool) -> tuple[float, str]:
    """ADD-S for symmetric objects, ADD otherwise; returns the error (m) and the metric's name."""
    if symmetric:
        return adds_error(T_est, T_gt, points_model), "adds"
    return add_error(T_est, T_gt, points_model), "add"

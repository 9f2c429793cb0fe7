"""Pose errors: ADD and ADD-S (Hinterstoisser et al., ACCV 2012) and BOP's MSSD and MSPD; metres, pixels."""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from pointvotenet.cloud import project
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


def mssd_error(T_est: np.ndarray, T_gt: np.ndarray, points_model: np.ndarray, symmetries: np.ndarray) -> float:
    """Maximum symmetry-aware surface distance (BOP 2019, Hodan et al.), metres.

    Args:
        points_model: ``(N, 3)`` model points (vertices or a surface sample), metres.
        symmetries: ``(S, 4, 4)`` model-frame symmetry transforms, identity included.
    """
    est = apply(T_est, points_model)
    return float(min(np.linalg.norm(est - apply(T_gt @ S, points_model), axis=1).max() for S in symmetries))


def mspd_error(T_est: np.ndarray, T_gt: np.ndarray, points_model: np.ndarray, symmetries: np.ndarray, K: np.ndarray) -> float:
    """Maximum symmetry-aware projection distance (BOP 2019), pixels, for intrinsics ``K (3, 3)``."""
    est = project(apply(T_est, points_model), K)
    return float(min(np.linalg.norm(est - project(apply(T_gt @ S, points_model), K), axis=1).max() for S in symmetries))

"""Pose errors: ADD and ADD-S (Hinterstoisser et al., ACCV 2012), BOP's MSSD, MSPD and VSD; metres, pixels."""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from pointvotenet.geometry.transforms import apply
from pointvotenet.io.cloud import project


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


def distance_image(depth_m: np.ndarray, K: np.ndarray) -> np.ndarray:
    """``(H, W)`` distance from the camera centre to each pixel's point (depth is along z)."""
    height, width = depth_m.shape
    x = (np.arange(width) - K[0, 2]) / K[0, 0]
    y = (np.arange(height) - K[1, 2]) / K[1, 1]
    return depth_m * np.sqrt(x[None, :] ** 2 + y[:, None] ** 2 + 1.0)


def vsd_errors(depth_test: np.ndarray, depth_est: np.ndarray, depth_gt: np.ndarray, K: np.ndarray,
               delta: float, taus: np.ndarray, diameter: float) -> np.ndarray:
    """Visible surface discrepancy (Hodan et al., ECCVW 2016; BOP 2019 form), one per tau.

    Args:
        depth_test: the frame's depth image, metres, 0 where the sensor gave none.
        depth_est, depth_gt: the model alone rendered in the estimated and the true pose.
        delta: visibility tolerance, metres (BOP: 15 mm).
        taus: misalignment tolerances as fractions of the diameter.

    A model pixel is visible where it is not behind the observed surface by more than ``delta``
    or where the sensor gave no depth (BOP 2019); the estimate's visible pixels also include
    its pixels where the true pose is visible. The error for each tau is the share of the
    union of both visible masks that lies outside their intersection or whose distances
    differ by ``tau x diameter`` or more (the step cost); 1 when the union is empty.
    """
    d_test, d_est, d_gt = (distance_image(d, K) for d in (depth_test, depth_est, depth_gt))
    return vsd_from_distances(d_test, d_est, d_gt, delta, taus, diameter)


def vsd_from_distances(d_test: np.ndarray, d_est: np.ndarray, d_gt: np.ndarray, delta: float, taus: np.ndarray,
                       diameter: float) -> np.ndarray:
    """:func:`vsd_errors` on distance images (:func:`distance_image`), for callers that score
    many poses against one frame and convert each image once."""
    unobserved = d_test == 0
    visible_gt = (d_gt > 0) & ((d_gt - d_test <= delta) | unobserved)
    visible_est = (d_est > 0) & ((d_est - d_test <= delta) | unobserved)
    visible_est |= visible_gt & (d_est > 0)
    inter = visible_gt & visible_est
    union = int((visible_gt | visible_est).sum())
    taus = np.asarray(taus, dtype=np.float64)
    if union == 0:
        return np.ones(len(taus))
    misaligned = np.abs(d_gt[inter] - d_est[inter]) / diameter
    outside = union - int(inter.sum())
    return ((misaligned[None, :] >= taus[:, None]).sum(axis=1) + outside) / union

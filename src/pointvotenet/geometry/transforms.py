"""Rigid transforms as 4x4 homogeneous matrices, named by frames.

``T_a_b`` maps points from frame b to frame a: ``points_a = apply(T_a_b, points_b)``, and
transforms compose right to left: ``T_a_c = compose(T_a_b, T_b_c)``. Rotations are stored as
3x3 matrices (BOP's ``cam_R_m2c`` is one, row-major). Units are metres and radians.
"""
from __future__ import annotations

import numpy as np

from pointvotenet.errors import InputError


def make_transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Build ``(4, 4) float64`` from a rotation ``(3, 3)`` and a translation ``(3,)``."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    if R.shape != (3, 3) or t.shape != (3,):
        raise InputError(f"expected R (3, 3) and t (3,), got {R.shape} and {t.shape}")
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def compose(*transforms: np.ndarray) -> np.ndarray:
    """``compose(T_a_b, T_b_c, ...) = T_a_b @ T_b_c @ ...`` for ``(..., 4, 4)`` arrays."""
    if not transforms:
        return np.eye(4)
    out = np.asarray(transforms[0], dtype=np.float64)
    for T in transforms[1:]:
        out = out @ np.asarray(T, dtype=np.float64)
    return out


def invert(T_a_b: np.ndarray) -> np.ndarray:
    """Return ``T_b_a`` for a rigid ``(..., 4, 4)`` transform, using R^T rather than a general inverse."""
    T_a_b = np.asarray(T_a_b, dtype=np.float64)
    R = T_a_b[..., :3, :3]
    t = T_a_b[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    out = np.zeros_like(T_a_b)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def apply(T_a_b: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """Map points ``(N, 3)`` in frame b to frame a; returns ``(N, 3) float64``."""
    points_b = np.asarray(points_b, dtype=np.float64)
    if points_b.ndim != 2 or points_b.shape[1] != 3:
        raise InputError(f"expected points of shape (N, 3), got {points_b.shape}")
    T_a_b = np.asarray(T_a_b, dtype=np.float64)
    return points_b @ T_a_b[:3, :3].T + T_a_b[:3, 3]


def apply_each(T_a_b: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """Map points ``(N, 3)`` by each of ``C`` transforms ``(C, 4, 4)`` at once (one matrix
    product); returns ``(N, C, 3) float64``, ``[:, c]`` equal to ``apply(T_a_b[c], points_b)``
    up to rounding."""
    T_a_b = np.asarray(T_a_b, dtype=np.float64).reshape(-1, 4, 4)
    return rotate_each(T_a_b, points_b) + T_a_b[:, :3, 3]


def rotate_each(T_a_b: np.ndarray, vectors_b: np.ndarray) -> np.ndarray:
    """Rotate direction vectors ``(N, 3)`` by each of ``C`` transforms ``(C, 4, 4)`` at once (one
    matrix product, no translation); returns ``(N, C, 3) float64``, ``[:, c]`` equal to
    ``rotate(T_a_b[c], vectors_b)`` up to rounding."""
    T_a_b = np.asarray(T_a_b, dtype=np.float64).reshape(-1, 4, 4)
    vectors_b = np.asarray(vectors_b, dtype=np.float64)
    R = T_a_b[:, :3, :3].transpose(2, 0, 1).reshape(3, -1)  # [j, 3c + i] = R_c[i, j]
    return (vectors_b @ R).reshape(len(vectors_b), len(T_a_b), 3)


def rotate(T_a_b: np.ndarray, vectors_b: np.ndarray) -> np.ndarray:
    """Rotate direction vectors ``(N, 3)`` (normals) from frame b to frame a; no translation."""
    vectors_b = np.asarray(vectors_b, dtype=np.float64)
    return vectors_b @ np.asarray(T_a_b, dtype=np.float64)[:3, :3].T


def kabsch(points_src: np.ndarray, points_dst: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Least-squares rigid transform ``T_dst_src`` with ``dst ~ R @ src + t`` (Kabsch/Umeyama).

    No scale and never a reflection: the determinant of R is +1 (Umeyama 1991, eq. 39-40).

    Args:
        points_src: ``(N, 3)`` points in the source frame, N >= 3.
        points_dst: ``(N, 3)`` corresponding points in the destination frame.
        weights: optional ``(N,)`` non-negative weights.

    Returns:
        ``(4, 4) float64`` transform ``T_dst_src``.
    """
    src = np.asarray(points_src, dtype=np.float64)
    dst = np.asarray(points_dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
        raise InputError(f"expected two (N, 3) arrays with N >= 3, got {src.shape} and {dst.shape}")
    w = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != (len(src),) or np.any(w < 0) or w.sum() <= 0:
        raise InputError("weights must be (N,), non-negative, with a positive sum")
    w = w / w.sum()
    mu_src = w @ src
    mu_dst = w @ dst
    H = (src - mu_src).T @ ((dst - mu_dst) * w[:, None])
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0])
    R = Vt.T @ D @ U.T
    return make_transform(R, mu_dst - R @ mu_src)


def rotation_angle(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Geodesic angle in radians between rotations ``(..., 3, 3)``; broadcasts."""
    R_a = np.asarray(R_a, dtype=np.float64)
    R_b = np.asarray(R_b, dtype=np.float64)
    trace = np.einsum("...ij,...ij->...", R_a, R_b)  # trace(R_a^T R_b)
    return np.arccos(np.clip((trace - 1.0) / 2.0, -1.0, 1.0))


def axis_angle_to_matrix(axis: np.ndarray, angle: float | np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` about a unit ``axis (3,)`` by ``angle`` radians (Rodrigues)."""
    axis = np.asarray(axis, dtype=np.float64)
    norm = np.linalg.norm(axis)
    if norm == 0:
        raise InputError("rotation axis must be non-zero")
    k = axis / norm
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    angle = np.asarray(angle, dtype=np.float64)[..., None, None]
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * (K @ K)


def random_rotation(rng: np.random.Generator, size: int | None = None) -> np.ndarray:
    """Uniformly distributed rotations (Haar measure) via normalised Gaussian quaternions."""
    q = rng.standard_normal((1 if size is None else size, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    R = np.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    ).reshape(-1, 3, 3)
    return R[0] if size is None else R


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)) -> np.ndarray:
    """``T_world_cam`` of an OpenCV camera (x right, y down, z forward) at ``eye`` looking at ``target``."""
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    up = np.asarray(up, dtype=np.float64)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_transform(np.stack([x, y, z], axis=1), eye)

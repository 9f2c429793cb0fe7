"""Voxel-grid downsampling: one centroid per occupied voxel (PCL's VoxelGrid, Rusu & Cousins 2011)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pointvotenet.errors import InputError


@dataclass
class VoxelGrid:
    """The result of :func:`voxel_downsample`.

    Attributes:
        points: ``(M, 3) float64`` centroid of the points in each occupied voxel, same frame
            and unit as the input.
        attributes: ``(M, D) float64`` mean of each per-point attribute, or None.
        inverse: ``(N,) int64`` index into ``points`` of the voxel each input point fell in.
        counts: ``(M,) int64`` number of input points per voxel.
    """

    points: np.ndarray
    attributes: np.ndarray | None
    inverse: np.ndarray
    counts: np.ndarray


def voxel_downsample(points: np.ndarray, voxel_size: float, attributes: np.ndarray | None = None) -> VoxelGrid:
    """Downsample points to the centroid of each occupied cube of side ``voxel_size``.

    Args:
        points: ``(N, 3)`` float points, any frame, metres.
        voxel_size: cube side in the same unit as ``points`` (> 0).
        attributes: optional ``(N, D)`` per-point values (colours, normals) averaged per voxel.
            Averaged normals are not re-normalised.

    Returns:
        A :class:`VoxelGrid`; voxels are ordered by their integer grid coordinate.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"expected points of shape (N, 3), got {points.shape}")
    if not voxel_size > 0:
        raise InputError(f"voxel_size must be positive, got {voxel_size}")
    if len(points) == 0:
        empty = np.zeros((0, 3))
        attrs = None if attributes is None else np.zeros((0, np.asarray(attributes).shape[1]))
        return VoxelGrid(empty, attrs, np.zeros(0, np.int64), np.zeros(0, np.int64))
    if not np.all(np.isfinite(points)):
        raise InputError("points contain NaN or inf; drop invalid points first")
    cells = np.floor((points - _per_column(np.min, points)) / voxel_size).astype(np.int64)
    dims = _per_column(np.max, cells) + 1
    if np.prod(dims.astype(np.float64)) < 2**62:
        import torch

        keys = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
        # torch's sorted unique: np.unique's arrays, twice as fast (14 against 6.5 ms a frame).
        _, inverse, counts = (a.numpy() for a in torch.unique(torch.from_numpy(keys), sorted=True, return_inverse=True,
                                                              return_counts=True))
    else:
        _, inverse, counts = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    m = len(counts)
    centroids = np.stack([np.bincount(inverse, points[:, d], m) for d in range(3)], axis=1) / counts[:, None]
    mean_attrs = None
    if attributes is not None:
        attributes = np.asarray(attributes, dtype=np.float64)
        if attributes.ndim != 2 or len(attributes) != len(points):
            raise InputError(f"attributes must be (N, D) with N={len(points)}, got {attributes.shape}")
        mean_attrs = np.stack(
            [np.bincount(inverse, attributes[:, d], m) for d in range(attributes.shape[1])], axis=1
        ).reshape(m, attributes.shape[1]) / counts[:, None]
    return VoxelGrid(centroids, mean_attrs, inverse.astype(np.int64), counts.astype(np.int64))


def _per_column(reduce, values: np.ndarray) -> np.ndarray:
    """``reduce`` (``np.min``, ``np.max``) of each column of ``(N, 3)`` values: the same values
    as ``reduce(values, axis=0)``, which NumPy computes twenty times slower on narrow arrays
    (10 against 0.5 ms for a frame's 270,000 points)."""
    return np.array([reduce(values[:, k]) for k in range(values.shape[1])], dtype=values.dtype)

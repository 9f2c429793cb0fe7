"""Object symmetries as sets of model-frame transforms, from BOP ``models_info.json``.

A symmetry transform ``S`` (model frame to model frame) leaves the object's appearance
unchanged: the poses ``T_cam_model`` and ``T_cam_model @ S`` look the same. Continuous
symmetries (a cylinder's axis) are discretised at a fixed angular step.
"""
from __future__ import annotations

import numpy as np

from pointvotenet.geometry.transforms import axis_angle_to_matrix, make_transform


def symmetry_transforms(
    discrete: list[np.ndarray] | None,
    continuous: list[tuple[np.ndarray, np.ndarray]] | None,
    continuous_step_deg: float = 5.0,
) -> np.ndarray:
    """All symmetry transforms of an object, the identity first.

    Args:
        discrete: ``(4, 4)`` model-frame transforms (translations in metres), identity excluded.
        continuous: ``(axis (3,), offset (3,) metres)`` pairs: rotation about the line through
            ``offset`` along ``axis``. BOP allows at most one.
        continuous_step_deg: angular step of the discretisation, degrees.

    Returns:
        ``(S, 4, 4) float64``: every product of one continuous step and one discrete symmetry
        (identity included), so that ``S = (1 + len(discrete)) * steps``.
    """
    base = [np.eye(4)] + [np.asarray(T, dtype=np.float64) for T in (discrete or [])]
    cont = [np.eye(4)]
    for axis, offset in continuous or []:
        steps = max(1, int(round(360.0 / continuous_step_deg)))
        angles = 2.0 * np.pi * np.arange(1, steps) / steps
        offset = np.asarray(offset, dtype=np.float64)
        for R in axis_angle_to_matrix(axis, angles):
            cont.append(make_transform(R, offset - R @ offset))
    out = [C @ D for C in cont for D in base]
    return np.stack(out)

"""Millimetre/metre resolution for meshes and clouds read from files.

Inside the package everything is metres. A file declares its unit (``"m"`` or ``"mm"``) or
the unit is guessed from the extent (``"auto"``), with a warning when it is taken as mm.
"""
from __future__ import annotations

import warnings
from pathlib import Path

from pointvotenet.errors import UnitsError

UNITS = ("auto", "m", "mm")


class UnitsWarning(UserWarning):
    """A unit was guessed from the data's extent."""


def scale_to_metres(extent: float, units: str, path: str | Path, max_plausible_m: float, min_plausible_m: float) -> float:
    """The factor that converts the data to metres (1 or 0.001).

    Args:
        extent: the data's size in file units (a mesh's bounding-box diagonal, a cloud's
            largest distance from the origin).
        units: ``"m"``, ``"mm"`` or ``"auto"``.
        path: the file, for messages.
        max_plausible_m: larger than this in metres means the file is in millimetres.
        min_plausible_m: smaller than this in metres means the file is not in millimetres.
    """
    if units not in UNITS:
        raise UnitsError(f"units must be one of {UNITS}, got {units!r}", path)
    looks_mm = extent > max_plausible_m
    if units == "m" and looks_mm:
        raise UnitsError(
            f"declared metres, but the extent is {extent:.4g} m (over {max_plausible_m} m): "
            "looks like millimetres; use units 'mm'",
            path,
        )
    if units == "mm" and extent * 1e-3 < min_plausible_m:
        raise UnitsError(
            f"declared millimetres, but the extent is {extent * 1e-3:.4g} m (under {min_plausible_m} m): "
            "looks like metres; use units 'm'",
            path,
        )
    if units == "auto" and looks_mm:
        warnings.warn(f"{path}: extent {extent:.4g} looks like millimetres; converting to metres", UnitsWarning, 2)
        return 1e-3
    return 1e-3 if units == "mm" else 1.0

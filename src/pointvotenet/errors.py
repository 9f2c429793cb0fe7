"""Typed errors raised at the public boundary.

Every error names the file (or input) at fault and what was expected, in one line, so that
the CLI can print it without a traceback. Catch :class:`PointVoteNetError` to handle them all.
"""
from __future__ import annotations

from pathlib import Path


class PointVoteNetError(Exception):
    """Base class of every error this package raises for bad input."""

    def __init__(self, message: str, path: str | Path | None = None):
        self.path = Path(path) if path is not None else None
        super().__init__(f"{path}: {message}" if path is not None else message)


class DatasetError(PointVoteNetError):
    """A BOP dataset folder, file or JSON entry is missing or malformed."""


class ImageError(PointVoteNetError):
    """An image cannot be read, or its size or content is not what was expected."""


class MeshError(PointVoteNetError):
    """A mesh or point-cloud file cannot be read or lacks what is needed (faces, points)."""


class UnitsError(PointVoteNetError):
    """Data given in metres looks like millimetres, or the reverse."""


class InputError(PointVoteNetError):
    """An array or argument has the wrong shape, dtype, or holds no valid value."""


class ConfigError(PointVoteNetError):
    """A configuration file or preset is unknown or malformed."""

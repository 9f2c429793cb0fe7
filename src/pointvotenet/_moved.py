"""The module paths of version 0.x before the subpackages, kept as deprecated aliases.

``import pointvotenet.detector`` still works: it warns (DeprecationWarning) and gives the
module at its new path, ``pointvotenet.detection.detector``, the same module object. The
package root's names (``from pointvotenet import Detector, BopDataset, ...``) never moved.
"""
from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys
import warnings

_PACKAGES = {
    "geometry": ("transforms", "symmetry", "voxel", "neighbourhoods", "plane", "features", "visibility"),
    "io": ("units", "mesh", "cloud", "images", "bop", "scan", "results"),
    "model": ("keypoints", "network", "checkpoint"),
    "detection": ("scene", "proposal", "voting", "icp", "verification", "depth_check", "acceptance", "detector",
                  "model_set", "frame_workers"),
    "evaluation": ("metrics", "bop_recall", "benchmark", "baselines", "viz"),
    "training": ("dataset_builder", "training_data", "train", "calibration"),
}
MOVED = {f"pointvotenet.{old}": f"pointvotenet.{package}.{old}" for package, olds in _PACKAGES.items() for old in olds}


class _MovedFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    def find_spec(self, name, path, target=None):
        return importlib.machinery.ModuleSpec(name, self) if name in MOVED else None

    def create_module(self, spec):
        return None

    def exec_module(self, module) -> None:
        new = MOVED[module.__name__]
        warnings.warn(f"{module.__name__} moved to {new}; import it from there", DeprecationWarning, stacklevel=2)
        sys.modules[module.__name__] = importlib.import_module(new)  # what the import statement then gives


def install() -> None:
    """Put the aliases on ``sys.meta_path`` (once)."""
    if not any(isinstance(f, _MovedFinder) for f in sys.meta_path):
        sys.meta_path.append(_MovedFinder())

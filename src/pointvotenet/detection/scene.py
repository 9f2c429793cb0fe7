"""Stage 1's output: one frame's scene, prepared once and shared by every object of a model set.

The thinned cloud with normals and curvature (:func:`~pointvotenet.geometry.features.prepare_scene`,
with its radius index) and the network's per-point features; built when first asked for and
then kept, small_gicp's k-d tree (ICP's and the verification's nearest points) and the support
plane for verification.
None of it depends on the object.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pointvotenet.detection.icp import SceneIcp
from pointvotenet.geometry.features import SceneCloud
from pointvotenet.geometry.plane import Plane, dominant_plane

# The support plane is fitted to this many scene points (speed only: about the same plane).
PLANE_FIT_POINTS = 5000


@dataclass
class SceneFeatures:
    """Detectors with the same ``scene_key`` share one (:attr:`Detector.scene_key`)."""

    scene: SceneCloud
    features: np.ndarray
    _icp: SceneIcp | None = field(default=None, repr=False)
    _planes: dict = field(default_factory=dict, repr=False)

    def icp(self) -> SceneIcp:
        """The scene side of ICP (its k-d tree, also the verification's), built once."""
        if self._icp is None:
            self._icp = SceneIcp(self.scene.points)
        return self._icp

    def support_plane(self, distance_m: float, min_fraction: float, seed: int) -> Plane | None:
        """The dominant plane (:func:`~pointvotenet.geometry.plane.dominant_plane`), once per setting."""
        key = (distance_m, min_fraction, seed)
        if key not in self._planes:
            self._planes[key] = dominant_plane(self.scene.points, distance_m, min_fraction, seed=seed,
                                               max_points=PLANE_FIT_POINTS)
        return self._planes[key]

"""The classical peers a user would otherwise pick, tuned as well as they can be.

* ``ppf``: OpenCV's surface matching (Drost et al., CVPR 2010; ``cv2.ppf_match_3d``, from the
  ``opencv-contrib-python`` package), refined by its own ICP.
* ``fpfh``: Open3D's FPFH features (Rusu et al., ICRA 2009) matched by RANSAC
  (``registration_ransac_based_on_feature_matching``), refined by point-to-plane ICP.

Both see the full frame, thinned to a voxel of a fraction of the object's diameter, with
normals towards the camera and (by default) the dominant plane removed. Out of the box both
are almost always wrong in clutter, for reasons set right here: OpenCV applies the scene
sampling step to the *scene's* bounding box, so it is converted to give scene cells of the
model's step; its training cost explodes with dense models, so the model is pre-sampled at
the step; RANSAC's fitness does not separate right from wrong poses in clutter. So both
peers keep several hypotheses and pick by the same occlusion-aware geometric check that
PointVoteNet's verification uses (the RMS distance of the visible model points to the
scene, :func:`pointvotenet.detection.verification.verify_each` without colour and KDE terms).
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from pointvotenet.detection.verification import verify_each
from pointvotenet.errors import InputError
from pointvotenet.geometry.features import estimate_normals
from pointvotenet.geometry.plane import dominant_plane
from pointvotenet.geometry.visibility import DepthBuffer
from pointvotenet.geometry.voxel import voxel_downsample
from pointvotenet.io.bop import Frame
from pointvotenet.io.cloud import PointCloud
from pointvotenet.io.mesh import Mesh, sample_surface

PEERS = ("ppf", "fpfh")


@dataclass
class PpfSettings:
    """OpenCV surface matching.

    Attributes:
        step_diameter_factor: model and scene sampling step, and the PPF distance step, as a
            fraction of the object diameter (OpenCV's default 0.05).
        scene_reference_fraction: fraction of the thinned scene used as reference points
            (``relativeSceneSampleStep``; OpenCV's example uses 1/5).
        hypotheses: poses kept from the pose clustering, each refined and verified.
        icp_iterations: iterations of OpenCV's ICP per hypothesis.
        remove_plane: drop the dominant plane (the table) from the scene first.
    """

    step_diameter_factor: float = 0.04
    scene_reference_fraction: float = 0.2
    hypotheses: int = 10
    icp_iterations: int = 30
    remove_plane: bool = True


@dataclass
class FpfhSettings:
    """Open3D FPFH + RANSAC + ICP (radii as in Open3D's global registration example).

    Attributes:
        voxel_diameter_factor: voxel of model and scene as a fraction of the diameter.
        normal_factor, feature_factor: normal and FPFH radii in voxels (2 and 5).
        distance_factor: RANSAC inlier distance in voxels (1.5).
        restarts: RANSAC runs (seeds ``seed``, ``seed + 1``, ...), each verified; best kept.
        max_iterations, confidence: RANSAC stopping criteria.
        remove_plane: drop the dominant plane first.
        seed: Open3D's random seed for the first run (RANSAC results depend on it).
    """

    voxel_diameter_factor: float = 0.04
    normal_factor: float = 2.0
    feature_factor: float = 5.0
    distance_factor: float = 1.5
    restarts: int = 3
    max_iterations: int = 100_000
    confidence: float = 0.999
    remove_plane: bool = True
    seed: int = 0


@dataclass
class Hypothesis:
    """One pose of a peer. ``score`` is 1 / l_geometric (higher is better); ``l_geometric`` in metres."""

    T_cam_model: np.ndarray
    score: float
    l_geometric: float


class _Peer(ABC):
    """What both peers share: the model sample, scene thinning, and the verification."""

    def __init__(self, mesh: Mesh, diameter_m: float, step_m: float, seed: int):
        self.diameter_m = diameter_m
        self.step_m = step_m
        rng = np.random.default_rng(seed)
        points, normals, _ = sample_surface(mesh, 20000, rng)
        grid = voxel_downsample(points, step_m, normals)
        # A voxel whose faces' normals cancel (a thin part) has no normal to give: it is left out.
        length = np.linalg.norm(grid.attributes, axis=1)
        keep = length > 1e-6
        self.model_points, self.model_normals = grid.points[keep], grid.attributes[keep] / length[keep, None]
        pick = rng.choice(len(points), 1000, replace=False)
        self._verify_points, self._verify_normals = points[pick], normals[pick]

    def _scene(self, cloud: PointCloud, remove_plane: bool) -> tuple[np.ndarray, np.ndarray]:
        """The scene thinned to the step, with normals towards the camera (plane removed if asked)."""
        if len(cloud) == 0:
            raise InputError("the scene cloud is empty")
        points = voxel_downsample(cloud.points, self.step_m).points
        if remove_plane and len(points) > 100:
            plane = dominant_plane(points, self.step_m)
            points = np.delete(points, plane.inliers, axis=0)
        normals = estimate_normals(points, 2.0 * self.step_m).normals
        return points, normals

    def _verified(self, poses: list[np.ndarray], cloud: PointCloud, K: np.ndarray, depth_m: np.ndarray | None) -> list[Hypothesis]:
        """Poses ranked by the occlusion-aware geometric loss, best first."""
        if depth_m is not None:
            buffer = DepthBuffer.from_depth(K, depth_m)
        else:
            buffer = DepthBuffer.from_points(cloud.points, K, int(2 * K[0, 2]), int(2 * K[1, 2]))
        if not poses:
            return []
        checks = verify_each(np.array(poses), self._verify_points, self._verify_normals, None, cKDTree(cloud.points), None,
                             np.ones(len(poses)), buffer)
        out = [Hypothesis(T, 1.0 / max(check.l_geometric, 1e-12), check.l_geometric)
               for T, check in zip(poses, checks) if np.isfinite(check.l_geometric)]
        return sorted(out, key=lambda h: h.l_geometric)

    @abstractmethod
    def estimate(self, cloud: PointCloud, K: np.ndarray, depth_m: np.ndarray | None = None) -> list[Hypothesis]:
        """Hypotheses for a camera-frame cloud (metres) seen with intrinsics ``K``, best first."""

    def estimate_frame(self, frame: Frame) -> list[Hypothesis]:
        """Hypotheses for one BOP frame, best first."""
        depth = frame.depth_m()
        return self.estimate(frame.cloud(False, depth), frame.camera.K, depth)


class PpfPeer(_Peer):
    """OpenCV ``PPF3DDetector`` trained on the model, its ICP, then verification."""

    def __init__(self, mesh: Mesh, diameter_m: float, settings: PpfSettings | None = None, seed: int = 0):
        self.settings = settings or PpfSettings()
        super().__init__(mesh, diameter_m, self.settings.step_diameter_factor * diameter_m, seed)
        cv2 = _opencv_surface_matching()
        model = np.hstack([self.model_points, self.model_normals]).astype(np.float32)
        factor = self.settings.step_diameter_factor
        self._detector = cv2.ppf_match_3d.PPF3DDetector(factor, factor)
        self._detector.trainModel(model)
        self._model = model
        self._icp = cv2.ppf_match_3d_ICP(self.settings.icp_iterations)

    def estimate(self, cloud: PointCloud, K: np.ndarray, depth_m: np.ndarray | None = None) -> list[Hypothesis]:
        s = self.settings
        points, normals = self._scene(cloud, s.remove_plane)
        if len(points) < 10:
            return []
        scene = np.hstack([points, normals]).astype(np.float32)
        # OpenCV quantises the scene with cells of (relative distance x the scene's extent per
        # axis): choose it so that the largest axis gets cells of the model's step.
        relative = self.step_m / max(float(np.ptp(points, axis=0).max()), self.step_m)
        results = self._detector.match(scene, s.scene_reference_fraction, relative)
        results = sorted(results, key=lambda r: -r.numVotes)[: s.hypotheses]
        if not results:
            return []
        _, results = self._icp.registerModelToScene(self._model, scene, results)
        return self._verified([np.asarray(r.pose, dtype=np.float64) for r in results], cloud, K, depth_m)


class FpfhPeer(_Peer):
    """Open3D FPFH features, RANSAC over mutual feature matches, point-to-plane ICP, verification."""

    def __init__(self, mesh: Mesh, diameter_m: float, settings: FpfhSettings | None = None, seed: int = 0):
        self.settings = settings or FpfhSettings()
        super().__init__(mesh, diameter_m, self.settings.voxel_diameter_factor * diameter_m, seed)
        self._model, self._model_fpfh = self._features(self.model_points, self.model_normals)

    def _features(self, points: np.ndarray, normals: np.ndarray):
        import open3d as o3d

        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        pcd.normals = o3d.utility.Vector3dVector(normals)
        radius = self.settings.feature_factor * self.step_m
        fpfh = o3d.pipelines.registration.compute_fpfh_feature(pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=100))
        return pcd, fpfh

    def estimate(self, cloud: PointCloud, K: np.ndarray, depth_m: np.ndarray | None = None) -> list[Hypothesis]:
        import open3d as o3d

        reg = o3d.pipelines.registration
        s = self.settings
        points, normals = self._scene(cloud, s.remove_plane)
        if len(points) < 10:
            return []
        scene, scene_fpfh = self._features(points, normals)
        distance = s.distance_factor * self.step_m
        poses = []
        for k in range(s.restarts):
            o3d.utility.random.seed(s.seed + k)
            # Open3D warns when the mutual filter leaves too few matches (it then uses all).
            with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
                result = reg.registration_ransac_based_on_feature_matching(
                    self._model, scene, self._model_fpfh, scene_fpfh, True, distance,
                    reg.TransformationEstimationPointToPoint(False), 3,
                    [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(distance)],
                    reg.RANSACConvergenceCriteria(s.max_iterations, s.confidence))
            T = np.asarray(result.transformation, dtype=np.float64)
            poses.append(_point_to_plane_icp(self.model_points, points, normals, T, (2 * distance, distance), 30))
        return self._verified(poses, cloud, K, depth_m)


def _point_to_plane_icp(model_points: np.ndarray, scene_points: np.ndarray, scene_normals: np.ndarray,
                        T_cam_model: np.ndarray, distances_m: tuple[float, ...], iterations: int) -> np.ndarray:
    """Open3D's point-to-plane ICP, one run per correspondence distance (the refinement that
    goes with FPFH + RANSAC in Open3D's own pipeline)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(model_points, dtype=np.float64)))
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(scene_points, dtype=np.float64)))
    target.normals = o3d.utility.Vector3dVector(np.asarray(scene_normals, dtype=np.float64))
    T = np.asarray(T_cam_model, dtype=np.float64).copy()
    for distance in distances_m:
        result = reg.registration_icp(source, target, distance, T, reg.TransformationEstimationPointToPlane(),
                                      reg.ICPConvergenceCriteria(max_iteration=iterations))
        if result.fitness > 0:
            T = np.asarray(result.transformation).copy()
    return T


def make_peer(name: str, mesh: Mesh, diameter_m: float, seed: int = 0) -> _Peer:
    """A peer by name (``ppf`` or ``fpfh``) with its tuned default settings."""
    if name == "ppf":
        return PpfPeer(mesh, diameter_m, seed=seed)
    if name == "fpfh":
        return FpfhPeer(mesh, diameter_m, FpfhSettings(seed=seed), seed=seed)
    raise InputError(f"unknown peer {name!r}; expected one of {', '.join(PEERS)}")


def _opencv_surface_matching():
    try:
        import cv2
    except ImportError:
        cv2 = None
    if cv2 is None or not hasattr(cv2, "ppf_match_3d"):
        raise InputError("the ppf peer needs OpenCV's contrib modules: pip install 'pointvotenet[baselines]' "
                         "(opencv-contrib-python)")
    return cv2

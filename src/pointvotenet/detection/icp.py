"""Coarse-to-fine point-to-point ICP (Besl & McKay 1992): one ICP run per correspondence
distance, shrinking, by small_gicp, with one k-d tree of the scene reused by every pose of it.
Each alignment runs on every core the process may use."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pointvotenet.config import IcpConfig
from pointvotenet.geometry.visibility import visible_model_points
from pointvotenet.threads import cpu_threads

# small_gicp stops when an iteration moves the pose less than this, in radians and metres: a
# thousandth of a degree and a micrometre, so that the iteration cap decides, as in Open3D's ICP.
CONVERGED_RAD = np.deg2rad(1e-3)
CONVERGED_M = 1e-6


@dataclass
class IcpResult:
    """Attributes: ``T_cam_model`` refined pose, ``fitness`` (inlier fraction of the model points
    aligned at the last distance)."""

    T_cam_model: np.ndarray
    fitness: float


class SceneIcp:
    """The scene side of ICP, built once per scene: its points in small_gicp's form and a k-d
    tree over them (``(S, 3)`` camera frame, metres), built on every core the process may use
    (:func:`~pointvotenet.threads.cpu_threads`); the verification asks it for nearest scene
    points too (:meth:`query`).

    Each alignment's correspondences and sums run on ``threads`` threads (default: as many):
    on two cores 30-45 % less time for the few hundred model points of a pose (docs/results.md,
    session 38). small_gicp's parallel sums add in an order that varies from run to run, so
    with more than one thread a pose can differ from one run to the next by about 1e-15 m;
    ``OMP_NUM_THREADS=1`` (or ``threads=1``) makes them the same to the bit.
    """

    def __init__(self, scene_points: np.ndarray, threads: int | None = None) -> None:
        import small_gicp

        self._small_gicp = small_gicp
        self.threads = threads or cpu_threads()
        self.size = len(scene_points)
        self.target = small_gicp.PointCloud(np.ascontiguousarray(scene_points, dtype=np.float64))
        self.tree = small_gicp.KdTree(self.target, num_threads=cpu_threads())

    def query(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The nearest scene point of each of ``(N, 3)`` points, as :meth:`scipy.spatial.cKDTree.query`
        gives it: ``(distances (N,), indices (N,))``, on every core the process may use (the
        same exact search, about twice as fast as SciPy's here)."""
        indices, squared = self.tree.batch_nearest_neighbor_search(np.ascontiguousarray(points, dtype=np.float64),
                                                                   cpu_threads())
        return np.sqrt(np.asarray(squared).reshape(-1)), np.asarray(indices, dtype=np.int64).reshape(-1)

    def align(self, model_points: np.ndarray, T_cam_model: np.ndarray, distance: float, iterations: int) -> tuple[np.ndarray, float]:
        """One ICP run of ``(M, 3)`` model points from ``T_cam_model``: the pose and the inlier fraction."""
        source = self._small_gicp.PointCloud(np.ascontiguousarray(model_points, dtype=np.float64))
        result = self._small_gicp.align(self.target, source, self.tree, T_cam_model, registration_type="ICP",
                                        max_correspondence_distance=distance, num_threads=self.threads,
                                        max_iterations=iterations, rotation_epsilon=CONVERGED_RAD,
                                        translation_epsilon=CONVERGED_M)
        return np.asarray(result.T_target_source), result.num_inliers / max(len(model_points), 1)


def refine_icp(
    model_points: np.ndarray,
    scene: SceneIcp,
    T_cam_model: np.ndarray,
    distances_m: tuple[float, ...] = (0.02, 0.01, 0.005),
    iterations: int = 30,
    model_normals: np.ndarray | None = None,
    facing_only: bool = False,
) -> IcpResult:
    """Align model points to the scene, starting at ``T_cam_model``.

    Args:
        model_points: ``(M, 3)`` model frame, metres (a surface sample; visible side or all).
        scene: the scene's :class:`SceneIcp`.
        T_cam_model: initial pose.
        distances_m: the maximum correspondence distances, coarse to fine.
        iterations: ICP iterations per distance.
        facing_only: at each distance, align only the model points that face the camera (at
            the origin) in the pose reached so far (needs ``model_normals``): the visible side
            follows the pose as it turns.
    """
    T = np.asarray(T_cam_model, dtype=np.float64).copy()
    if scene.size < 3:
        return IcpResult(T, 0.0)
    if facing_only and model_normals is None:
        raise ValueError("facing_only needs model normals")
    fitness = 0.0
    for distance in distances_m:
        stage = model_points
        if facing_only:
            facing = visible_model_points(T, model_points, model_normals, None, 0.0)
            if facing.sum() < 3:
                break
            stage = model_points[facing]
        moved, fitness = scene.align(stage, T, distance, iterations)
        if fitness > 0:
            T = moved
    return IcpResult(T, fitness)


class Refiner:
    """Stage 7: coarse-to-fine ICP of the model side facing the camera, chosen again at each
    correspondence distance. Built once per model from the ``icp`` config section, with the
    model points it aligns (and their normals); :meth:`scene` binds it to a scene's k-d tree."""

    def __init__(self, config: IcpConfig, points: np.ndarray, normals: np.ndarray) -> None:
        self.config = config
        self.points, self.normals = points, normals

    def scene(self, scene: SceneIcp) -> "SceneRefiner":
        """The refiner of one scene, given its :class:`SceneIcp` (built once per scene)."""
        return SceneRefiner(self, scene)


class SceneRefiner:
    """:class:`Refiner` bound to one scene: refines any number of its poses."""

    def __init__(self, refiner: Refiner, scene: SceneIcp) -> None:
        self.refiner, self.icp = refiner, scene

    def __call__(self, T_cam_model: np.ndarray) -> IcpResult:
        """Refine a pose against the scene points within reach of it."""
        r, c = self.refiner, self.refiner.config
        return refine_icp(r.points, self.icp, T_cam_model, c.distances_m, c.iterations_per_distance, r.normals,
                          facing_only=True)

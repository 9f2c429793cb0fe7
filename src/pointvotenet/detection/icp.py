"""Coarse-to-fine point-to-point ICP (Besl & McKay 1992): one ICP run per correspondence
distance, shrinking, by small_gicp, with one k-d tree of the scene reused by every pose of it."""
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

    Each alignment runs on one thread: a few hundred model points gain nothing from more, and
    small_gicp's parallel sums are not reproducible from run to run.
    """

    def __init__(self, scene_points: np.ndarray) -> None:
        import small_gicp

        self._small_gicp = small_gicp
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
                                        max_correspondence_distance=distance, num_threads=1,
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
    result = IcpResult(np.asarray(T_cam_model, dtype=np.float64).copy(), 0.0)
    if scene.size < 3:
        return result
    if facing_only and model_normals is None:
        raise ValueError("facing_only needs model normals")
    for distance in distances_m:
        result, going = _icp_stage(model_points, model_normals if facing_only else None, scene, result, distance,
                                   iterations)
        if not going:
            break
    return result


def _icp_stage(model_points: np.ndarray, model_normals: np.ndarray | None, scene: SceneIcp, start: IcpResult,
               distance: float, iterations: int) -> tuple[IcpResult, bool]:
    """One distance of :func:`refine_icp` from ``start``: the result and whether a finer
    distance may follow (not when fewer than 3 model points face the camera; the start is
    then kept as it is). With ``model_normals``, only the points facing the camera align."""
    stage = model_points
    if model_normals is not None:
        facing = visible_model_points(start.T_cam_model, model_points, model_normals, None, 0.0)
        if facing.sum() < 3:
            return start, False
        stage = model_points[facing]
    moved, fitness = scene.align(stage, start.T_cam_model, distance, iterations)
    return IcpResult(moved if fitness > 0 else start.T_cam_model, fitness), True


def same_pose(a: np.ndarray, b: np.ndarray, distance_m: float, angle_deg: float) -> bool:
    """Whether two ``(4, 4)`` poses lie within ``distance_m`` (translation) and ``angle_deg``
    (the geodesic angle of their relative rotation) of each other."""
    if np.linalg.norm(a[:3, 3] - b[:3, 3]) > distance_m:
        return False
    cos = (np.trace(a[:3, :3].T @ b[:3, :3]) - 1.0) / 2.0
    return bool(cos >= np.cos(np.deg2rad(angle_deg)))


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

    def each(self, starts: list[np.ndarray]) -> list[IcpResult]:
        """Refine every pose of ``starts``, as :meth:`__call__` refines one. With
        ``icp.merge_distance_m`` (0: never), a pose that reaches, at any distance but the last,
        a pose within that distance and ``icp.merge_angle_deg`` of one ahead of it in
        ``starts`` goes on as that one: the finer distances run once for both, and both
        get its result."""
        r, c = self.refiner, self.refiner.config
        results = [IcpResult(np.asarray(T, dtype=np.float64).copy(), 0.0) for T in starts]
        if self.icp.size < 3:
            return results
        live, follows = list(range(len(results))), {}
        for stage, distance in enumerate(c.distances_m):
            going = []
            for i in live:
                results[i], more = _icp_stage(r.points, r.normals, self.icp, results[i], distance,
                                              c.iterations_per_distance)
                if more:
                    going.append(i)
            live = going
            if c.merge_distance_m > 0 and stage < len(c.distances_m) - 1:
                kept: list[int] = []
                for i in live:
                    ahead = next((j for j in kept if same_pose(results[i].T_cam_model, results[j].T_cam_model,
                                                               c.merge_distance_m, c.merge_angle_deg)), None)
                    if ahead is None:
                        kept.append(i)
                    else:
                        follows[i] = ahead
                live = kept
        for i in sorted(follows):  # ahead of i, so its own result is already final
            results[i] = IcpResult(results[follows[i]].T_cam_model.copy(), results[follows[i]].fitness)
        return results

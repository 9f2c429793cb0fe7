"""The object representation: surface keypoints, nearest-keypoint labels, symmetry reduction.

Paper 2.1: the model is reduced to keypoints uniformly spread over its surface by a 2.5 cm
voxel grid; each keypoint has an outward normal (the mean of the surface normals in its
voxel), and every surface point is labelled with its nearest keypoint. Symmetric objects are
reduced to the fewest distinct keypoints (paper 2.2): every surface point is first mapped to
its image in one fundamental region of the symmetry group (of its symmetric copies, the one
farthest along a fixed generic direction), and the keypoints are the voxel grid of those
images. Points that a symmetry maps onto one another thus share a label, and the keypoints
all lie in one region, so that every label votes for the same one of the equivalent poses.
For a continuous symmetry the region is a thin wedge: the keypoints collapse onto the
object's profile curve, one per ring around the axis.
"""
from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from pointvotenet.geometry.transforms import apply, rotate
from pointvotenet.geometry.voxel import voxel_downsample
from pointvotenet.io.mesh import Mesh, sample_surface

# A fixed direction in no special position: it picks one member of each symmetry orbit.
_GENERIC = np.array([0.5773, 0.6022, 0.5516]) / np.linalg.norm([0.5773, 0.6022, 0.5516])


@dataclass
class ObjectModel:
    """Everything detection needs to know about one object, in its model frame, metres.

    Attributes:
        obj_id: BOP object id.
        diameter_m: object diameter (for the ADD threshold and unit checks).
        diagonal_m: bounding-box diagonal (the sphere radius is a factor of it).
        keypoints: ``(K, 3)`` representative keypoint per label (label ``k + 1`` is row ``k``).
        keypoint_normals: ``(K, 3)`` unit outward normals of the representatives.
        surface_points: ``(S, 3)`` dense surface samples, ``surface_normals`` ``(S, 3)``,
            ``surface_colors`` ``(S, 3)`` in [0, 1] or None.
        surface_labels: ``(S,) int64`` label of each surface sample, in 1..K (0 is background).
        symmetries: ``(M, 4, 4)`` symmetry transforms, identity first.
    """

    obj_id: int
    diameter_m: float
    diagonal_m: float
    keypoints: np.ndarray
    keypoint_normals: np.ndarray
    surface_points: np.ndarray
    surface_normals: np.ndarray
    surface_colors: np.ndarray | None
    surface_labels: np.ndarray
    symmetries: np.ndarray

    @property
    def num_keypoints(self) -> int:
        return len(self.keypoints)

    @property
    def centroid(self) -> np.ndarray:
        """Centroid of the surface samples (the point translation votes aim at)."""
        return self.surface_points.mean(axis=0)

    def label_points(self, points_model: np.ndarray) -> np.ndarray:
        """Labels 1..K of arbitrary model-frame points ``(N, 3)``: their nearest surface sample's."""
        _, nearest = cKDTree(self.surface_points).query(points_model, workers=-1)
        return self.surface_labels[nearest]

    def to_arrays(self) -> dict[str, np.ndarray]:
        out = {k: v for k, v in self.__dict__.items() if v is not None}
        return {k: np.asarray(v) for k, v in out.items()}

    @staticmethod
    def from_arrays(arrays: dict[str, np.ndarray]) -> "ObjectModel":
        a = dict(arrays)
        scalar = lambda key: np.asarray(a[key]).reshape(-1)[0].item()  # noqa: E731
        return ObjectModel(
            obj_id=int(scalar("obj_id")), diameter_m=float(scalar("diameter_m")), diagonal_m=float(scalar("diagonal_m")),
            keypoints=a["keypoints"], keypoint_normals=a["keypoint_normals"], surface_points=a["surface_points"],
            surface_normals=a["surface_normals"], surface_colors=a.get("surface_colors"),
            surface_labels=a["surface_labels"].astype(np.int64), symmetries=a["symmetries"],
        )


def build_object_model(
    obj_id: int,
    mesh: Mesh,
    diameter_m: float,
    symmetries: np.ndarray,
    keypoint_voxel_m: float = 0.025,
    surface_samples: int = 20000,
    rng: np.random.Generator | None = None,
) -> ObjectModel:
    """Keypoints, labels and symmetry reduction of a mesh.

    Args:
        obj_id: BOP object id.
        mesh: the model in metres, model frame.
        diameter_m: the object's diameter.
        symmetries: ``(M, 4, 4)`` symmetry transforms, identity first (``M = 1``: none).
        keypoint_voxel_m: keypoint spacing (paper: 2.5 cm).
        surface_samples: dense surface samples used for keypoints and labels.
        rng: random generator for the surface sampling.
    """
    rng = rng or np.random.default_rng(0)
    points, normals, colors = sample_surface(mesh, surface_samples, rng)
    canonical, canonical_normals = canonical_images(points, normals, np.asarray(symmetries))
    grid = voxel_downsample(canonical, keypoint_voxel_m, canonical_normals)
    keypoint_normals = _unit_or_nearest(grid.attributes, grid.points, lambda: (canonical, canonical_normals))
    _, nearest = cKDTree(grid.points).query(canonical, workers=-1)
    return ObjectModel(
        obj_id=obj_id, diameter_m=float(diameter_m), diagonal_m=float(mesh.diagonal),
        keypoints=grid.points, keypoint_normals=keypoint_normals, surface_points=points, surface_normals=normals,
        surface_colors=colors, surface_labels=nearest.astype(np.int64) + 1, symmetries=np.asarray(symmetries),
    )


@dataclass
class KeypointNormals:
    """Several normals per keypoint (not in the paper), grouped by keypoint.

    Attributes:
        normals: ``(J, 3)`` unit normals; keypoint ``k``'s are rows ``start[k]:start[k] + count[k]``.
        start, count: ``(K,)`` where each keypoint's normals begin and how many it has (>= 1).
    """

    normals: np.ndarray
    start: np.ndarray
    count: np.ndarray

    def expand(self, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(rows, normals)``: for correspondences with keypoint rows ``keys (M,)``, one entry per
        normal of each; ``rows`` says which correspondence each entry repeats."""
        count = self.count[keys]
        rows = np.repeat(np.arange(len(keys)), count)
        offset = np.arange(len(rows)) - np.repeat(np.cumsum(count) - count, count)
        return rows, self.normals[self.start[keys][rows] + offset]


def keypoint_normal_sets(model: ObjectModel, max_normals: int, min_share: float = 0.15, min_angle_deg: float = 30.0,
                         iterations: int = 10) -> KeypointNormals:
    """Up to ``max_normals`` normals per keypoint: the normals of the faces its voxel holds.

    A 2.5 cm voxel often spans an edge, a corner or both sides of a thin part; the mean normal
    there (the paper's keypoint normal) lies between the faces, or anywhere when they face
    away from each other, and a correspondence then votes along the wrong subgroup. Here each
    keypoint's (symmetry-canonical) surface normals are clustered by spherical k-means, seeded
    by farthest-point picks; clusters holding less than ``min_share`` of them, or within
    ``min_angle_deg`` of a larger one, are dropped, and a correspondence votes once with each
    remaining normal. ``max_normals = 1``: the paper's mean normal alone.
    """
    K = model.num_keypoints
    # The canonical samples, computed only when needed (the paper's path rarely needs them).
    canonical = functools.cache(lambda: canonical_images(model.surface_points, model.surface_normals, model.symmetries))
    # The mean normals (checkpoints written before the fallback may hold a zero one).
    mean = _unit_or_nearest(model.keypoint_normals, model.keypoints, canonical)
    if max_normals <= 1:
        return KeypointNormals(mean, np.arange(K), np.ones(K, np.int64))
    _, canonical_normals = canonical()
    cos_merge = np.cos(np.deg2rad(min_angle_deg))
    order = np.argsort(model.surface_labels, kind="stable")
    bounds = np.searchsorted(model.surface_labels[order], np.arange(1, K + 2))
    out = []
    for k in range(K):
        n = canonical_normals[order[bounds[k]:bounds[k + 1]]]
        if len(n) == 0:
            out.append(mean[k:k + 1])
            continue
        centres = [n[0]]
        for _ in range(max_normals - 1):
            centres.append(n[np.argmin(np.max(n @ np.array(centres).T, axis=1))])
        C = np.array(centres)
        for _ in range(iterations):
            nearest = np.argmax(n @ C.T, axis=1)
            sums = np.stack([n[nearest == j].sum(axis=0) for j in range(len(C))])
            C = np.where(np.linalg.norm(sums, axis=1, keepdims=True) > 1e-9, sums, C)
            C = C / np.linalg.norm(C, axis=1, keepdims=True)
        share = np.bincount(np.argmax(n @ C.T, axis=1), minlength=len(C)) / len(n)
        kept: list[np.ndarray] = []
        for j in np.argsort(-share, kind="stable"):  # the largest first; one face is not split in two
            if not kept or (share[j] >= min_share and np.all(np.array(kept) @ C[j] < cos_merge)):
                kept.append(C[j])
        out.append(np.array(kept))
    count = np.array([len(c) for c in out], np.int64)
    return KeypointNormals(np.concatenate(out), np.cumsum(count) - count, count)


def _unit_or_nearest(normals: np.ndarray, keypoints: np.ndarray,
                     samples: Callable[[], tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """Mean normals made unit; where the faces of a voxel cancel out (a thin part seen from both
    sides can sum to exactly zero), the normal of the surface sample nearest to the keypoint,
    from ``samples()`` (points and normals, in the keypoints' frame; called only then)."""
    norm = np.linalg.norm(normals, axis=1)
    out = normals / np.maximum(norm, 1e-12)[:, None]
    bad = norm < 1e-6
    if bad.any():
        points, point_normals = samples()
        out[bad] = point_normals[cKDTree(points).query(keypoints[bad])[1]]
    return out


def canonical_images(points: np.ndarray, normals: np.ndarray, symmetries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each point's image in one fundamental region of the symmetry group.

    Among ``S @ p`` for all symmetries S, the one farthest along a fixed generic direction.
    Points of one orbit (``p`` and ``S @ p``) get the same image, so they share a label.
    """
    best = np.full(len(points), -np.inf)
    out_p, out_n = points.copy(), normals.copy()
    for S in symmetries:
        image = apply(S, points)
        score = image @ _GENERIC
        better = score > best + 1e-12
        best[better] = score[better]
        out_p[better] = image[better]
        out_n[better] = rotate(S, normals[better])
    return out_p, out_n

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

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from pointvotenet.mesh import Mesh, sample_surface
from pointvotenet.transforms import apply, rotate
from pointvotenet.voxel import voxel_downsample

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
    keypoint_normals = grid.attributes / np.maximum(np.linalg.norm(grid.attributes, axis=1, keepdims=True), 1e-12)
    _, nearest = cKDTree(grid.points).query(canonical, workers=-1)
    return ObjectModel(
        obj_id=obj_id, diameter_m=float(diameter_m), diagonal_m=float(mesh.diagonal),
        keypoints=grid.points, keypoint_normals=keypoint_normals, surface_points=points, surface_normals=normals,
        surface_colors=colors, surface_labels=nearest.astype(np.int64) + 1, symmetries=np.asarray(symmetries),
    )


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

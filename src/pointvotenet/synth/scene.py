"""Tabletop scenes: a textured table, an optional back wall, objects in stable resting poses.

World frame: the table top is the plane z = 0, z points up. Objects rest on one face of their
convex hull whose support polygon holds the projected centre of mass (a statically stable
pose), turned by a random angle about z, and placed so that their footprints (circles in xy)
do not overlap: objects never interpenetrate.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import ConvexHull

from pointvotenet.errors import InputError
from pointvotenet.geometry.transforms import axis_angle_to_matrix, make_transform
from pointvotenet.io.mesh import Mesh


@dataclass
class Placed:
    """A mesh in the scene: ``T_world_model``, for annotated objects its BOP id (else 0), its
    glossiness (0 matte to 1: highlights in colour, holes in structured-light depth) and its
    infrared reflectance for a structured-light sensor (None: its visible colour's mean)."""

    mesh: Mesh
    T_world_model: np.ndarray
    obj_id: int = 0
    glossy: float = 0.0
    ir_reflectance: float | None = None


@dataclass
class StablePose:
    """Rotation ``R_world_model`` that rests the model on a hull face, and its probability."""

    R_world_model: np.ndarray
    probability: float


def stable_poses(mesh: Mesh, max_poses: int = 12) -> list[StablePose]:
    """Statically stable resting orientations from the convex hull (most probable first).

    The probability of a face is its solid angle seen from the centre of mass (the chance a
    dropped object lands on it, to first order), normalised over the stable faces.
    """
    hull = ConvexHull(mesh.vertices)
    com = _centre_of_mass(mesh)
    tri = hull.points[hull.simplices]
    facet_area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    planes: dict[tuple, list[int]] = {}
    for facet, eq in enumerate(hull.equations):
        planes.setdefault(tuple(np.round(eq[:3], 3)), []).append(facet)
    poses = []
    for facets in planes.values():
        normal = hull.equations[facets[0], :3]
        offset = hull.equations[facets[0], 3]
        distance = -(normal @ com + offset)  # from the centre of mass to the face plane
        corners = np.unique(hull.simplices[facets].ravel())
        pts = mesh.vertices[corners]
        u = np.cross(normal, [1.0, 0, 0] if abs(normal[0]) < 0.9 else [0, 1.0, 0])
        u /= np.linalg.norm(u)
        w = np.cross(normal, u)
        poly = np.stack([(pts - com) @ u, (pts - com) @ w], axis=1)
        if len(poly) < 3 or not _inside_convex(poly, margin=0.002):
            continue
        area = facet_area[facets].sum()
        poses.append((area / max(distance, 1e-4) ** 2, _rotation_to(normal, np.array([0.0, 0.0, -1.0]))))
    if not poses:  # degenerate hull: rest on the largest face
        return [StablePose(np.eye(3), 1.0)]
    poses.sort(key=lambda p: -p[0])
    poses = poses[:max_poses]
    total = sum(p for p, _ in poses)
    return [StablePose(R, p / total) for p, R in poses]


def layout_scene(
    objects: list[tuple[Mesh, int, list[StablePose] | None]],
    rng: np.random.Generator,
    area_radius: float,
    margin: float = 0.005,
) -> list[Placed]:
    """Place meshes on the table in random stable poses, footprints not overlapping.

    Args:
        objects: ``(mesh, obj_id, stable poses or None)``, obj_id 0 for distractors; earlier
            ones are placed first (put annotated objects first so they are never dropped).
            Poses that are None are computed here.
        rng: random generator.
        area_radius: objects' centres lie within this radius of the world origin, metres.
        margin: gap between footprints, metres.

    Returns:
        The placed meshes; a distractor that found no free spot after many tries is left out,
        an annotated object looks again in areas up to 4 times as wide.

    Raises:
        InputError: an annotated object found no free spot.
    """
    placed: list[Placed] = []
    footprints: list[tuple[np.ndarray, float]] = []
    for mesh, obj_id, poses in objects:
        poses = poses or stable_poses(mesh)
        pose = poses[rng.choice(len(poses), p=[p.probability for p in poses])]
        R = axis_angle_to_matrix([0, 0, 1], rng.uniform(0, 2 * np.pi)) @ pose.R_world_model
        v = mesh.vertices @ R.T
        centre_xy = 0.5 * (v[:, :2].min(axis=0) + v[:, :2].max(axis=0))
        radius = float(np.max(np.linalg.norm(v[:, :2] - centre_xy, axis=1)))
        xy = _free_spot(footprints, radius, area_radius, margin, rng)
        # A target that finds no spot looks again in a wider area (a distractor is left out).
        grown = area_radius
        while xy is None and obj_id != 0 and grown < 4 * area_radius:
            grown *= 1.3
            xy = _free_spot(footprints, radius, grown, margin, rng)
        if xy is None:
            if obj_id != 0:
                raise InputError(f"could not place target object {obj_id}: no free spot within {grown:.2f} m "
                                 f"of the table centre among {len(placed)} placed things; ask for fewer targets or --style clutter")
            continue
        t = np.array([xy[0] - centre_xy[0], xy[1] - centre_xy[1], -v[:, 2].min()])
        footprints.append((xy, radius))
        placed.append(Placed(mesh, make_transform(R, t), obj_id))
    return placed


def _free_spot(footprints: list[tuple[np.ndarray, float]], radius: float, area_radius: float, margin: float,
               rng: np.random.Generator, tries: int = 200) -> np.ndarray | None:
    """A centre within ``area_radius`` whose circle of ``radius`` clears every footprint, or None."""
    for _ in range(tries):
        r = area_radius * np.sqrt(rng.random())
        a = rng.uniform(0, 2 * np.pi)
        xy = np.array([r * np.cos(a), r * np.sin(a)])
        if all(np.linalg.norm(xy - c) > radius + rc + margin for c, rc in footprints):
            return xy
    return None


def table_mesh(rng: np.random.Generator, size: float = 1.6, cells: int = 48) -> Mesh:
    """A square table top at z = 0 with a random procedural texture in its vertex colours."""
    g = np.linspace(-size / 2, size / 2, cells + 1)
    x, y = np.meshgrid(g, g, indexing="ij")
    v = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    base = rng.uniform(0.25, 0.85, 3)
    kind = rng.integers(3)
    if kind == 0:  # wood-like grain
        grain = 0.5 + 0.5 * np.sin(v[:, 0] * rng.uniform(20, 60) + 2.0 * np.sin(v[:, 1] * rng.uniform(3, 9)))
        colors = base * (0.75 + 0.25 * grain[:, None])
    elif kind == 1:  # checker cloth
        period = rng.uniform(0.04, 0.15)
        check = (np.floor(v[:, 0] / period) + np.floor(v[:, 1] / period)) % 2
        colors = np.where(check[:, None] > 0, base, base * rng.uniform(0.4, 0.8))
    else:  # speckled laminate
        colors = base * rng.uniform(0.8, 1.1, (len(v), 1))
    n = cells + 1
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return Mesh(v, faces, np.clip(colors, 0, 1))


def wall_mesh(rng: np.random.Generator, distance: float, azimuth: float, width: float = 2.0, height: float = 1.2) -> Mesh:
    """A vertical wall ``distance`` from the origin, facing it, at ``azimuth`` radians."""
    g_w = np.linspace(-width / 2, width / 2, 9)
    g_h = np.linspace(0.0, height, 7)
    w, h = np.meshgrid(g_w, g_h, indexing="ij")
    direction = np.array([np.cos(azimuth), np.sin(azimuth), 0.0])
    side = np.array([-direction[1], direction[0], 0.0])
    v = direction * distance + w.reshape(-1, 1) * side + h.reshape(-1, 1) * np.array([0, 0, 1.0])
    n_w, n_h = w.shape
    idx = np.arange(n_w * n_h).reshape(n_w, n_h)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    faces = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
    colors = np.tile(rng.uniform(0.4, 0.95, 3), (len(v), 1))
    return Mesh(v, faces, colors)


def _centre_of_mass(mesh: Mesh) -> np.ndarray:
    """Volume centroid of a closed mesh (signed tetrahedra); the vertex mean if not closed."""
    v = mesh.vertices[mesh.faces]
    vol = np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])) / 6.0
    if abs(vol.sum()) < 1e-12:
        return mesh.vertices.mean(axis=0)
    return (vol[:, None] * v.sum(axis=1) / 4.0).sum(axis=0) / vol.sum()


def _inside_convex(poly: np.ndarray, margin: float) -> bool:
    """Is the origin inside the convex hull of 2-D points, at least ``margin`` from its edges?"""
    hull = ConvexHull(poly)
    return bool(np.all(hull.equations[:, 2] < -margin))  # equations: n . x + d <= 0 inside


def _rotation_to(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector ``a`` to unit vector ``b``."""
    axis = np.cross(a, b)
    s = np.linalg.norm(axis)
    c = float(np.dot(a, b))
    if s < 1e-9:
        if c > 0:
            return np.eye(3)
        perp = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
        return axis_angle_to_matrix(perp, np.pi)
    return axis_angle_to_matrix(axis / s, np.arctan2(s, c))

"""Procedural triangle meshes (metres, outward counter-clockwise winding), built in NumPy.

Parts are concatenated rather than booleaned: a ray caster sees only the outer surface, and
every part is a closed surface, so the union looks right in depth and colour.
"""
from __future__ import annotations

from collections.abc import Callable

import numpy as np

from pointvotenet.io.mesh import Mesh

ColorFn = Callable[[np.ndarray], np.ndarray]


def solid(rgb) -> ColorFn:
    """A colour function that paints every vertex ``rgb`` (floats in [0, 1])."""
    return lambda v: np.tile(np.asarray(rgb, dtype=np.float64), (len(v), 1))


def _finish(vertices: np.ndarray, faces: np.ndarray, color: ColorFn) -> Mesh:
    return Mesh(vertices, faces.astype(np.int64), np.clip(color(vertices), 0.0, 1.0))


def box(size, center=(0.0, 0.0, 0.0), color: ColorFn = solid((0.7, 0.7, 0.7)), subdivisions: int = 4) -> Mesh:
    """An axis-aligned box; each face split into ``subdivisions``^2 quads (for colour detail)."""
    size = np.asarray(size, dtype=np.float64)
    g = np.linspace(-0.5, 0.5, subdivisions + 1)
    verts, faces = [], []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            u_axis, v_axis = [a for a in range(3) if a != axis]
            if sign < 0:
                u_axis, v_axis = v_axis, u_axis  # keep the winding outward
            uu, vv = np.meshgrid(g, g, indexing="ij")
            p = np.zeros((uu.size, 3))
            p[:, axis] = 0.5 * sign
            p[:, u_axis] = uu.ravel()
            p[:, v_axis] = vv.ravel()
            base = sum(len(v) for v in verts)
            n = subdivisions + 1
            idx = np.arange(n * n).reshape(n, n) + base
            a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
            quad = np.stack([a.ravel(), b.ravel(), c.ravel(), d.ravel()], axis=1)
            faces.append(np.concatenate([quad[:, [0, 1, 2]], quad[:, [0, 2, 3]]]))
            verts.append(p)
    v = np.concatenate(verts) * size + np.asarray(center, dtype=np.float64)
    return _finish(v, np.concatenate(faces), color)


def revolve(profile, segments: int = 48, center=(0.0, 0.0, 0.0), color: ColorFn = solid((0.7, 0.7, 0.7))) -> Mesh:
    """A surface of revolution about z from a profile of ``(radius, z)`` pairs, bottom to top.

    The ends are closed with caps when the profile's end radii are non-zero.
    """
    profile = np.asarray(profile, dtype=np.float64)
    theta = 2 * np.pi * np.arange(segments) / segments
    r, z = profile[:, 0], profile[:, 1]
    ring = np.stack([np.outer(r, np.cos(theta)), np.outer(r, np.sin(theta)), np.repeat(z[:, None], segments, 1)], axis=2)
    v = ring.reshape(-1, 3)
    m = len(profile)
    idx = np.arange(m * segments).reshape(m, segments)
    nxt = np.roll(idx, -1, axis=1)
    a, b, c, d = idx[:-1], nxt[:-1], nxt[1:], idx[1:]
    faces = [np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)]
    if r[0] > 0:  # bottom cap, facing -z
        v = np.vstack([v, [0.0, 0.0, z[0]]])
        centre = len(v) - 1
        faces.append(np.stack([np.full(segments, centre), nxt[0], idx[0]], axis=1))
    if r[-1] > 0:  # top cap, facing +z
        v = np.vstack([v, [0.0, 0.0, z[-1]]])
        centre = len(v) - 1
        faces.append(np.stack([np.full(segments, centre), idx[-1], nxt[-1]], axis=1))
    v = v + np.asarray(center, dtype=np.float64)
    return _finish(v, np.concatenate(faces), color)


def cylinder(radius: float, height: float, center=(0.0, 0.0, 0.0), color: ColorFn = solid((0.7, 0.7, 0.7)), segments: int = 48) -> Mesh:
    """A closed cylinder about z, ``height`` tall, centred at ``center``."""
    rings = np.linspace(-height / 2, height / 2, 6)
    return revolve([(radius, z) for z in rings], segments, center, color)


def ellipsoid(radii, center=(0.0, 0.0, 0.0), color: ColorFn = solid((0.7, 0.7, 0.7)), rings: int = 16) -> Mesh:
    """An ellipsoid with semi-axes ``radii`` (x, y, z)."""
    phi = np.linspace(0, np.pi, rings + 1)[1:-1]
    profile = [(0.0, -1.0)] + [(np.sin(p), -np.cos(p)) for p in phi] + [(0.0, 1.0)]
    unit = revolve(profile, segments=2 * rings, color=color)
    v = unit.vertices * np.asarray(radii, dtype=np.float64) + np.asarray(center, dtype=np.float64)
    return _finish(v, unit.faces, color)


def torus(major: float, minor: float, center=(0.0, 0.0, 0.0), color: ColorFn = solid((0.7, 0.7, 0.7)), segments: int = 32) -> Mesh:
    """A torus about z."""
    a = 2 * np.pi * np.arange(segments) / segments
    b = 2 * np.pi * np.arange(segments // 2) / (segments // 2)
    A, B = np.meshgrid(a, b, indexing="ij")
    v = np.stack([(major + minor * np.cos(B)) * np.cos(A), (major + minor * np.cos(B)) * np.sin(A), minor * np.sin(B)], -1).reshape(-1, 3)
    n, m = A.shape
    idx = np.arange(n * m).reshape(n, m)
    i1, j1 = np.roll(idx, -1, 0), np.roll(idx, -1, 1)
    ij = np.roll(i1, -1, 1)
    faces = np.concatenate([np.stack([idx, i1, ij], -1).reshape(-1, 3), np.stack([idx, ij, j1], -1).reshape(-1, 3)])
    return _finish(v + np.asarray(center, dtype=np.float64), faces, color)


def extrude(polygon, height: float, center=(0.0, 0.0, 0.0), color: ColorFn = solid((0.7, 0.7, 0.7))) -> Mesh:
    """A prism: a simple counter-clockwise polygon ``(P, 2)`` in xy extruded along z, centred.

    The caps are triangulated by ear clipping, so concave outlines (L, T, stars) work.
    """
    poly = np.asarray(polygon, dtype=np.float64)
    p = len(poly)
    bottom = np.column_stack([poly, np.full(p, -height / 2)])
    top = np.column_stack([poly, np.full(p, height / 2)])
    v = np.vstack([bottom, top])
    i = np.arange(p)
    j = (i + 1) % p
    sides = np.concatenate([np.stack([i, j, j + p], 1), np.stack([i, j + p, i + p], 1)])
    cap = _ear_clip(poly)
    faces = np.concatenate([sides, cap[:, ::-1], cap + p])
    return _finish(v + np.asarray(center, dtype=np.float64), faces, color)


def _ear_clip(poly: np.ndarray) -> np.ndarray:
    """Triangulate a simple counter-clockwise polygon; returns ``(P - 2, 3)`` index triples."""
    remaining = list(range(len(poly)))
    triangles = []

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    while len(remaining) > 3:
        for k in range(len(remaining)):
            i0, i1, i2 = remaining[k - 1], remaining[k], remaining[(k + 1) % len(remaining)]
            a, b, c = poly[i0], poly[i1], poly[i2]
            if cross(a, b, c) <= 1e-12:
                continue  # reflex corner
            inside = any(
                cross(a, b, poly[q]) >= 0 and cross(b, c, poly[q]) >= 0 and cross(c, a, poly[q]) >= 0
                for q in remaining if q not in (i0, i1, i2)
            )
            if not inside:
                triangles.append((i0, i1, i2))
                remaining.pop(k)
                break
        else:
            raise ValueError("polygon is not simple or not counter-clockwise")
    triangles.append(tuple(remaining))
    return np.array(triangles, dtype=np.int64)


def merge(*meshes: Mesh) -> Mesh:
    """Concatenate meshes into one (vertex colours kept)."""
    vertices, faces, colors, offset = [], [], [], 0
    for mesh in meshes:
        vertices.append(mesh.vertices)
        faces.append(mesh.faces + offset)
        colors.append(mesh.vertex_colors if mesh.vertex_colors is not None else np.full((len(mesh.vertices), 3), 0.7))
        offset += len(mesh.vertices)
    return Mesh(np.concatenate(vertices), np.concatenate(faces), np.concatenate(colors))


def hull_mesh(points, color: ColorFn = solid((0.7, 0.7, 0.7))) -> Mesh:
    """The convex hull of ``(P, 3)`` points as a closed mesh, faces wound outward."""
    from scipy.spatial import ConvexHull

    points = np.asarray(points, dtype=np.float64)
    hull = ConvexHull(points)
    faces = hull.simplices.copy()
    tri = points[faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    inward = np.einsum("ij,ij->i", normal, hull.equations[:, :3]) < 0
    faces[inward] = faces[inward][:, ::-1]
    used = np.unique(faces)
    remap = np.full(len(points), -1)
    remap[used] = np.arange(len(used))
    return _finish(points[used], remap[faces], color)


def tube(path, radius: float, color: ColorFn = solid((0.7, 0.7, 0.7)), segments: int = 8) -> Mesh:
    """A closed tube of ``radius`` along a polyline ``(P, 3)`` (rings at the points, capped ends)."""
    path = np.asarray(path, dtype=np.float64)
    tangent = np.gradient(path, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    side = np.cross(tangent, [0.0, 0.0, 1.0])
    side[np.linalg.norm(side, axis=1) < 1e-6] = [1.0, 0.0, 0.0]
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    up = np.cross(side, tangent)
    theta = 2 * np.pi * np.arange(segments) / segments
    rings = path[:, None] + radius * (np.cos(theta)[None, :, None] * side[:, None] + np.sin(theta)[None, :, None] * up[:, None])
    m = len(path)
    idx = np.arange(m * segments).reshape(m, segments)
    nxt = np.roll(idx, -1, axis=1)
    a, b, c, d = idx[:-1], nxt[:-1], nxt[1:], idx[1:]
    faces = [np.stack([a, c, b], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)]
    v = np.vstack([rings.reshape(-1, 3), path[0], path[-1]])
    first, last = len(v) - 2, len(v) - 1
    faces.append(np.stack([np.full(segments, first), idx[0], nxt[0]], axis=1))
    faces.append(np.stack([np.full(segments, last), nxt[-1], idx[-1]], axis=1))
    return _finish(v, np.concatenate(faces), color)


def centred(mesh: Mesh) -> Mesh:
    """The mesh moved so that its bounding-box centre is the origin."""
    centre = 0.5 * (mesh.vertices.min(axis=0) + mesh.vertices.max(axis=0))
    return Mesh(mesh.vertices - centre, mesh.faces, mesh.vertex_colors)


def rotate_mesh(mesh: Mesh, R: np.ndarray) -> Mesh:
    """The mesh with its vertices rotated by ``R (3, 3)`` about the origin."""
    return Mesh(mesh.vertices @ np.asarray(R).T, mesh.faces, mesh.vertex_colors)

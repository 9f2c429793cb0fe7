"""The built-in objects: procedural, coloured, LINEMOD-sized (5-30 cm), made deterministically.

Eight annotated objects (ids 1-8), two with a 2-fold discrete symmetry (``crate``, 180 deg
about z; ``star``, 180 deg about y, its long arm) and one with a continuous symmetry (``can``,
about z), plus distractor shapes that
appear in scenes but are never annotated. Each model's origin is its bounding-box centre.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pointvotenet.geometry.transforms import axis_angle_to_matrix
from pointvotenet.io.bop import ObjectInfo
from pointvotenet.io.mesh import Mesh
from pointvotenet.synth import shapes
from pointvotenet.synth.shapes import box, cylinder, ellipsoid, extrude, merge, revolve, solid, torus
from pointvotenet.synth.shapes import centred as _centred


@dataclass
class BuiltinObject:
    """A built-in object: its id, name, mesh (metres) and symmetries (model frame)."""

    obj_id: int
    name: str
    mesh: Mesh
    symmetries_discrete: list[np.ndarray] = field(default_factory=list)
    symmetries_continuous: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)

    def info(self) -> ObjectInfo:
        return ObjectInfo.from_mesh(self.obj_id, self.mesh, self.symmetries_discrete, self.symmetries_continuous)


def _stripes(c1, c2, axis: int, period: float) -> shapes.ColorFn:
    c1, c2 = np.asarray(c1, float), np.asarray(c2, float)
    return lambda v: np.where((np.floor(v[:, axis] / period) % 2 == 0)[:, None], c1, c2)


def _gradient(c1, c2, axis: int, lo: float, hi: float) -> shapes.ColorFn:
    c1, c2 = np.asarray(c1, float), np.asarray(c2, float)
    return lambda v: c1 + np.clip((v[:, axis] - lo) / (hi - lo), 0, 1)[:, None] * (c2 - c1)


def _mug() -> Mesh:
    body = revolve([(0.04, -0.05), (0.042, 0.05), (0.036, 0.05), (0.034, -0.042)], color=_stripes((0.85, 0.85, 0.8), (0.2, 0.35, 0.75), 2, 0.025))
    handle = shapes.rotate_mesh(torus(0.025, 0.008, color=solid((0.2, 0.35, 0.75))), axis_angle_to_matrix([1, 0, 0], np.pi / 2))
    handle = Mesh(handle.vertices + [0.05, 0.0, 0.0], handle.faces, handle.vertex_colors)
    return merge(body, handle)


def _crate() -> Mesh:
    # 2-fold about z: geometry and colours are invariant under (x, y) -> (-x, -y).
    color = lambda v: np.where((np.abs(v[:, 0]) > 0.045)[:, None], [0.9, 0.6, 0.1], [0.35, 0.2, 0.1])  # noqa: E731
    base = box((0.16, 0.10, 0.06), color=color, subdivisions=6)
    posts = [box((0.02, 0.02, 0.04), (sx * 0.06, sy * 0.035, 0.05), solid((0.1, 0.5, 0.2))) for sx, sy in ((1, 1), (-1, -1))]
    posts += [box((0.03, 0.015, 0.03), (sx * 0.03, sy * -0.035, 0.045), solid((0.8, 0.1, 0.1))) for sx, sy in ((1, 1), (-1, -1))]
    return merge(base, *posts)


def _can() -> Mesh:
    # Continuous symmetry about z: rotationally symmetric geometry, colour bands along z.
    profile = [(0.0, -0.06), (0.033, -0.06), (0.035, -0.055), (0.035, 0.05), (0.03, 0.058), (0.0, 0.058)]
    return revolve(profile, segments=64, color=_stripes((0.8, 0.1, 0.1), (0.95, 0.95, 0.95), 2, 0.03))


def _bracket() -> Mesh:
    outline = [(0, 0), (0.12, 0), (0.12, 0.025), (0.025, 0.025), (0.025, 0.09), (0, 0.09)]
    return extrude(outline, 0.05, color=_gradient((0.3, 0.3, 0.35), (0.2, 0.6, 0.9), 0, 0.0, 0.12))


def _drill() -> Mesh:
    grip = box((0.04, 0.05, 0.12), (0, 0, -0.02), solid((0.15, 0.15, 0.15)))
    head = box((0.14, 0.06, 0.06), (0.03, 0, 0.065), solid((0.1, 0.4, 0.8)))
    chuck = shapes.rotate_mesh(cylinder(0.015, 0.05, color=solid((0.75, 0.75, 0.7))), axis_angle_to_matrix([0, 1, 0], np.pi / 2))
    chuck = Mesh(chuck.vertices + [0.125, 0, 0.065], chuck.faces, chuck.vertex_colors)
    battery = box((0.07, 0.07, 0.03), (0.01, 0, -0.095), solid((0.9, 0.7, 0.1)))
    return merge(grip, head, chuck, battery)


def _duck() -> Mesh:
    body = ellipsoid((0.05, 0.035, 0.03), color=solid((0.95, 0.8, 0.1)))
    head = ellipsoid((0.022, 0.022, 0.022), (0.035, 0, 0.035), solid((0.95, 0.8, 0.1)))
    beak = ellipsoid((0.015, 0.008, 0.005), (0.06, 0, 0.035), solid((0.95, 0.45, 0.05)))
    return merge(body, head, beak)


def _star() -> Mesh:
    # 2-fold about y: the outline is mirror-symmetric about its long arm (+y), the extrusion
    # about its mid-plane, and the colour runs along y, so (x, y, z) -> (-x, y, -z) keeps all.
    angles = np.pi / 2 + 2 * np.pi * np.arange(10) / 10
    radii = np.where(np.arange(10) % 2 == 0, 0.07, 0.03)
    radii[0] = 0.09  # one long arm breaks the 5-fold symmetry
    outline = np.stack([radii * np.cos(angles), radii * np.sin(angles)], axis=1)
    return extrude(outline, 0.03, color=_gradient((0.6, 0.1, 0.6), (0.1, 0.8, 0.6), 1, -0.07, 0.09))


def _lamp() -> Mesh:
    foot = cylinder(0.05, 0.015, (0, 0, -0.09), solid((0.2, 0.2, 0.2)))
    arm = box((0.015, 0.015, 0.15), (0, 0, -0.01), solid((0.7, 0.7, 0.7)))
    shade = shapes.rotate_mesh(revolve([(0.01, -0.03), (0.04, 0.03), (0.038, 0.03), (0.0, -0.028)], color=solid((0.9, 0.3, 0.2))), axis_angle_to_matrix([0, 1, 0], np.pi / 2))
    shade = Mesh(shade.vertices + [0.04, 0, 0.07], shade.faces, shade.vertex_colors)
    return merge(foot, arm, shade)


_FLIP_Z = np.diag([-1.0, -1.0, 1.0, 1.0])
_FLIP_Y = np.diag([-1.0, 1.0, -1.0, 1.0])


def builtin_objects() -> dict[int, BuiltinObject]:
    """The eight annotated built-in objects by id."""
    objects = [
        BuiltinObject(1, "mug", _centred(_mug())),
        BuiltinObject(2, "crate", _crate(), symmetries_discrete=[_FLIP_Z]),
        BuiltinObject(3, "can", _can(), symmetries_continuous=[(np.array([0.0, 0.0, 1.0]), np.zeros(3))]),
        BuiltinObject(4, "bracket", _centred(_bracket())),
        BuiltinObject(5, "drill", _centred(_drill())),
        BuiltinObject(6, "duck", _centred(_duck())),
        BuiltinObject(7, "star", _centred(_star()), symmetries_discrete=[_FLIP_Y]),
        BuiltinObject(8, "lamp", _centred(_lamp())),
    ]
    # The can's profile is not centred in z; shift it but keep the axis through the origin.
    can = objects[2]
    centre_z = 0.5 * (can.mesh.vertices[:, 2].min() + can.mesh.vertices[:, 2].max())
    can.mesh = Mesh(can.mesh.vertices - [0, 0, centre_z], can.mesh.faces, can.mesh.vertex_colors)
    return {o.obj_id: o for o in objects}


def distractor(rng: np.random.Generator) -> Mesh:
    """A random distractor shape (box, cylinder, ball, torus or slab), 4-20 cm, random colour."""
    color = solid(rng.uniform(0.1, 0.95, 3))
    kind = rng.integers(5)
    s = rng.uniform(0.04, 0.2, 3)
    if kind == 4:
        return box((s[0], s[1], 0.02), color=color, subdivisions=1)
    return primitive_shape(int(kind), s, color)


def primitive_shape(kind: int, size: np.ndarray, color: shapes.ColorFn) -> Mesh:
    """Kind 0 a box, 1 a cylinder, 2 an ellipsoid, 3 a torus, of extents ``size`` (3,) metres."""
    if kind == 0:
        return box(size, color=color, subdivisions=2)
    if kind == 1:
        return cylinder(size[0] / 2, size[2], color=color, segments=24)
    if kind == 2:
        return ellipsoid(size / 2, color=color, rings=10)
    return torus(size[0] / 2, min(size[1], size[0]) / 6, color=color, segments=24)

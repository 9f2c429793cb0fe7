"""Procedural everyday things for cluttered scenes: bottles, bevelled boxes, bowls, cups, toys,
sheets and cables, each with a random procedural texture (metres, model origin at its box centre).

They are never annotated. Like :mod:`pointvotenet.synth.shapes`, parts are closed surfaces
concatenated, not booleaned; open containers (bowls, cups) are closed surfaces of revolution
with a wall thickness, so their inside is seen from above.
"""
from __future__ import annotations

import numpy as np

from pointvotenet.geometry.transforms import axis_angle_to_matrix
from pointvotenet.io.mesh import Mesh
from pointvotenet.synth import shapes
from pointvotenet.synth.objects import primitive_shape
from pointvotenet.synth.shapes import ColorFn, box, cylinder, ellipsoid, hull_mesh, merge, revolve, rotate_mesh, tube
from pointvotenet.synth.shapes import centred as _centred


def random_texture(rng: np.random.Generator) -> ColorFn:
    """A colour function: plain, two-tone bands, checker, a gradient or speckle, random colours."""
    c1, c2 = rng.uniform(0.03, 0.97, 3), rng.uniform(0.03, 0.97, 3)
    kind = rng.integers(5)
    axis, period = int(rng.integers(3)), rng.uniform(0.01, 0.06)
    if kind == 0:
        return shapes.solid(c1)
    if kind == 1:
        return lambda v: np.where((np.floor(v[:, axis] / period) % 2 == 0)[:, None], c1, c2)
    if kind == 2:
        return lambda v: np.where((np.floor(v[:, 0] / period) + np.floor(v[:, 1] / period) + np.floor(v[:, 2] / period)) % 2 == 0, 0, 1)[:, None] * (c2 - c1) + c1
    if kind == 3:
        return lambda v: c1 + np.clip((v[:, axis] - v[:, axis].min()) / max(np.ptp(v[:, axis]), 1e-6), 0, 1)[:, None] * (c2 - c1)
    seed = int(rng.integers(2**31))
    return lambda v: c1 * np.random.default_rng(seed).uniform(0.75, 1.15, (len(v), 1))


def bottle(rng: np.random.Generator) -> Mesh:
    """A bottle: body, shoulder, neck and cap (8-30 cm tall)."""
    r, h = rng.uniform(0.025, 0.05), rng.uniform(0.08, 0.25)
    neck, cap = rng.uniform(0.3, 0.5) * r, rng.uniform(0.015, 0.03)
    profile = [(r * 0.95, 0.0), (r, 0.005), (r, h * 0.65), (neck, h * 0.85), (neck, h)]
    body = revolve(profile + [(0.0, h)], segments=32, color=random_texture(rng))
    top = cylinder(neck * 1.15, cap, (0, 0, h + cap / 2), shapes.solid(rng.uniform(0, 1, 3)), segments=16)
    return _centred(merge(body, top))


def bevelled_box(rng: np.random.Generator) -> Mesh:
    """A box with chamfered edges (a carton, a book, a phone), 3-25 cm."""
    size = np.sort(rng.uniform(0.03, 0.25, 3))[::-1] * [1.0, 1.0, rng.uniform(0.3, 1.0)]
    bevel = rng.uniform(0.05, 0.25) * size.min()
    half = size / 2
    corners = []
    for sign in np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).T.reshape(-1, 3):
        for axis in range(3):
            p = sign * half
            p[axis] -= sign[axis] * bevel
            corners.append(p)
    return hull_mesh(np.array(corners), random_texture(rng))


def bowl(rng: np.random.Generator) -> Mesh:
    """An open bowl with a wall thickness (10-22 cm across)."""
    r, h, t = rng.uniform(0.05, 0.11), rng.uniform(0.04, 0.08), rng.uniform(0.003, 0.006)
    foot = rng.uniform(0.4, 0.6) * r
    profile = [(0.0, 0.0), (foot, 0.0), (r * 0.85, h * 0.6), (r, h), (r - t, h), (r * 0.85 - t, h * 0.6), (foot - t, t), (0.0, t)]
    return _centred(revolve(profile, segments=40, color=random_texture(rng)))


def cup(rng: np.random.Generator) -> Mesh:
    """An open cup or mug, with a handle half of the time."""
    r, h, t = rng.uniform(0.03, 0.05), rng.uniform(0.06, 0.12), 0.004
    profile = [(0.0, 0.0), (r * 0.9, 0.0), (r, h), (r - t, h), (r * 0.9 - t, t), (0.0, t)]
    color = random_texture(rng)
    body = revolve(profile, segments=32, color=color)
    if rng.random() < 0.5:
        return _centred(body)
    handle = rotate_mesh(shapes.torus(0.3 * h, 0.006, color=color, segments=20), axis_angle_to_matrix([1, 0, 0], np.pi / 2))
    handle = Mesh(handle.vertices + [r + 0.15 * h, 0.0, h / 2], handle.faces, handle.vertex_colors)
    return _centred(merge(body, handle))


def toy(rng: np.random.Generator) -> Mesh:
    """A toy-like compound: a car (body, cabin, four wheels) or a figure (blocks and a ball)."""
    if rng.random() < 0.5:
        length, width = rng.uniform(0.06, 0.16), rng.uniform(0.03, 0.07)
        wheel = rng.uniform(0.25, 0.35) * width
        parts = [box((length, width, 0.6 * width), (0, 0, wheel + 0.3 * width), random_texture(rng), 2),
                 box((0.5 * length, 0.9 * width, 0.4 * width), (-0.1 * length, 0, wheel + 0.8 * width), random_texture(rng), 2)]
        tyre = shapes.solid(rng.uniform(0.0, 0.25, 3))
        for sx in (-0.32, 0.32):
            for sy in (-0.5, 0.5):
                w = rotate_mesh(cylinder(wheel, 0.012, color=tyre, segments=16), axis_angle_to_matrix([1, 0, 0], np.pi / 2))
                parts.append(Mesh(w.vertices + [sx * length, sy * width, wheel], w.faces, w.vertex_colors))
        return _centred(merge(*parts))
    s = rng.uniform(0.02, 0.05)
    parts = [box((2 * s, 1.2 * s, 2.5 * s), (0, 0, 1.25 * s), random_texture(rng), 2),
             ellipsoid((0.8 * s, 0.8 * s, 0.8 * s), (0, 0, 3.3 * s), random_texture(rng), rings=10),
             box((0.6 * s, 0.6 * s, 1.8 * s), (1.4 * s, 0, 1.6 * s), random_texture(rng), 1),
             box((0.6 * s, 0.6 * s, 1.8 * s), (-1.4 * s, 0, 1.6 * s), random_texture(rng), 1)]
    return _centred(merge(*parts))


def sheet(rng: np.random.Generator) -> Mesh:
    """A thin sheet: paper, a folder or a board (1-5 mm thick, 10-30 cm)."""
    size = (rng.uniform(0.1, 0.3), rng.uniform(0.08, 0.25), rng.uniform(0.001, 0.005))
    return box(size, color=random_texture(rng), subdivisions=3)


def cable(rng: np.random.Generator) -> Mesh:
    """A cable lying flat: a tube along a smooth random curve in the xy plane (20-50 cm)."""
    n = 24
    heading = np.cumsum(rng.normal(0.0, 0.35, n))
    step = rng.uniform(0.2, 0.5) / n
    path = np.stack([np.cumsum(np.cos(heading) * step), np.cumsum(np.sin(heading) * step), np.zeros(n)], axis=1)
    return _centred(tube(path, rng.uniform(0.002, 0.005), shapes.solid(rng.uniform(0.0, 0.9, 3))))


def primitive(rng: np.random.Generator) -> Mesh:
    """A box, cylinder, ball or torus, 4-20 cm, with a random texture."""
    color, s, kind = random_texture(rng), rng.uniform(0.04, 0.2, 3), rng.integers(4)
    return primitive_shape(int(kind), s, color)


KINDS = {"bottle": bottle, "box": bevelled_box, "bowl": bowl, "cup": cup, "toy": toy, "sheet": sheet,
         "cable": cable, "primitive": primitive}


FLAT = ("sheet", "cable")  # things that lie flat on the table, under others


def everyday_thing(rng: np.random.Generator) -> tuple[str, Mesh]:
    """One random everyday thing, each kind equally likely: its kind and mesh."""
    names = sorted(KINDS)
    name = names[int(rng.integers(len(names)))]
    return name, KINDS[name](rng)

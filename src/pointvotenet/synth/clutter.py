"""Cluttered scenes: 10-30 things on a table of finite size, touching, leaning and stacked.

World frame: the table top is z = 0, z up, the table a rectangle centred on the origin.
Things are dropped one by one onto a height field of the table and of everything placed so
far (the highest surface over each 4 mm cell). A thing sweeps down from above until its
lowest point over some cell touches that surface, so it never enters the volume below a
surface: nothing interpenetrates. A pose is kept only when it is statically supported: the
vertical through the centre of mass meets the convex hull of the contact points. Things
slid in from outside stop where they touch a neighbour (packed clutter); things tilted
before the drop only find support leaning on a neighbour; some are dropped on others
(stacks). This is a static test of plausibility, not a physics simulation.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from pointvotenet.errors import InputError
from pointvotenet.geometry.transforms import axis_angle_to_matrix, make_transform
from pointvotenet.io.mesh import Mesh, sample_surface
from pointvotenet.synth.palette import IndoorPalette, recolour
from pointvotenet.synth.scene import Placed, StablePose, _centre_of_mass, stable_poses
from pointvotenet.synth.shapes import ColorFn, box, merge


@dataclass
class ClutterConfig:
    """Settings of the cluttered scene style."""

    items: tuple[int, int] = (10, 30)  # things per scene, targets included
    table_size_m: tuple[tuple[float, float], tuple[float, float]] = ((0.7, 1.4), (0.5, 1.0))
    table_height_m: tuple[float, float] = (0.68, 0.78)  # the floor lies this far below the top
    cluster_radius_m: tuple[float, float] = (0.12, 0.25)  # where the targets are pushed together
    stack_probability: float = 0.2  # a distractor dropped at a random spot, often onto others
    lean_probability: float = 0.2  # a distractor tilted 15-45 degrees, kept only if it leans on something
    border_probability: float = 0.3  # a distractor scattered anywhere on the table
    wall_probability: float = 0.6
    monitor_probability: float = 0.5
    cell_m: float = 0.004  # height-field resolution
    clearance_m: float = 0.001  # gap left above the surface a thing is dropped on
    contact_m: float = 0.003  # points this close to the surface below count as contacts
    max_height_m: float = 0.45  # no stack reaches higher above the table
    # The room of version 2 (``of_version(2)``; measured, not the default: docs/design.md):
    indoor_colours: bool = False  # procedural things, floor, wall and legs painted from an IndoorPalette
    table_legs: bool = False  # four legs down to the floor
    cast_shadows: bool = False  # the light's shadows (under the table, beside things)
    ir_independent: float = 0.0  # share of surfaces whose infrared return is drawn apart from their colour
    ir_reflectance: tuple[float, float] = (0.3, 0.9)  # the range it is drawn from
    palette: IndoorPalette = field(default_factory=IndoorPalette)

    @classmethod
    def of_version(cls, version: int, **kwargs) -> "ClutterConfig":
        """Version 1 (the default): saturated random colours, a table without legs, no cast
        shadows, depth holes judged from the visible colour. Version 2: indoor colours, legs,
        cast shadows, half of the surfaces with an infrared reflectance of their own."""
        if version == 2:
            kwargs = dict(indoor_colours=True, table_legs=True, cast_shadows=True, ir_independent=0.5) | kwargs
        elif version != 1:
            raise InputError(f"unknown clutter version (--clutter-version) {version}; expected 1 or 2")
        return cls(**kwargs)

    def check(self) -> None:
        lo, hi = self.items
        if not 1 <= lo <= hi:
            raise InputError(f"clutter items (--items) must be an ordered range of positive counts, got {self.items}")
        if not 0.0 <= self.ir_independent <= 1.0:
            raise InputError(f"the share of surfaces with their own infrared return must lie in [0, 1], got {self.ir_independent}")


@dataclass
class Item:
    """A thing to drop: its mesh, BOP id (0 = unannotated), stable poses (None: computed),
    optionally how to place it (``slide``, ``stack``, ``lean``, ``border``, ``flat``; None:
    drawn among the first four), and
    whether it must be placed (targets)."""

    mesh: Mesh
    obj_id: int = 0
    poses: list[StablePose] | None = None
    mode: str | None = None
    required: bool = False


@dataclass
class _Shape:
    """A thing ready for dropping: its samples and centre of mass in its own frame."""

    mesh: Mesh
    obj_id: int
    poses: list[StablePose]
    samples: np.ndarray
    com: np.ndarray


class HeightField:
    """The highest surface over each cell of the table rectangle (z = 0 where nothing stands)."""

    def __init__(self, size_xy: tuple[float, float], cell_m: float):
        self.cell = cell_m
        self.origin = -0.5 * np.asarray(size_xy, dtype=np.float64)
        self.top = np.zeros((int(np.ceil(size_xy[0] / cell_m)), int(np.ceil(size_xy[1] / cell_m))))

    def cells(self, points_xy: np.ndarray) -> np.ndarray:
        return np.floor((points_xy - self.origin) / self.cell).astype(np.int64)

    def centres(self, cells: np.ndarray) -> np.ndarray:
        return self.origin + (cells + 0.5) * self.cell


@dataclass
class _Footprint:
    """A posed thing's lowest and highest point over each of its cells, relative to its origin cell."""

    offsets: np.ndarray  # (M, 2) cell offsets
    bottom: np.ndarray  # (M,) lowest z over the cell
    top: np.ndarray  # (M,) highest z over the cell


def _footprint(points: np.ndarray, field: HeightField) -> _Footprint:
    """Lowest and highest point over each cell, widened by one cell each way: a point near a cell
    border may fall into the neighbour once the thing is moved, and the widening keeps the test
    conservative."""
    from scipy.ndimage import maximum_filter, minimum_filter

    cells = np.floor(points[:, :2] / field.cell).astype(np.int64)
    low = cells.min(axis=0) - 1
    local = cells - low
    shape = tuple(local.max(axis=0) + 2)
    bottom = np.full(shape, np.inf)
    top = np.full(shape, -np.inf)
    np.minimum.at(bottom, (local[:, 0], local[:, 1]), points[:, 2])
    np.maximum.at(top, (local[:, 0], local[:, 1]), points[:, 2])
    bottom = minimum_filter(bottom, size=3, mode="constant", cval=np.inf)
    top = maximum_filter(top, size=3, mode="constant", cval=-np.inf)
    occupied = np.isfinite(bottom)
    where = np.argwhere(occupied)
    return _Footprint(where + low, bottom[occupied], top[occupied])


def _drop(field: HeightField, fp: _Footprint, xy: np.ndarray, clearance: float):
    """Resting height of a footprint near ``xy``, the cells it covers and its origin snapped to
    the cell grid (so that its cells are exactly the field's); None when it leaves the table."""
    base = np.floor((xy - field.origin) / field.cell).astype(np.int64)
    cells = fp.offsets + base
    shape = np.array(field.top.shape)
    if np.any(cells < 0) or np.any(cells >= shape):
        return None
    lift = field.top[cells[:, 0], cells[:, 1]] - fp.bottom
    return float(lift.max()) + clearance, cells, field.origin + base * field.cell


def _supported(field: HeightField, fp: _Footprint, cells: np.ndarray, z: float, com_xy: np.ndarray,
               contact_m: float, clearance: float) -> bool:
    """Does the vertical through the centre of mass meet the hull of the contact points?"""
    gap = fp.bottom + z - field.top[cells[:, 0], cells[:, 1]]
    contact = field.centres(cells[gap <= clearance + contact_m])
    if len(contact) < 3:
        return False
    try:
        hull = ConvexHull(contact)
    except QhullError:  # collinear contacts: a knife edge
        return False
    return bool(np.all(hull.equations[:, :2] @ com_xy + hull.equations[:, 2] <= -0.5 * field.cell))


def _prepare(mesh: Mesh, obj_id: int, poses: list[StablePose] | None, rng: np.random.Generator, cell_m: float) -> _Shape:
    # Enough surface samples that every cell the surface crosses holds several.
    count = int(np.clip(8 * mesh.face_areas().sum() / cell_m**2, 2000, 60000))
    samples = np.vstack([sample_surface(mesh, count, rng)[0], mesh.vertices])
    return _Shape(mesh, obj_id, poses or stable_poses(mesh), samples, _centre_of_mass(mesh))


def pile(items: list[Item], field: HeightField, rng: np.random.Generator, config: ClutterConfig,
         centre_xy: np.ndarray, cluster_radius: float) -> list[Placed]:
    """Drop things onto the table in the given order; required ones must all be placed.

    Args:
        items: the things; a thing that is not required and finds no pose is left out.
        field: the table's height field, updated in place.
        rng: random generator.
        config: clutter settings.
        centre_xy: the centre of the cluster the targets are pushed towards.
        cluster_radius: radius from which things are slid towards the centre, metres.

    Raises:
        InputError: a required thing found no supported pose.
    """
    placed: list[Placed] = []
    for item in items:
        mesh, obj_id = item.mesh, item.obj_id
        shape = _prepare(mesh, obj_id, item.poses, rng, config.cell_m)
        result = None
        for attempt in range(60 if item.required else 12):
            mode = item.mode or str(rng.choice(["slide", "stack", "lean", "border"], p=_mode_weights(config)))
            if item.required:  # pushed into the cluster; anywhere on the table as a last resort
                mode = item.mode or ("slide" if attempt < 40 else "border")
            result = _try(field, shape, rng, config, mode, centre_xy, cluster_radius)
            if result is not None:
                break
        if result is None:
            if item.required:
                raise InputError(f"could not place target object {obj_id} on the table (it found no supported pose "
                                 f"among {len(placed)} placed things); ask for fewer items or targets")
            continue
        T, cells, fp_top = result
        field.top[cells[:, 0], cells[:, 1]] = np.maximum(field.top[cells[:, 0], cells[:, 1]], fp_top)
        placed.append(Placed(mesh, T, obj_id))
    return placed


def _mode_weights(config: ClutterConfig) -> list[float]:
    special = [config.stack_probability, config.lean_probability, config.border_probability]
    return [max(1.0 - sum(special), 0.0)] + special


def _try(field: HeightField, shape: _Shape, rng: np.random.Generator, config: ClutterConfig, mode: str,
         centre_xy: np.ndarray, cluster_radius: float):
    pose = shape.poses[rng.choice(len(shape.poses), p=[p.probability for p in shape.poses])]
    R = axis_angle_to_matrix([0, 0, 1], rng.uniform(0, 2 * np.pi)) @ pose.R_world_model
    if mode == "lean":
        axis = np.array([*rng.normal(size=2), 0.0])
        R = axis_angle_to_matrix(axis / np.linalg.norm(axis), np.deg2rad(rng.uniform(15, 45))) @ R
    points = shape.samples @ R.T
    com = R @ shape.com
    fp = _footprint(points, field)
    half = 0.5 * np.array(field.top.shape) * field.cell
    if mode in ("slide", "lean"):
        direction = rng.normal(size=2)
        direction /= np.linalg.norm(direction)
        # Start clear of the cluster (its radius plus the thing's own reach), slide to its centre.
        reach = float(np.max(np.linalg.norm(points[:, :2], axis=1)))
        distance = cluster_radius * rng.uniform(0.8, 1.2) + reach
        path = [centre_xy + direction * s for s in np.arange(distance, -0.2 * cluster_radius, -field.cell)]
    elif mode == "stack":
        path = [centre_xy + rng.uniform(-1, 1, 2) * cluster_radius * 0.7]
    elif mode == "flat":  # under and around the cluster
        path = [centre_xy + rng.uniform(-1, 1, 2) * cluster_radius * 1.5]
    else:
        path = [rng.uniform(-half, half)]
    best = None
    for xy in path:
        dropped = _drop(field, fp, xy, config.clearance_m)
        if dropped is None:
            continue
        z, cells, xy = dropped
        if mode == "slide" and best is not None and z > best[0] + config.contact_m:
            break  # it would climb onto a neighbour: stop where it touches it
        if fp.top.max() + z > config.max_height_m:
            continue
        if _supported(field, fp, cells, z, com[:2] + xy, config.contact_m, config.clearance_m):
            best = (z, xy, cells)
            if mode != "slide":
                break
    if best is None:
        return None
    z, xy, cells = best
    return make_transform(R, np.array([xy[0], xy[1], z])), cells, fp.top + z


def board_texture(rng: np.random.Generator) -> ColorFn:
    """A table or board surface: wood grain, cloth checks, laminate speckle or printed patches."""
    base = rng.uniform(0.15, 0.9, 3)
    kind = rng.integers(4)
    if kind == 0:
        f1, f2 = rng.uniform(20, 60), rng.uniform(3, 9)
        return lambda v: base * (0.75 + 0.25 * (0.5 + 0.5 * np.sin(v[:, 0] * f1 + 2.0 * np.sin(v[:, 1] * f2))))[:, None]
    if kind == 1:
        period, dark = rng.uniform(0.03, 0.15), rng.uniform(0.4, 0.8)
        return lambda v: np.where(((np.floor(v[:, 0] / period) + np.floor(v[:, 1] / period)) % 2 > 0)[:, None], base, base * dark)
    if kind == 2:
        seed = int(rng.integers(2**31))
        return lambda v: base * np.random.default_rng(seed).uniform(0.8, 1.1, (len(v), 1))
    patches = [(rng.uniform(-0.6, 0.6, 2), rng.uniform(0.03, 0.2, 2), rng.uniform(0, 1, 3)) for _ in range(int(rng.integers(5, 25)))]

    def printed(v: np.ndarray) -> np.ndarray:
        colors = np.tile(base, (len(v), 1))
        for centre, size, color in patches:
            inside = np.all(np.abs(v[:, :2] - centre) < size, axis=1)
            colors[inside] = color
        return colors
    return printed


def grid_plane(size_xy: tuple[float, float], spacing: float, color: ColorFn, z: float = 0.0) -> Mesh:
    """A horizontal rectangle at height ``z`` facing up, split into cells of about ``spacing``."""
    nx, ny = (max(int(np.ceil(s / spacing)), 1) for s in size_xy)
    x, y = np.meshgrid(np.linspace(-size_xy[0] / 2, size_xy[0] / 2, nx + 1), np.linspace(-size_xy[1] / 2, size_xy[1] / 2, ny + 1), indexing="ij")
    v = np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], axis=1)
    idx = np.arange(v.shape[0]).reshape(nx + 1, ny + 1)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return Mesh(v, faces, np.clip(color(v), 0, 1))


def table_and_room(rng: np.random.Generator, config: ClutterConfig, object_colours: list[np.ndarray] = ()
                   ) -> tuple[tuple[float, float], list[Placed], tuple[int, float] | None]:
    """A finite table (a 3 cm slab with a textured top, legs with ``table_legs``), the floor
    below it and the room beyond; with ``indoor_colours`` the floor, wall and legs take colours
    of the palette (``object_colours``: the dataset's objects' vertex colours).

    Returns the table's size ``(x, y)`` in metres, the backdrop meshes (world frame; the wall,
    if any, last) and the wall as ``(axis, signed position of its face towards the table)``.
    """
    size = (rng.uniform(*config.table_size_m[0]), rng.uniform(*config.table_size_m[1]))
    height = rng.uniform(*config.table_height_m)
    top = grid_plane(size, 0.02, board_texture(rng))
    slab = box((size[0], size[1], 0.03), (0, 0, -0.0151), _plain(rng, 0.1, 0.7), subdivisions=2)
    floor = grid_plane((6.0, 6.0), 0.1, board_texture(rng), z=-height)
    backdrop = [Placed(merge(top, slab), np.eye(4)), Placed(floor, np.eye(4))]
    wall = None
    if rng.random() < config.wall_probability:
        side = int(rng.integers(4))
        axis, sign = side % 2, (-1) ** (side // 2)
        gap = rng.uniform(0.05, 0.6)
        centre = np.zeros(3)
        centre[axis] = sign * (size[axis] / 2 + gap)
        centre[2] = 1.0 - height
        extent = [4.0, 4.0, 2.0 + height]
        extent[axis] = 0.05
        backdrop.append(Placed(box(extent, centre, _plain(rng, 0.4, 0.95), subdivisions=4), np.eye(4)))
        wall = (axis, centre[axis] - sign * 0.025)
    if config.table_legs:
        backdrop.insert(2, Placed(table_legs(rng, size, height), np.eye(4)))
    if config.indoor_colours:  # the floor, the legs and the wall; the table top keeps its board
        for item in backdrop[1:]:
            item.mesh = recolour(item.mesh, rng, config.palette, object_colours)
    return size, backdrop, wall


def table_legs(rng: np.random.Generator, size: tuple[float, float], height: float) -> Mesh:
    """Four square legs 3-6 cm thick, set in 2-10 cm from the corners, from the slab
    down to the floor ``height`` below the top."""
    thickness, inset = rng.uniform(0.03, 0.06), rng.uniform(0.02, 0.1)
    length = height - 0.03
    color = _plain(rng, 0.05, 0.8)
    legs = []
    for sx in (-1, 1):
        for sy in (-1, 1):
            centre = (sx * (size[0] / 2 - inset - thickness / 2), sy * (size[1] / 2 - inset - thickness / 2), -0.03 - length / 2)
            legs.append(box((thickness, thickness, length), centre, color, subdivisions=2))
    return merge(*legs)


def monitor(rng: np.random.Generator) -> Mesh:
    """A monitor-like slab on a foot (40-60 cm wide), its screen dark."""
    width, height = rng.uniform(0.4, 0.6), rng.uniform(0.25, 0.38)
    lift = rng.uniform(0.06, 0.12)
    frame_color = _plain(rng, 0.05, 0.6)
    screen = box((width, 0.025, height), (0, 0, lift + height / 2), frame_color, subdivisions=3)
    glass = box((width * 0.94, 0.002, height * 0.9), (0, -0.0135, lift + height / 2), _plain(rng, 0.02, 0.15), subdivisions=2)
    neck = box((0.04, 0.03, lift + 0.02), (0, 0.01, (lift + 0.02) / 2), frame_color, subdivisions=1)
    foot = box((0.22, 0.16, 0.012), (0, 0.0, 0.006), frame_color, subdivisions=1)
    mesh = merge(screen, glass, neck, foot)
    centre = 0.5 * (mesh.vertices.min(axis=0) + mesh.vertices.max(axis=0))
    return Mesh(mesh.vertices - centre, mesh.faces, mesh.vertex_colors)


def _plain(rng: np.random.Generator, lo: float, hi: float) -> ColorFn:
    color = rng.uniform(lo, hi) * rng.uniform(0.85, 1.15, 3)
    return lambda v: np.tile(np.clip(color, 0, 1), (len(v), 1))

"""The synthetic dataset generator: tabletop scenes of given objects, rendered into BOP layout.

Deterministic: every scene layout and every frame draws from its own random generator,
seeded from ``(seed, split, scene, frame)``, so a resumed run writes exactly what an
uninterrupted one would have.
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from pointvotenet import atomic
from pointvotenet.errors import DatasetError, InputError
from pointvotenet.io.bop import BopSceneWriter, Camera, GtInstance, ObjectInfo, write_models
from pointvotenet.io.mesh import Mesh
from pointvotenet.synth import clutter
from pointvotenet.synth.everyday import FLAT, everyday_thing
from pointvotenet.synth.objects import distractor
from pointvotenet.synth.palette import recolour
from pointvotenet.synth.render import Lighting, full_mask, render
from pointvotenet.synth.scene import Placed, StablePose, layout_scene, stable_poses, table_mesh, wall_mesh
from pointvotenet.synth.sensor import SensorModel, StructuredLightModel, apply_sensor, apply_structured_light

STYLES = ("plain", "clutter")
SENSORS = ("simple", "structured-light")
from pointvotenet.geometry.transforms import compose, invert, look_at


@dataclass
class SynthConfig:
    """Scene, camera and sensor settings of the generator (LINEMOD-like defaults).

    ``style``: ``plain`` (the first style: 4-8 things spread on an endless textured plane) or
    ``clutter`` (10-30 things touching, leaning and stacked on a finite table in a room,
    :mod:`pointvotenet.synth.clutter`). ``sensor``: ``simple`` (:class:`SensorModel`) or
    ``structured-light`` (:class:`StructuredLightModel`, with projector shadows).
    """

    width: int = 640
    height: int = 480
    fx: float = 572.4
    fy: float = 573.6
    cx: float = 325.3
    cy: float = 242.0
    distance_m: tuple[float, float] = (0.6, 1.2)
    elevation_deg: tuple[float, float] = (25.0, 75.0)
    targets_per_scene: int = 4
    distractors: int = 4
    occlusion: float = 0.5
    wall_probability: float = 0.5
    depth_scale: float = 0.1
    rgb_ext: str = "jpg"  # as BOP's PBR renders; PNG encoding of noisy colour is 10x slower
    sensor: SensorModel = field(default_factory=SensorModel)
    style: str = "plain"
    sensor_kind: str = "simple"
    clutter: clutter.ClutterConfig = field(default_factory=clutter.ClutterConfig)
    structured_light: StructuredLightModel = field(default_factory=StructuredLightModel)
    glossy_probability: float = 0.2  # clutter style: share of things with a glossy surface

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def check(self) -> None:
        if self.width < 8 or self.height < 8:
            raise InputError(f"image size (--width, --height) must be at least 8x8, got {self.width}x{self.height}")
        if not 0 < self.distance_m[0] <= self.distance_m[1]:
            raise InputError(f"distance range (--min-distance, --max-distance) must be positive and ordered, got {self.distance_m}")
        if not 0.0 <= self.occlusion <= 1.0:
            raise InputError(f"occlusion (--occlusion) must lie in [0, 1], got {self.occlusion}")
        if self.targets_per_scene < 1 or self.distractors < 0:
            raise InputError("need at least one target per scene (--targets) and a non-negative distractor count (--distractors)")
        if not (self.fx > 0 and self.fy > 0):
            raise InputError(f"focal lengths (--fx) must be positive pixels, got fx={self.fx}, fy={self.fy}")
        if self.style not in STYLES:
            raise InputError(f"unknown scene style (--style) {self.style!r}; expected one of {', '.join(STYLES)}")
        if self.sensor_kind not in SENSORS:
            raise InputError(f"unknown sensor (--sensor) {self.sensor_kind!r}; expected one of {', '.join(SENSORS)}")
        self.clutter.check()


@dataclass
class SynthObject:
    """An object to render and annotate: BOP id, mesh in metres, symmetries."""

    obj_id: int
    mesh: Mesh
    info: ObjectInfo

    @cached_property
    def stable_poses(self) -> list[StablePose]:
        return stable_poses(self.mesh)


def _rng(seed: int, *keys: int | str) -> np.random.Generator:
    words = [seed] + [zlib.crc32(k.encode()) if isinstance(k, str) else int(k) for k in keys]
    return np.random.default_rng(np.random.SeedSequence(words))


def write_object_models(out_dir: str | Path, objects: list[SynthObject]) -> None:
    """Write the models folder; an existing one must describe the same objects."""
    info_path = Path(out_dir) / "models" / "models_info.json"
    new = {str(o.obj_id): o.info.to_bop() for o in objects}
    if info_path.is_file():
        import json

        old = json.loads(info_path.read_text())
        if set(old) != set(new) or any(abs(old[k]["diameter"] - new[k]["diameter"]) > 1e-3 for k in new):
            raise DatasetError("holds other objects than the ones asked for; choose another OUT_DIR", info_path)
        return
    write_models(out_dir, {o.obj_id: (o.mesh, o.info) for o in objects})


# Peak memory of rendering one frame, per pixel (the clutter style with the structured-light
# sensor, measured with /usr/bin/time at 320x240 and 1280x960: 175 and 622 MiB).
BYTES_PER_PIXEL = 400


def available_memory() -> int | None:
    """Bytes of memory available to new work (Linux's MemAvailable), None where unknown."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def check_memory(width: int, height: int, workers: int) -> None:
    """Refuse, before anything is written, an image size whose render buffers cannot fit in memory."""
    need = BYTES_PER_PIXEL * width * height * workers
    have = available_memory()
    if have is not None and need > have:
        raise InputError(f"an image of {width}x{height} (--width, --height) needs about {need / 2**30:.1f} GiB to render "
                         f"with {workers} worker(s) ({BYTES_PER_PIXEL} bytes per pixel each); {have / 2**30:.1f} GiB are "
                         f"available: give a smaller image or fewer --workers")


def generate(
    out_dir: str | Path,
    objects: list[SynthObject],
    scenes: int,
    frames_per_scene: int,
    seed: int,
    split: str = "train",
    config: SynthConfig | None = None,
    first_scene: int = 0,
    progress: bool = True,
    workers: int = 1,
    distractor_meshes: list[Mesh] | None = None,
) -> int:
    """Render ``scenes`` x ``frames_per_scene`` frames into ``out_dir/split`` (BOP layout).

    Frames already on disk are skipped (resume). Scenes are spread over ``workers``
    processes. ``distractor_meshes`` (metres; the clutter style only) appear unannotated
    beside the procedural things. Returns the number of frames written now.
    """
    from tqdm import tqdm

    config = config or SynthConfig()
    config.check()
    if not objects:
        raise InputError("no objects to render")
    if config.targets_per_scene > len(objects):
        raise InputError(f"asks for {config.targets_per_scene} targets per scene but there are only {len(objects)} "
                         "objects; each object is a target at most once per scene")
    check_memory(config.width, config.height, min(workers, scenes))
    out_dir = Path(out_dir)
    write_object_models(out_dir, objects)
    atomic.write_json(out_dir / "camera.json", {
        "cx": config.cx, "cy": config.cy, "fx": config.fx, "fy": config.fy,
        "width": config.width, "height": config.height, "depth_scale": config.depth_scale,
    })
    extra = list(distractor_meshes or [])
    jobs = [(out_dir, objects, split, scene_id, frames_per_scene, seed, config, extra) for scene_id in range(first_scene, first_scene + scenes)]
    written = 0
    with tqdm(total=scenes * frames_per_scene, desc=f"rendering {split}", unit="frame", disable=not progress) as bar:
        if workers <= 1 or len(jobs) <= 1:
            results = map(_render_scene, jobs)
            for done, new in results:
                written += new
                bar.update(done)
        else:
            import multiprocessing

            with multiprocessing.get_context("spawn").Pool(min(workers, len(jobs))) as pool:
                for done, new in pool.imap_unordered(_render_scene, jobs):
                    written += new
                    bar.update(done)
    return written


def _render_scene(job) -> tuple[int, int]:
    """Render the missing frames of one scene; returns (frames now present, frames written)."""
    out_dir, objects, split, scene_id, frames_per_scene, seed, config, extra = job
    writer = BopSceneWriter(out_dir, split, scene_id, rgb_ext=config.rgb_ext)
    todo = [i for i in range(frames_per_scene) if not writer.has_frame(i)]
    if todo:
        rng = _rng(seed, split, scene_id)
        try:
            scene = _clutter_scene(objects, config, rng, extra) if config.style == "clutter" else _Scene(*_scene(objects, config, rng))
        except InputError as exc:  # nothing of this scene is written yet
            raise InputError(f"{split} scene {scene_id}: {exc}") from None
        for im_id in todo:
            _frame(writer, im_id, scene, config, _rng(seed, split, scene_id, im_id))
    return frames_per_scene, len(todo)


@dataclass
class _Scene:
    """A laid-out scene: the things (annotated and not), the backdrop, where cameras look, and
    for the clutter style the wall that cameras must stay in front of (axis, signed position;
    the backdrop's last mesh)."""

    placed: list[Placed]
    backdrop: list[Placed]
    centre: np.ndarray = field(default_factory=lambda: np.zeros(2))
    wall: tuple[int, float] | None = None


def _clutter_scene(objects: list[SynthObject], config: SynthConfig, rng: np.random.Generator, extra: list[Mesh]) -> _Scene:
    c = config.clutter
    colours = [o.mesh.vertex_colors for o in objects if o.mesh.vertex_colors is not None and len(o.mesh.vertex_colors)]
    size, backdrop, wall = clutter.table_and_room(rng, c, colours)
    count = min(config.targets_per_scene, len(objects))
    chosen = [objects[i] for i in sorted(rng.choice(len(objects), count, replace=False))]
    total = max(int(rng.integers(c.items[0], c.items[1] + 1)), count)
    others = []
    if rng.random() < c.monitor_probability:
        others.append(clutter.Item(clutter.monitor(rng), poses=[StablePose(np.eye(3), 1.0)], mode="border"))
    while len(others) + count < total:
        if extra and rng.random() < 0.4:
            others.append(clutter.Item(extra[int(rng.integers(len(extra)))]))
        else:
            kind, mesh = everyday_thing(rng)
            if c.indoor_colours:
                mesh = recolour(mesh, rng, c.palette, colours)
            others.append(clutter.Item(mesh, mode="flat" if kind in FLAT else None))
    # Flat things (papers, boards, cables) go down first so that others may rest on them.
    flat = [o for o in others if o.mode == "flat"]
    items = flat + [clutter.Item(o.mesh, o.obj_id, o.stable_poses, required=True) for o in chosen]
    items += [o for o in others if o.mode != "flat"]
    centre = rng.uniform(-0.25, 0.25, 2) * np.asarray(size)
    field_ = clutter.HeightField(size, c.cell_m)
    placed = clutter.pile(items, field_, rng, c, centre, rng.uniform(*c.cluster_radius_m))
    for p in placed:
        p.glossy = float(rng.uniform(0.3, 1.0)) if rng.random() < config.glossy_probability else 0.0
    if c.ir_independent > 0:
        for p in placed + backdrop:
            if rng.random() < c.ir_independent:
                p.ir_reflectance = float(rng.uniform(*c.ir_reflectance))
    return _Scene(placed, backdrop, centre, wall)


def _scene(objects: list[SynthObject], config: SynthConfig, rng: np.random.Generator) -> tuple[list[Placed], list[Placed]]:
    count = min(config.targets_per_scene, len(objects))
    chosen = [objects[i] for i in sorted(rng.choice(len(objects), count, replace=False))]
    items = [(o.mesh, o.obj_id, o.stable_poses) for o in chosen]
    items += [(distractor(rng), 0, None) for _ in range(rng.integers(config.distractors // 2, config.distractors + 1))]
    area = 0.32 - 0.17 * config.occlusion  # tighter packing, more occlusion
    placed = layout_scene(items, rng, area_radius=area)
    backdrop = [Placed(table_mesh(rng), np.eye(4))]
    if rng.random() < config.wall_probability:
        backdrop.append(Placed(wall_mesh(rng, rng.uniform(0.45, 0.7), rng.uniform(0, 2 * np.pi)), np.eye(4)))
    return placed, backdrop


def _frame(writer: BopSceneWriter, im_id: int, scene: _Scene, config: SynthConfig, rng: np.random.Generator) -> None:
    placed = scene.placed
    low, high = config.elevation_deg
    low = high - (high - low) * (0.4 + 0.6 * config.occlusion)  # low views occlude more
    backdrop = scene.backdrop
    for _ in range(50):
        elevation = np.deg2rad(rng.uniform(low, high))
        azimuth = rng.uniform(0, 2 * np.pi)
        distance = rng.uniform(*config.distance_m)
        target = np.array([*(scene.centre + rng.uniform(-0.05, 0.05, 2)), 0.03])
        eye = target + distance * np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
        if scene.wall is None or np.sign(scene.wall[1]) * (scene.wall[1] - eye[scene.wall[0]]) > 0.1:
            break
    else:  # no view from the table's side of the wall: this frame goes without it
        backdrop = backdrop[:-1]
    T_world_cam = look_at(eye, target)
    clutter_style = config.style == "clutter"
    if clutter_style:  # light from anywhere above, of any strength, with a highlight on glossy things
        light = Lighting(direction_cam=np.array([rng.uniform(-1, 1), rng.uniform(-0.5, 1), rng.uniform(0.2, 1.0)]),
                         ambient=rng.uniform(0.15, 0.6), diffuse=rng.uniform(0.3, 1.0), specular=rng.uniform(0.2, 0.8),
                         shadows=config.clutter.cast_shadows)
    else:
        light = Lighting(
            direction_cam=np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.2, 0.9), 1.0]),
            ambient=rng.uniform(0.25, 0.5), diffuse=rng.uniform(0.5, 0.9),
        )
    K = config.K
    # A wall is one-sided scenery in the plain style: leave it out of views from behind it.
    everything = placed + [b for b in backdrop if clutter_style or _in_front(b, eye)]
    if config.sensor_kind == "structured-light":
        model = config.structured_light
        rendering = render(everything, K, config.width, config.height, T_world_cam, light, model.projector_cam(rng))
        depth, rgb = apply_structured_light(rendering, config.fx, rng, model)
    else:
        rendering = render(everything, K, config.width, config.height, T_world_cam, light)
        depth, rgb = apply_sensor(rendering.depth_m, rendering.normals_cam, rendering.rays_cam, rendering.rgb, rng, config.sensor)
    T_cam_world = invert(T_world_cam)
    instances, masks, infos = [], [], []
    for index, item in enumerate(placed):
        if item.obj_id == 0:
            continue
        visible = rendering.instance == index
        whole = full_mask(item, K, config.width, config.height, T_world_cam)
        visible &= whole  # guards against grazing-ray disagreements at silhouettes
        px_all, px_visib = int(whole.sum()), int(visible.sum())
        instances.append(GtInstance(item.obj_id, compose(T_cam_world, item.T_world_model), len(instances)))
        masks.append(visible)
        infos.append({
            "bbox_obj": _bbox(whole), "bbox_visib": _bbox(visible),
            "px_count_all": px_all, "px_count_valid": int((whole & (depth > 0)).sum()),
            "px_count_visib": px_visib, "visib_fract": px_visib / px_all if px_all else 0.0,
        })
    writer.add_frame(im_id, Camera(K, config.depth_scale), depth, rgb, instances, masks, infos)


def _in_front(item: Placed, eye: np.ndarray, margin: float = 0.05) -> bool:
    """Is the camera on the scene's side of a vertical backdrop (the table always passes)?"""
    centre = item.mesh.vertices.mean(axis=0)
    to_origin = -centre[:2]
    if np.linalg.norm(to_origin) < 1e-6:
        return True
    to_origin /= np.linalg.norm(to_origin)
    return float(np.dot(eye[:2] - centre[:2], to_origin)) > margin


def _bbox(mask: np.ndarray) -> list[int]:
    """BOP ``[x, y, width, height]`` of a mask, ``[-1, -1, -1, -1]`` when empty."""
    rows, cols = np.nonzero(mask)
    if len(rows) == 0:
        return [-1, -1, -1, -1]
    return [int(cols.min()), int(rows.min()), int(cols.max() - cols.min() + 1), int(rows.max() - rows.min() + 1)]

"""The colour of a synthetic frame path-traced with Blender's Cycles (optional; ours).

The ray caster (:mod:`pointvotenet.synth.render`) shades each point by one directional light,
an ambient term and a Blinn-Phong highlight. Cycles follows the light between surfaces: area
lights of any size give soft shadows, light bounces off the table and the wall onto the
things, and glossy surfaces reflect their surroundings. Only the colour comes from here; the
depth, the masks and the sensor's degradation stay the ray caster's, so that a frame's
geometry is the same with either renderer.

The lights of a frame, drawn from its own generator:

- a key area light from the ray caster's light direction, 2 m away, 0.2-1.5 m wide (hard to
  soft shadows), its strength from the ray caster's diffuse term;
- 0-2 more area lights anywhere above the table, each 0.2-1 of the key's strength and tinted
  from warm to cold white;
- a uniform grey sky from the ray caster's ambient term (the room's indirect light).

Materials are Blender's Principled BSDF with the vertex colours as albedo (read as sRGB) and
a roughness of 1 - 0.8 x glossiness (matte things 0.5-1). The linear image is exposed so that
its 99th percentile of luminance is 1, then encoded as sRGB; the sensor model then applies
the camera's exposure, white balance, gamma and noise as for the ray caster.

Needs ``bpy`` (Blender as a Python module, CPython 3.11, numpy < 2): ``pip install '.[cycles]'`` in
the source tree, or ``pip install bpy==5.0.1``.
"""
from __future__ import annotations

import os
import sys
import tempfile
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pointvotenet.errors import InputError
from pointvotenet.synth.render import Lighting, mesh_in_world, vertex_albedo
from pointvotenet.synth.scene import Placed

# Rec. 709 luminance of linear RGB.
_LUMINANCE = np.array([0.2126, 0.7152, 0.0722])


@dataclass
class CyclesSettings:
    """Path tracing per frame: ``samples`` per pixel, then Open Image Denoise when
    ``denoise``; ``threads`` CPU threads (1 suits one frame per worker process)."""

    samples: int = 16
    threads: int = 1
    denoise: bool = True


def require_bpy() -> None:
    """Raise a one-line :class:`InputError` when Blender's ``bpy`` module is not installed.

    Looked up, not imported: an imported ``bpy`` puts Blender's script folders on ``sys.path``,
    which spawned worker processes inherit, and there ``import bpy`` finds the wrong package.
    """
    import importlib.util

    try:
        found = importlib.util.find_spec("bpy") is not None
    except ValueError:  # a module of that name without a spec
        found = False
    if not found:
        raise InputError("--renderer cycles needs Blender's bpy module, which is not installed: "
                         "pip install '.[cycles]' in the source tree, or bpy==5.0.1 (CPython 3.11, numpy < 2)")


def srgb_to_linear(colour: np.ndarray) -> np.ndarray:
    c = np.clip(colour, 0.0, 1.0)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(colour: np.ndarray) -> np.ndarray:
    c = np.clip(colour, 0.0, 1.0)
    return np.where(c <= 0.0031308, 12.92 * c, 1.055 * c ** (1 / 2.4) - 0.055)


def render_colour(placed: list[Placed], K: np.ndarray, width: int, height: int, T_world_cam: np.ndarray,
                  lighting: Lighting, rng: np.random.Generator, settings: CyclesSettings) -> np.ndarray:
    """``(H, W, 3) float32`` display colour in [0, 1] of the scene, path-traced (module docstring).

    Args:
        placed: meshes with ``T_world_model`` (vertex colours, glossiness).
        K: ``(3, 3)`` intrinsics; ``width`` x ``height`` pixels.
        T_world_cam: camera pose (OpenCV axes: x right, y down, z forward).
        lighting: the ray caster's light of the frame (direction, diffuse and ambient terms).
        rng: the frame's generator for the lights and the roughness.
    """
    import bpy

    with _blender_quiet():
        bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    for index, item in enumerate(placed):
        _add_mesh(scene, index, item, rng)
    _add_camera(scene, K, width, height, T_world_cam)
    _add_lights(scene, T_world_cam, lighting, rng)
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = settings.samples
    scene.cycles.use_denoising = settings.denoise
    scene.render.threads_mode = "FIXED"
    scene.render.threads = settings.threads
    scene.render.resolution_x, scene.render.resolution_y = width, height
    scene.render.resolution_percentage = 100
    scene.render.image_settings.file_format = "OPEN_EXR"
    scene.render.image_settings.color_depth = "32"
    scene.view_settings.view_transform = "Standard"
    with tempfile.TemporaryDirectory() as folder:
        scene.render.filepath = str(Path(folder) / "colour.exr")
        with _blender_quiet():
            bpy.ops.render.render(write_still=True)
        image = bpy.data.images.load(scene.render.filepath)
        pixels = np.empty(width * height * 4, np.float32)
        image.pixels.foreach_get(pixels)
        bpy.data.images.remove(image)
    linear = pixels.reshape(height, width, 4)[::-1, :, :3]  # Blender's rows run bottom to top
    white = np.percentile(linear @ _LUMINANCE, 99.0)
    return linear_to_srgb(linear / max(float(white), 1e-6)).astype(np.float32)


@contextmanager
def _blender_quiet():
    """Blender's own lines (a line per tile and per file saved) go to /dev/null, not between
    the progress bar's: it writes them to file descriptor 1 from C."""
    sys.stdout.flush()
    saved = os.dup(1)
    with open(os.devnull, "w") as null:
        os.dup2(null.fileno(), 1)
        try:
            yield
        finally:
            os.dup2(saved, 1)
            os.close(saved)


def _add_mesh(scene, index: int, item: Placed, rng: np.random.Generator) -> None:
    import bpy

    placed_mesh = mesh_in_world(item)
    vertices, faces = placed_mesh.vertices, placed_mesh.faces
    colours = vertex_albedo(placed_mesh)
    mesh = bpy.data.meshes.new(f"mesh{index}")
    mesh.vertices.add(len(vertices))
    mesh.vertices.foreach_set("co", vertices.astype(np.float32).ravel())
    mesh.loops.add(3 * len(faces))
    mesh.loops.foreach_set("vertex_index", faces.astype(np.int32).ravel())
    mesh.polygons.add(len(faces))
    mesh.polygons.foreach_set("loop_start", np.arange(0, 3 * len(faces), 3, dtype=np.int32))
    mesh.update()
    attribute = mesh.color_attributes.new("albedo", "FLOAT_COLOR", "POINT")
    rgba = np.concatenate([srgb_to_linear(colours), np.ones((len(colours), 1))], axis=1)
    attribute.data.foreach_set("color", rgba.astype(np.float32).ravel())
    material = bpy.data.materials.new(f"material{index}")
    nodes = material.node_tree.nodes
    bsdf = nodes["Principled BSDF"]
    albedo = nodes.new("ShaderNodeAttribute")
    albedo.attribute_name = "albedo"
    material.node_tree.links.new(albedo.outputs["Color"], bsdf.inputs["Base Color"])
    roughness = 1.0 - 0.8 * item.glossy if item.glossy > 0 else rng.uniform(0.5, 1.0)
    bsdf.inputs["Roughness"].default_value = float(roughness)
    mesh.materials.append(material)
    scene.collection.objects.link(bpy.data.objects.new(f"thing{index}", mesh))


def _add_camera(scene, K: np.ndarray, width: int, height: int, T_world_cam: np.ndarray) -> None:
    import bpy
    from mathutils import Matrix

    camera = bpy.data.cameras.new("camera")
    camera.sensor_fit = "HORIZONTAL"
    camera.sensor_width = 36.0  # mm; the focal length below is in the same unit
    camera.lens = K[0, 0] * camera.sensor_width / width
    camera.shift_x = (width / 2 - K[0, 2]) / width  # shifts are in units of the larger side
    camera.shift_y = (K[1, 2] - height / 2) / width
    scene.render.pixel_aspect_x, scene.render.pixel_aspect_y = 1.0, K[0, 0] / K[1, 1]
    T_world_blender = np.array(T_world_cam, dtype=np.float64)
    T_world_blender[:3, :3] = T_world_blender[:3, :3] @ np.diag([1.0, -1.0, -1.0])  # y up, looking along -z
    holder = bpy.data.objects.new("camera", camera)
    holder.matrix_world = Matrix(T_world_blender.tolist())
    scene.collection.objects.link(holder)
    scene.camera = holder


def _area_light(scene, name: str, position: np.ndarray, towards: np.ndarray, size: float, watts: float,
                colour: tuple[float, float, float]) -> None:
    import bpy
    from mathutils import Vector

    light = bpy.data.lights.new(name, "AREA")
    light.size = float(size)
    light.energy = float(watts)
    light.color = colour
    holder = bpy.data.objects.new(name, light)
    holder.location = [float(x) for x in position]
    holder.rotation_mode = "QUATERNION"
    holder.rotation_quaternion = Vector([float(x) for x in towards - position]).to_track_quat("-Z", "Y")
    scene.collection.objects.link(holder)


def _add_lights(scene, T_world_cam: np.ndarray, lighting: Lighting, rng: np.random.Generator) -> None:
    import bpy

    direction = np.asarray(T_world_cam, np.float64)[:3, :3] @ np.asarray(lighting.direction_cam, np.float64)
    direction /= np.linalg.norm(direction)
    key_watts = 600.0 * lighting.diffuse
    origin = np.zeros(3)  # the table's centre
    _area_light(scene, "key", origin - 2.0 * direction, origin, rng.uniform(0.2, 1.5), key_watts, (1.0, 1.0, 1.0))
    for index in range(int(rng.integers(0, 3))):
        azimuth, elevation = rng.uniform(0, 2 * np.pi), rng.uniform(np.deg2rad(20), np.deg2rad(85))
        position = rng.uniform(1.0, 2.5) * np.array([np.cos(elevation) * np.cos(azimuth),
                                                     np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
        warmth = rng.uniform(-1.0, 1.0)  # warm (< 0) to cold (> 0) white
        tint = (1.0 - 0.15 * max(warmth, 0), 1.0 - 0.05 * abs(warmth), 1.0 - 0.25 * max(-warmth, 0))
        _area_light(scene, f"fill{index}", position, origin, rng.uniform(0.2, 1.0),
                    key_watts * rng.uniform(0.2, 1.0), tint)
    world = bpy.data.worlds.new("room")
    world.node_tree.nodes["Background"].inputs["Strength"].default_value = float(lighting.ambient)
    scene.world = world

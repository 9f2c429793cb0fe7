"""CPU ray casting of RGB-D frames with Open3D's ``RaycastingScene`` (no display needed)."""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from pointvotenet.geometry.transforms import apply, invert
from pointvotenet.synth.scene import Placed


@dataclass
class Rendering:
    """One ray-cast frame (noise-free).

    Attributes:
        depth_m: ``(H, W) float64`` depth along the optical axis, 0 where nothing was hit.
        rgb: ``(H, W, 3) float64`` shaded colour in [0, 1].
        instance: ``(H, W) int64`` index into the placed list of the visible mesh, -1 for none.
        normals_cam: ``(H, W, 3) float32`` unit surface normals facing the camera (0 for none).
        rays_cam: ``(H, W, 3) float32`` ray directions in the camera frame with z = 1.
        albedo: ``(H, W, 3) float32`` unshaded surface colour in [0, 1].
        glossy: ``(H, W) float32`` the glossiness of the visible mesh (0 = matte).
        projector_visible: ``(H, W) bool``, when a projector position was given: pixels whose
            surface point the projector lights (no other surface in between).
        ir_reflectance: ``(H, W) float32`` the visible mesh's infrared reflectance, NaN where it
            has none of its own (a sensor then takes the albedo's mean).
    """

    depth_m: np.ndarray
    rgb: np.ndarray
    instance: np.ndarray
    normals_cam: np.ndarray
    rays_cam: np.ndarray
    albedo: np.ndarray | None = None
    glossy: np.ndarray | None = None
    projector_visible: np.ndarray | None = None
    ir_reflectance: np.ndarray | None = None


@dataclass
class Lighting:
    """A directional light (camera frame, pointing from the light) plus ambient, with a gain;
    with ``shadows`` a surface the light cannot reach directly gets the ambient part only."""

    direction_cam: np.ndarray
    ambient: float = 0.35
    diffuse: float = 0.75
    gain: np.ndarray = field(default_factory=lambda: np.ones(3))
    specular: float = 0.0  # strength of the highlight on glossy meshes (Blinn-Phong, exponent 40)
    shadows: bool = False


def pixel_rays(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """``(H, W, 3) float32`` camera-frame ray directions through pixel centres, scaled to z = 1."""
    return _pixel_rays(tuple(np.asarray(K, dtype=np.float64).reshape(-1)), width, height)


@lru_cache(maxsize=8)
def _pixel_rays(K: tuple, width: int, height: int) -> np.ndarray:
    fx, _, cx, _, fy, cy = K[:6]
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    rays = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], axis=-1).astype(np.float32)
    rays.flags.writeable = False
    return rays


def _scene(meshes):
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    for mesh in meshes:
        scene.add_triangles(
            o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32))
        )
    return scene


def _cast(scene, origin: np.ndarray, directions: np.ndarray) -> dict[str, np.ndarray]:
    import open3d as o3d

    shape = directions.shape[:-1]
    rays = np.concatenate([np.broadcast_to(origin, directions.shape), directions], axis=-1).reshape(-1, 6)
    ans = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))
    out = {k: ans[k].numpy() for k in ("t_hit", "geometry_ids", "primitive_ids", "primitive_uvs", "primitive_normals")}
    return {k: v.reshape(shape + v.shape[1:]) for k, v in out.items()}


def render(placed: list[Placed], K: np.ndarray, width: int, height: int, T_world_cam: np.ndarray, lighting: Lighting,
           projector_cam: np.ndarray | None = None) -> Rendering:
    """Ray-cast depth, shaded vertex colours, instance ids and normals of a scene.

    Args:
        placed: meshes with ``T_world_model``.
        K: ``(3, 3)`` intrinsics; ``width`` x ``height`` pixels.
        T_world_cam: camera pose (OpenCV axes).
        lighting: light direction and strength.
        projector_cam: ``(3,)`` position of a structured-light projector in the camera frame;
            given, the rendering tells which pixels it lights (its shadows carry no depth).
    """
    world_meshes = [_in_world(p) for p in placed]
    scene = _scene(world_meshes)
    rays_cam = pixel_rays(K, width, height)
    hit = _cast(scene, T_world_cam[:3, 3], rays_cam @ T_world_cam[:3, :3].T)
    t = hit["t_hit"].astype(np.float64)
    found = np.isfinite(t)
    depth = np.where(found, t, 0.0)  # rays have z = 1 in the camera frame: t is the depth
    gid = np.where(found, hit["geometry_ids"].astype(np.int64), -1)
    # One table of every triangle's corner colours, indexed by (geometry, primitive); whole
    # images in float32 are faster than gathering the hit pixels.
    corner_colors = np.concatenate([
        (m.vertex_colors if m.vertex_colors is not None else np.full((len(m.vertices), 3), 0.7))[m.faces]
        for m in world_meshes
    ]).astype(np.float32)
    face_offset = np.cumsum([0] + [len(m.faces) for m in world_meshes])
    tri = corner_colors[np.where(found, face_offset[np.maximum(gid, 0)] + hit["primitive_ids"].astype(np.int64), 0)]
    u, v = hit["primitive_uvs"][..., 0:1], hit["primitive_uvs"][..., 1:2]
    albedo = tri[..., 0, :] + u * (tri[..., 1, :] - tri[..., 0, :]) + v * (tri[..., 2, :] - tri[..., 0, :])
    normals_cam = hit["primitive_normals"] @ T_world_cam[:3, :3].astype(np.float32)  # rows: R_cam_world @ n
    facing_away = np.einsum("hwc,hwc->hw", normals_cam, rays_cam) > 0
    normals_cam[facing_away] *= -1
    normals_cam[~found] = 0.0
    light = -np.asarray(lighting.direction_cam, dtype=np.float32)
    light /= np.linalg.norm(light)
    direct = np.clip(normals_cam @ light, 0.0, 1.0)
    points_cam = rays_cam * depth[..., None].astype(np.float32)  # the surface points, for the shadow rays
    if lighting.shadows:  # the diffuse part only: a glossy highlight is not shadowed
        facing = found & (direct > 0)
        direct[facing & ~_towards_light(scene, T_world_cam, points_cam, normals_cam, light, facing)] = 0.0
    shade = lighting.ambient + lighting.diffuse * direct
    glossy = np.array([p.glossy for p in placed] + [0.0], np.float32)[gid]
    rgb = albedo * shade[..., None]
    if lighting.specular > 0 and glossy.any():
        view = -rays_cam / np.linalg.norm(rays_cam, axis=-1, keepdims=True)
        half = view + light
        half /= np.linalg.norm(half, axis=-1, keepdims=True)
        highlight = np.clip(np.einsum("hwc,hwc->hw", normals_cam, half), 0.0, 1.0) ** 40
        rgb = rgb + (lighting.specular * glossy * highlight)[..., None]
    rgb = np.clip(rgb * np.asarray(lighting.gain, np.float32), 0.0, 1.0)
    rgb[~found] = 0.0
    albedo[~found] = 0.0
    lit = None
    if projector_cam is not None:
        lit = _lit_by(scene, T_world_cam, np.asarray(projector_cam, np.float64), points_cam, found)
    ir = np.array([np.nan if p.ir_reflectance is None else p.ir_reflectance for p in placed] + [np.nan], np.float32)[gid]
    return Rendering(depth, rgb, gid, normals_cam, rays_cam, albedo, glossy, lit, ir)


def _towards_light(scene, T_world_cam: np.ndarray, points_cam: np.ndarray, normals_cam: np.ndarray, light_cam: np.ndarray,
                   where: np.ndarray, offset_m: float = 0.002) -> np.ndarray:
    """``(H, W) bool``: surface points (``where``) from which a ray towards a directional light
    (``light_cam``, unit, towards it) leaves the scene without a hit; started ``offset_m`` off
    the surface so that it does not hit its own triangle."""
    free = np.zeros(where.shape, dtype=bool)
    R = T_world_cam[:3, :3]
    origins = (points_cam[where] + offset_m * normals_cam[where]).astype(np.float64) @ R.T + T_world_cam[:3, 3]
    directions = np.broadcast_to(R @ light_cam.astype(np.float64), origins.shape)
    free[where] = ~np.isfinite(_cast(scene, origins, directions)["t_hit"])
    return free


def _lit_by(scene, T_world_cam: np.ndarray, source_cam: np.ndarray, points_cam: np.ndarray, found: np.ndarray,
            tolerance_m: float = 0.002) -> np.ndarray:
    """``(H, W) bool``: surface points that a light at ``source_cam`` reaches unblocked."""
    lit = np.zeros(found.shape, dtype=bool)
    points = points_cam[found].astype(np.float64)
    direction = points - source_cam
    distance = np.linalg.norm(direction, axis=1)
    origin_world = T_world_cam[:3, :3] @ source_cam + T_world_cam[:3, 3]
    hit = _cast(scene, origin_world, (direction / distance[:, None]) @ T_world_cam[:3, :3].T)
    lit[found] = hit["t_hit"] >= distance - tolerance_m
    return lit


def full_mask(item: Placed, K: np.ndarray, width: int, height: int, T_world_cam: np.ndarray) -> np.ndarray:
    """``(H, W) bool``: pixels the mesh would cover if nothing occluded it.

    Only rays inside the projected bounding box of the mesh are cast.
    """
    mesh = _in_world(item)
    mask = np.zeros((height, width), dtype=bool)
    window = _window(apply(invert(T_world_cam), mesh.vertices), K, width, height, clip_behind=True)
    if window is None:
        return mask
    v0, v1, u0, u1 = window
    rays_cam = pixel_rays(K, width, height)[v0:v1, u0:u1]
    hit = _cast(_scene([mesh]), T_world_cam[:3, 3], rays_cam @ T_world_cam[:3, :3].T)
    mask[v0:v1, u0:u1] = np.isfinite(hit["t_hit"])
    return mask


class MeshDepth:
    """Depth images of one mesh alone in any pose, ray cast through the pixel centres.

    The mesh's ray-casting scene is built once, in the model frame; each pose casts only the
    rays inside the projected bounding box of the vertices (the renderings of BOP's VSD).
    """

    def __init__(self, mesh) -> None:
        self.vertices = mesh.vertices
        self._scene = _scene([mesh])

    def render(self, T_cam_model: np.ndarray, K: np.ndarray, width: int, height: int) -> np.ndarray:
        """``(H, W) float64`` depth along the optical axis (metres), 0 where the mesh is not."""
        depth = np.zeros((height, width))
        window = _window(apply(T_cam_model, self.vertices), K, width, height)
        if window is None:
            return depth
        v0, v1, u0, u1 = window
        rays_cam = pixel_rays(K, width, height)[v0:v1, u0:u1]
        R, t = T_cam_model[:3, :3], T_cam_model[:3, 3]
        # The rays in the model frame: a rotation keeps their z = 1 scale, so t_hit is the depth.
        t_hit = _cast(self._scene, -R.T @ t, rays_cam @ R)["t_hit"]
        depth[v0:v1, u0:u1] = np.where(np.isfinite(t_hit), t_hit, 0.0)
        return depth


def _window(points_cam: np.ndarray, K: np.ndarray, width: int, height: int,
            clip_behind: bool = False) -> tuple[int, int, int, int] | None:
    """``(v0, v1, u0, u1)``: the pixel window holding the projection of the points (None if empty).

    A mesh that reaches behind the camera has an unbounded projection: the whole image, or
    with ``clip_behind`` the window of its points in front (the generator's masks).
    """
    front = points_cam[:, 2] > 1e-3
    if not front.any():
        return None
    if not front.all() and not clip_behind:
        return 0, height, 0, width
    p = points_cam[front]
    u = K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2]
    v = K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]
    u0, u1 = max(int(np.floor(u.min())), 0), min(int(np.ceil(u.max())) + 1, width)
    v0, v1 = max(int(np.floor(v.min())), 0), min(int(np.ceil(v.max())) + 1, height)
    if u0 >= u1 or v0 >= v1:
        return None
    return v0, v1, u0, u1


def _in_world(item: Placed):
    from pointvotenet.io.mesh import Mesh

    return Mesh(apply(item.T_world_model, item.mesh.vertices), item.mesh.faces, item.mesh.vertex_colors)

"""Point clouds: back-projection of depth images, and PLY/PCD file I/O. Camera frame, metres."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pointvotenet import atomic
from pointvotenet.errors import InputError, MeshError
from pointvotenet.geometry.transforms import apply, invert, look_at, make_transform
from pointvotenet.io.mesh import _quiet_open3d, check_complete, pcd_header
from pointvotenet.io.units import scale_to_metres

CLOUD_SUFFIXES = (".ply", ".pcd", ".xyz", ".pts")
# A tabletop scene seen by an RGB-D camera lies within a few metres of it.
MAX_SCENE_M = 20.0
MIN_SCENE_M = 0.01


@dataclass
class PointCloud:
    """An (optionally coloured) point cloud.

    Attributes:
        points: ``(N, 3) float64`` metres, camera frame (x right, y down, z forward).
        colors: ``(N, 3) float64`` RGB in [0, 1], or None.
        pixels: ``(N, 2) int64`` (row, column) of the source pixel for clouds from depth images.
    """

    points: np.ndarray
    colors: np.ndarray | None = None
    pixels: np.ndarray | None = field(default=None, repr=False)

    def __len__(self) -> int:
        return len(self.points)

    def select(self, mask_or_index: np.ndarray) -> "PointCloud":
        """The sub-cloud at a boolean mask or an index array."""
        pick = lambda a: None if a is None else a[mask_or_index]  # noqa: E731
        return PointCloud(self.points[mask_or_index], pick(self.colors), pick(self.pixels))

    def within_depth(self, max_depth_m: float) -> "PointCloud":
        """The points at most ``max_depth_m`` metres in front of the camera (z, as a depth
        image measures it): a working range that leaves out the room behind a scene."""
        return self.select(self.points[:, 2] <= max_depth_m)


def as_cloud(points: "PointCloud | np.ndarray", colors: np.ndarray | None = None) -> PointCloud:
    """A :class:`PointCloud` from itself or from NumPy arrays.

    Args:
        points: a :class:`PointCloud`, or ``(N, 3)`` points in metres (camera frame).
        colors: with an array, optional ``(N, 3)`` RGB as uint8 or floats in [0, 1].
    """
    if isinstance(points, PointCloud):
        if colors is not None:
            raise InputError("give colours inside the PointCloud or as colors= with a points array, not both")
        return points
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3 or not np.issubdtype(pts.dtype, np.number):
        raise InputError(f"expected points as a numeric array of shape (N, 3), got {pts.dtype} {pts.shape}")
    rgb = None
    if colors is not None:
        c = np.asarray(colors)
        if c.shape != pts.shape or not np.issubdtype(c.dtype, np.number):
            raise InputError(f"expected colours as a numeric array of shape {pts.shape}, got {c.dtype} {c.shape}")
        rgb = c.astype(np.float64) / 255.0 if c.dtype == np.uint8 else c.astype(np.float64)
        if not np.all((rgb >= 0.0) & (rgb <= 1.0)):
            raise InputError("expected colours as uint8 or as floats in [0, 1]")
    return PointCloud(pts.astype(np.float64), rgb)


def intrinsics_matrix(K) -> np.ndarray:
    """``(3, 3)`` intrinsics from a matrix or from ``(fx, fy, cx, cy)`` in pixels."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape == (4,):
        fx, fy, cx, cy = K
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(f"expected intrinsics as a (3, 3) matrix or (fx, fy, cx, cy) with positive focal lengths, "
                         f"got {K.tolist()}")
    return K


def depth_to_cloud(
    depth_m: np.ndarray,
    K: np.ndarray,
    rgb: np.ndarray | None = None,
    source: str | Path = "depth image",
) -> PointCloud:
    """Back-project a depth image through a pinhole camera.

    A pixel (row v, column u) with depth z becomes ``x = (u - cx) z / fx``, ``y = (v - cy) z / fy``,
    ``z``, i.e. pixel centres at integer coordinates as in OpenCV and BOP. Pixels with a
    depth of 0, NaN or inf are dropped.

    Args:
        depth_m: ``(H, W)`` depth along the optical axis, metres.
        K: ``(3, 3)`` intrinsics ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` in pixels.
        rgb: optional ``(H, W, 3)`` uint8 (or float in [0, 1]) colour image registered to depth.
        source: the file it came from, for messages.

    Returns:
        :class:`PointCloud` with ``pixels`` set. Raises :class:`InputError` when no pixel is valid.
    """
    depth_m = np.asarray(depth_m)
    K = np.asarray(K, dtype=np.float64)
    if depth_m.ndim != 2:
        raise InputError(f"expected a depth image of shape (H, W), got {depth_m.shape}", source)
    if K.shape != (3, 3) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(f"expected intrinsics K (3, 3) with positive focal lengths, got {K.tolist()}", source)
    if rgb is not None and np.asarray(rgb).shape[:2] != depth_m.shape:
        raise InputError(f"colour image size {np.asarray(rgb).shape[:2]} does not match depth {depth_m.shape}", source)
    z = depth_m.astype(np.float64)
    valid = np.isfinite(z) & (z > 0)
    if not valid.any():
        raise InputError("depth image has no valid pixel (all zero, NaN or inf)", source)
    v, u = np.nonzero(valid)
    z = z[valid]  # the pixels in the same row-major order as nonzero's, by a mask (faster than a gather)
    points = back_project(u, v, z, K)
    colors = None
    if rgb is not None:
        rgb = np.asarray(rgb)
        colors = rgb[..., :3].reshape(-1, 3)[valid.reshape(-1)].astype(np.float64)
        if rgb.dtype == np.uint8:
            colors /= 255.0
    return PointCloud(points, colors, np.stack([v, u], axis=1).astype(np.int64))


def back_project(u: np.ndarray, v: np.ndarray, z: np.ndarray, K: np.ndarray) -> np.ndarray:
    """``(N, 3)`` camera-frame points of pixels (column ``u``, row ``v``) at depths ``z``
    (metres): the inverse of :func:`project`."""
    return np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=1)


def project(points_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pinhole projection of ``(N, 3)`` camera-frame points to ``(N, 2)`` float (column u, row v)."""
    points_cam = np.asarray(points_cam, dtype=np.float64)
    z = points_cam[:, 2]
    return np.stack([K[0, 0] * points_cam[:, 0] / z + K[0, 2], K[1, 1] * points_cam[:, 1] / z + K[1, 2]], axis=1)


def read_cloud(path: str | Path, units: str = "auto") -> PointCloud:
    """Read a PLY/PCD/XYZ point cloud (a mesh file's vertices count as points) into metres.

    Non-finite points are dropped; an empty result is an error. The points stay in the
    file's frame (see :func:`read_scene_cloud` for clouds not in the camera frame).
    """
    return _read_points(Path(path), units)[0]


def read_scene_cloud(path: str | Path, units: str = "auto", viewpoint: str | None = None) -> tuple[PointCloud, np.ndarray | None]:
    """Read a scene cloud and bring it into the frame of the camera that saw it.

    The camera is the one of ``viewpoint`` when given, else a PCD header's ``VIEWPOINT``
    when it is not the identity; otherwise the cloud already is in the camera frame (camera
    at the origin looking down +z).

    Args:
        viewpoint: ``"tx,ty,tz"`` (the camera there, looking at the cloud's centroid, its
            image "up" towards +z of the cloud frame) or ``"tx,ty,tz,qw,qx,qy,qz"`` (the
            camera pose as in PCD headers), in the cloud file's units.

    Returns:
        The cloud in the camera frame, and ``T_cloud_cam`` (metres), None when the file
        already was in the camera frame.
    """
    path = Path(path)
    cloud, scale = _read_points(path, units)
    if viewpoint is not None:
        values = _viewpoint_values(viewpoint, path)
    elif path.suffix.lower() == ".pcd":
        values = _pcd_viewpoint(path)
    else:
        values = None
    if values is None:
        return cloud, None
    position = np.asarray(values[:3]) * scale
    if len(values) == 3:
        centroid = cloud.points.mean(axis=0)
        if np.linalg.norm(centroid - position) < 1e-6:
            raise InputError("the viewpoint lies at the cloud's centroid; expected a camera position away from it", path)
        T_cloud_cam = look_at(position, centroid)
    else:
        from scipy.spatial.transform import Rotation

        qw, qx, qy, qz = values[3:]
        if abs(np.linalg.norm(values[3:]) - 1.0) > 1e-3:
            raise InputError(f"viewpoint quaternion (qw, qx, qy, qz) = {tuple(values[3:])} is not of unit length", path)
        T_cloud_cam = make_transform(Rotation.from_quat([qx, qy, qz, qw]).as_matrix(), position)
    points_cam = apply(invert(T_cloud_cam), cloud.points)
    if not (points_cam[:, 2] > 0).any():
        raise InputError("no point lies in front of the viewpoint's camera (+z); check the viewpoint", path)
    return PointCloud(points_cam, cloud.colors), T_cloud_cam


def read_point_arrays(path: Path, suffixes: tuple[str, ...], kind: str = "point cloud"
                      ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """A point file's ``(points, normals, colours)`` as Open3D reads them, in the file's units
    (None where it has none), after checking that it exists, is one of ``suffixes`` and was
    read whole (:func:`~pointvotenet.io.mesh.check_complete`). ``kind`` names it in errors."""
    import open3d as o3d

    if not path.is_file():
        raise MeshError(f"{kind} file not found", path)
    if path.suffix.lower() not in suffixes:
        raise MeshError(f"unsupported {kind} format {path.suffix!r}; expected one of {suffixes}", path)
    with _quiet_open3d():
        pcd = o3d.io.read_point_cloud(str(path))
    points = np.asarray(pcd.points, dtype=np.float64)
    check_complete(path, len(points))
    normals = np.asarray(pcd.normals, dtype=np.float64) if pcd.has_normals() else None
    colors = np.asarray(pcd.colors, dtype=np.float64) if pcd.has_colors() else None
    return points, normals, colors


def _read_points(path: Path, units: str) -> tuple[PointCloud, float]:
    """The cloud in metres in its file's frame, and the factor from file units to metres."""
    points, _, colors = read_point_arrays(path, CLOUD_SUFFIXES)
    finite = np.all(np.isfinite(points), axis=1)
    if not finite.any():
        raise MeshError("no finite points read; expected a non-empty point cloud", path)
    points = points[finite]
    colors = None if colors is None else colors[finite]
    extent = float(np.max(np.linalg.norm(points, axis=1)))
    scale = scale_to_metres(extent, units, path, MAX_SCENE_M, MIN_SCENE_M)
    return PointCloud(points * scale, colors), scale


def _viewpoint_values(text: str, path: Path) -> list[float]:
    try:
        values = [float(x) for x in text.split(",")]
    except ValueError:
        values = []
    if len(values) not in (3, 7) or not np.all(np.isfinite(values)):
        raise InputError(f"expected a viewpoint 'tx,ty,tz' or 'tx,ty,tz,qw,qx,qy,qz', got {text!r}", path)
    return values


def _pcd_viewpoint(path: Path) -> list[float] | None:
    """The header's ``VIEWPOINT tx ty tz qw qx qy qz``, None when absent or the identity."""
    words = pcd_header(path).get("VIEWPOINT")
    if words is None:
        return None
    try:
        values = [float(x) for x in words]
    except ValueError:
        values = []
    if len(values) != 7:
        raise InputError(f"expected 'VIEWPOINT tx ty tz qw qx qy qz' in the PCD header, got {' '.join(['VIEWPOINT', *words])!r}", path)
    return None if values == [0, 0, 0, 1, 0, 0, 0] else values


def write_cloud(cloud: PointCloud, path: str | Path, units: str = "m", T_cloud_cam: np.ndarray | None = None) -> None:
    """Write a cloud as binary PLY or PCD (by suffix), in metres or millimetres, atomically.

    ``T_cloud_cam`` (metres; PCD only) goes into the header's ``VIEWPOINT``, the pose of the
    camera that saw the cloud, as :func:`read_scene_cloud` reads it.
    """
    import open3d as o3d

    path = Path(path)
    if units not in ("m", "mm"):
        raise MeshError(f"units must be 'm' or 'mm', got {units!r}", path)
    if path.suffix.lower() not in (".ply", ".pcd"):
        raise MeshError(f"can write .ply or .pcd clouds, got {path.suffix!r}", path)
    if T_cloud_cam is not None and path.suffix.lower() != ".pcd":
        raise MeshError("a viewpoint can only be stored in a .pcd file", path)
    factor = 1000.0 if units == "mm" else 1.0
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.points * factor))
    if cloud.colors is not None:
        pcd.colors = o3d.utility.Vector3dVector(cloud.colors)
    with atomic.atomic_path(path) as tmp:
        with _quiet_open3d():
            if not o3d.io.write_point_cloud(str(tmp), pcd, write_ascii=False):
                raise MeshError("could not write the point cloud", path)
        if T_cloud_cam is not None:
            from scipy.spatial.transform import Rotation

            qx, qy, qz, qw = Rotation.from_matrix(np.asarray(T_cloud_cam)[:3, :3]).as_quat()
            tx, ty, tz = np.asarray(T_cloud_cam)[:3, 3] * factor
            data = Path(tmp).read_bytes()
            start = data.index(b"VIEWPOINT")
            end = data.index(b"\n", start)
            line = ("VIEWPOINT " + " ".join(repr(float(v)) for v in (tx, ty, tz, qw, qx, qy, qz))).encode()
            Path(tmp).write_bytes(data[:start] + line + data[end:])

"""Objects given as scans: a point cloud without faces made into a mesh.

Open3D's screened Poisson reconstruction (Kazhdan & Hoppe 2013) fits an indicator function to
the oriented points and extracts its zero level set, a closed surface, with the points'
colours interpolated onto its vertices. Where the scan leaves a part open, Poisson can close it
with a balloon far from every point: the surface farther than a few point spacings from the
scan is cut away (the report says how much). Points without normals get them from their
neighbours (a plane fitted to the 30 nearest within four point spacings), oriented
consistently over the cloud and then outwards from its centre. The octree depth grows with the
number of points (about one cell per point on the surface): a sparse cloud gives a smooth
coarse surface instead of a bumpy one.

The report says how far the surface lies from the points (from samples of the surface to the
nearest point) and how far the points lie from the surface (large where the surface missed a
thin part).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from pointvotenet.errors import MeshError
from pointvotenet.io.cloud import read_point_arrays
from pointvotenet.io.mesh import MAX_OBJECT_M, MIN_OBJECT_M, Mesh, _quiet_open3d, sample_surface
from pointvotenet.io.units import scale_to_metres

# File kinds a scan may come in (a PLY of vertices only, a PCD, an XYZ list).
SCAN_SUFFIXES = (".ply", ".pcd", ".xyz", ".xyzn", ".xyzrgb", ".pts")
# Fewer points than this cannot describe a surface worth training on.
MIN_SCAN_POINTS = 300
# The reconstructed surface is kept within this many median point spacings of the scan (or
# this share of its box diagonal, when larger).
TRIM_SPACINGS = 4.0
TRIM_DIAGONAL = 0.02
# Surface samples for the reconstruction's distance report.
REPORT_SAMPLES = 20000


@dataclass
class Reconstruction:
    """A scan's reconstructed mesh and how well it fits the points (metres)."""

    mesh: Mesh
    points: int
    had_normals: bool
    depth: int
    surface_to_points_mean_m: float
    surface_to_points_p95_m: float
    points_to_surface_p95_m: float
    closed: bool
    trimmed_fraction: float

    def summary(self) -> str:
        mm = 1000.0
        return (f"a point cloud without faces ({self.points} points, {'with' if self.had_normals else 'without'} "
                f"normals): reconstructed a {'closed ' if self.closed else ''}surface by screened Poisson "
                f"(depth {self.depth}), {len(self.mesh.faces)} faces"
                + (f", {100 * self.trimmed_fraction:.1f} % of its vertices cut away far from every point"
                   if self.trimmed_fraction else "")
                + f"; it lies {self.surface_to_points_mean_m * mm:.2f} mm "
                f"from the points on average ({self.surface_to_points_p95_m * mm:.2f} mm at the 95th percentile), and "
                f"95 % of the points lie within {self.points_to_surface_p95_m * mm:.2f} mm of it")


def read_scan(path: str | Path, units: str = "auto") -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """A scan file's points (metres), normals and colours (None where it has none)."""
    path = Path(path)
    points, normals, colors = read_point_arrays(path, SCAN_SUFFIXES, "scan")
    if len(points) == 0 or not np.all(np.isfinite(points)):
        raise MeshError("no points, or points that are not finite; expected a point cloud of the object", path)
    diagonal = float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))
    scale = scale_to_metres(diagonal, units, path, MAX_OBJECT_M, MIN_OBJECT_M)
    return points * scale, normals, colors


def mesh_from_scan(points: np.ndarray, normals: np.ndarray | None = None, colors: np.ndarray | None = None,
                   source: str | Path | None = None, seed: int = 0) -> Reconstruction:
    """A watertight mesh of the object a point cloud samples (metres in, metres out).

    Raises:
        MeshError: fewer than :data:`MIN_SCAN_POINTS` points (naming how many are needed), or a
            reconstruction that gave no surface.
    """
    import open3d as o3d

    points = np.asarray(points, dtype=np.float64)
    if len(points) < MIN_SCAN_POINTS:
        raise MeshError(f"holds {len(points)} points and no faces: too sparse to reconstruct a surface from; "
                        f"a scan needs at least {MIN_SCAN_POINTS} points", source)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    if colors is not None:
        cloud.colors = o3d.utility.Vector3dVector(np.clip(colors, 0.0, 1.0))
    tree = cKDTree(points)  # spacing, the cut and the report
    spacing = float(np.median(tree.query(points, k=2)[0][:, 1]))
    if normals is not None and np.all(np.isfinite(normals)) and (np.linalg.norm(normals, axis=1) > 0.5).all():
        cloud.normals = o3d.utility.Vector3dVector(normals)
    else:
        normals = None
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=4.0 * spacing, max_nn=30))
        cloud.orient_normals_consistent_tangent_plane(15)
        n = np.asarray(cloud.normals)
        if np.mean(np.sum(n * (points - points.mean(axis=0)), axis=1)) < 0:  # inwards: turn them all
            cloud.normals = o3d.utility.Vector3dVector(-n)
    depth = int(np.clip(np.ceil(np.log2(np.sqrt(len(points)))), 5, 9))
    with _quiet_open3d():
        built, _ = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(cloud, depth=depth)
    # Poisson closes what the scan left open, at times with a balloon far from every point:
    # the surface farther than a few point spacings from the scan is cut away.
    reach = max(TRIM_SPACINGS * spacing, TRIM_DIAGONAL * float(np.linalg.norm(np.ptp(points, axis=0))))
    far = tree.query(np.asarray(built.vertices))[0] > reach
    trimmed = float(far.mean())
    if far.any():
        built.remove_vertices_by_mask(far)
    built.remove_degenerate_triangles()
    built.remove_unreferenced_vertices()
    vertices = np.asarray(built.vertices, dtype=np.float64)
    faces = np.asarray(built.triangles, dtype=np.int64).reshape(-1, 3)
    if len(faces) == 0:
        raise MeshError("the surface reconstruction gave no faces: the points may not sample a surface", source)
    vertex_colors = np.clip(np.asarray(built.vertex_colors, dtype=np.float64), 0, 1) if built.has_vertex_colors() else None
    mesh = Mesh(vertices, faces, vertex_colors)
    samples = sample_surface(mesh, REPORT_SAMPLES, np.random.default_rng(seed))[0]
    to_points = tree.query(samples)[0]
    to_surface = cKDTree(samples).query(points)[0]
    return Reconstruction(mesh, len(points), normals is not None, depth, float(to_points.mean()),
                          float(np.percentile(to_points, 95)), float(np.percentile(to_surface, 95)),
                          bool(built.is_edge_manifold(allow_boundary_edges=False)), trimmed)

"""Object meshes: reading (PLY/OBJ/STL via Open3D), writing, and surface sampling. Metres."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pointvotenet import atomic
from pointvotenet.errors import MeshError
from pointvotenet.io.units import scale_to_metres

MESH_SUFFIXES = (".ply", ".obj", ".stl", ".off", ".gltf", ".glb")
# An object of this tool is a few cm to a metre or so.
MAX_OBJECT_M = 5.0
MIN_OBJECT_M = 0.002


@dataclass
class Mesh:
    """A triangle mesh in the model frame.

    Attributes:
        vertices: ``(V, 3) float64`` metres.
        faces: ``(F, 3) int64`` vertex indices (may be empty for a point-only model).
        vertex_colors: ``(V, 3) float64`` RGB in [0, 1], or None.
    """

    vertices: np.ndarray
    faces: np.ndarray
    vertex_colors: np.ndarray | None = None

    @property
    def diagonal(self) -> float:
        """Bounding-box diagonal in metres."""
        return float(np.linalg.norm(self.vertices.max(axis=0) - self.vertices.min(axis=0)))

    def face_normals(self) -> np.ndarray:
        """``(F, 3)`` unit face normals (counter-clockwise winding is outward)."""
        v = self.vertices[self.faces]
        n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-20)

    def face_areas(self) -> np.ndarray:
        """``(F,)`` triangle areas in square metres."""
        v = self.vertices[self.faces]
        return 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)


def read_mesh(path: str | Path, units: str = "auto", require_faces: bool = True) -> Mesh:
    """Read a mesh file and convert it to metres.

    Args:
        path: a PLY, OBJ, STL (or OFF/glTF) file.
        units: ``"mm"``, ``"m"`` or ``"auto"`` (guess from the extent, warn when mm).
        require_faces: raise :class:`MeshError` when the file holds no triangles.
    """
    import open3d as o3d

    path = Path(path)
    if not path.is_file():
        raise MeshError("mesh file not found", path)
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise MeshError(f"unsupported mesh format {path.suffix!r}; expected one of {MESH_SUFFIXES}", path)
    with _quiet_open3d():
        mesh = o3d.io.read_triangle_mesh(str(path))
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.triangles, dtype=np.int64).reshape(-1, 3)
    if len(vertices) == 0:
        raise MeshError("no vertices read; expected a valid mesh file", path)
    check_complete(path, len(vertices), len(faces))
    if not np.all(np.isfinite(vertices)):
        raise MeshError("vertices contain NaN or inf", path)
    if require_faces and len(faces) == 0:
        raise MeshError("the mesh has no faces; expected a triangle mesh", path)
    colors = np.asarray(mesh.vertex_colors, dtype=np.float64) if mesh.has_vertex_colors() else None
    diagonal = float(np.linalg.norm(vertices.max(axis=0) - vertices.min(axis=0)))
    scale = scale_to_metres(diagonal, units, path, MAX_OBJECT_M, MIN_OBJECT_M)
    return Mesh(vertices * scale, faces, colors)


def write_mesh(mesh: Mesh, path: str | Path, units: str = "m") -> None:
    """Write a mesh (binary PLY/OBJ/STL by suffix), in metres or millimetres, atomically."""
    import open3d as o3d

    if units not in ("m", "mm"):
        raise MeshError(f"units must be 'm' or 'mm', got {units!r}", path)
    scale = 1000.0 if units == "mm" else 1.0
    o3d_mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(mesh.vertices * scale), o3d.utility.Vector3iVector(mesh.faces.astype(np.int32))
    )
    if mesh.vertex_colors is not None:
        o3d_mesh.vertex_colors = o3d.utility.Vector3dVector(mesh.vertex_colors)
    o3d_mesh.compute_vertex_normals()
    with atomic.atomic_path(path) as tmp, _quiet_open3d():
        if not o3d.io.write_triangle_mesh(str(tmp), o3d_mesh, write_ascii=False):
            raise MeshError("could not write the mesh", path)


def sample_surface(mesh: Mesh, count: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Area-uniform random points on the mesh surface.

    Returns:
        points ``(count, 3)`` metres, outward normals ``(count, 3)`` (face normals), and
        colours ``(count, 3)`` interpolated from the vertex colours (or None).
    """
    if len(mesh.faces) == 0:
        raise MeshError("surface sampling needs faces; the mesh has none")
    areas = mesh.face_areas()
    face = rng.choice(len(areas), size=count, p=areas / areas.sum())
    u, v = rng.random(count), rng.random(count)
    over = u + v > 1
    u[over], v[over] = 1 - u[over], 1 - v[over]
    bary = np.stack([1 - u - v, u, v], axis=1)
    tri = mesh.faces[face]
    points = np.einsum("nk,nkd->nd", bary, mesh.vertices[tri])
    normals = mesh.face_normals()[face]
    colors = None
    if mesh.vertex_colors is not None:
        colors = np.einsum("nk,nkd->nd", bary, mesh.vertex_colors[tri])
    return points, normals, colors


class _quiet_open3d:
    """Silence Open3D's own console warnings; we raise our own errors instead."""

    def __enter__(self):
        import open3d as o3d

        self._level = o3d.utility.VerbosityLevel
        o3d.utility.set_verbosity_level(self._level.Error)
        return self

    def __exit__(self, *exc):
        import open3d as o3d

        o3d.utility.set_verbosity_level(self._level.Warning)
        return False


_PLY_SIZES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
              "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8}


def check_complete(path: Path, vertices_read: int, faces_read: int | None = None) -> None:
    """Refuse a PLY or PCD file that was read only in part (Open3D reads what it can in silence).

    A binary PLY shorter than its header's elements need is truncated (Open3D fills the rest
    with zeros); fewer vertices or faces read than the header declares means the reader stopped
    at a row it could not parse (an ASCII ``inf``, a cut line). Other formats pass unchecked.

    Raises:
        MeshError: naming the file, what the header declares and what is there.
    """
    suffix = path.suffix.lower()
    if suffix == ".ply":
        header, elements = _ply_header(path)
        if header is None:
            return
        declared = {name: count for name, count, _ in elements}
        if header["format"] != "ascii":
            need = header["length"]
            for name, count, props in elements:
                # A list holds at least 3 entries (a triangle) after its count.
                stride = sum(_PLY_SIZES.get(t, 0) if kind == "scalar" else _PLY_SIZES.get(t[0], 0) + 3 * _PLY_SIZES.get(t[1], 0)
                             for kind, t in props)
                need += count * stride
            size = path.stat().st_size
            if size < need:
                raise MeshError(f"truncated: its header declares {declared.get('vertex', 0)} vertices and "
                                f"{declared.get('face', 0)} faces, which need at least {need} bytes; the file has {size}", path)
        if header["format"] == "ascii" and elements and elements[0][0] == "vertex":
            _check_ascii_vertices(path, header["length"], elements[0][1], len(elements[0][2]))
        if vertices_read < declared.get("vertex", 0):
            raise MeshError(f"read {vertices_read} of the {declared['vertex']} vertices its header declares: "
                            "truncated, or a value that is not a number (such as inf)", path)
        if faces_read is not None and faces_read < declared.get("face", 0):
            raise MeshError(f"read {faces_read} of the {declared['face']} faces its header declares: truncated or unparsable", path)
    elif suffix == ".pcd":
        fields, body = _pcd_header_and_body(path)
        words = fields.get("POINTS", [])
        declared = int(words[0]) if len(words) == 1 and words[0].isdigit() else None
        if declared is None:
            return
        if vertices_read < declared:
            raise MeshError(f"read {vertices_read} of the {declared} points its header declares: truncated or unparsable", path)
        _check_pcd_body(path, fields, body, declared)


def _check_pcd_body(path: Path, fields: dict[str, list[str]], body: int, declared: int) -> None:
    """The body holds the ``declared`` points: as many ASCII rows of numbers (Open3D makes up
    the missing ones), or enough bytes for them in a binary file."""
    data = (fields.get("DATA") or [""])[0].lower()
    counts = [int(c) for c in fields.get("COUNT", []) if c.isdigit()] or [1] * len(fields.get("FIELDS", []))
    if data == "ascii":
        with open(path, "rb") as handle:
            handle.seek(body)
            rows = sum(1 for line in handle if line.strip())
        if rows < declared:
            raise MeshError(f"its header declares {declared} points but the body holds {rows} rows: truncated", path)
    elif data == "binary":
        sizes = [int(s) for s in fields.get("SIZE", []) if s.isdigit()]
        if len(sizes) == len(counts) and sizes:
            need = body + declared * sum(s * c for s, c in zip(sizes, counts))
            size = path.stat().st_size
            if size < need:
                raise MeshError(f"truncated: its header declares {declared} points, which need {need} bytes; "
                                f"the file has {size}", path)


def _check_ascii_vertices(path: Path, offset: int, count: int, columns: int) -> None:
    """Every one of the ``count`` vertex rows of an ASCII PLY holds ``columns`` finite numbers
    (Open3D stops at the first row it cannot parse and leaves zeros behind it)."""
    with open(path, "rb") as handle:
        handle.seek(offset)
        for row in range(count):
            words = handle.readline().split()
            try:
                values = [float(w) for w in words]
            except ValueError:
                values = []
            if len(values) < columns or not np.all(np.isfinite(values)):
                raise MeshError(f"vertex row {row + 1} of {count} is not {columns} finite numbers "
                                f"({b' '.join(words).decode(errors='replace')[:60]!r}): truncated or unparsable", path)


def _ply_header(path: Path):
    """``({"format", "length"}, [(element, count, [(kind, type)])])``, or (None, []) when not a PLY header."""
    elements: list = []
    fmt = None
    length = 0
    with open(path, "rb") as handle:
        first = handle.readline()
        length += len(first)
        if first.strip() != b"ply":
            return None, []
        for raw in handle:
            length += len(raw)
            words = raw.decode("ascii", errors="replace").split()
            if not words:
                continue
            if words[0] == "format" and len(words) > 1:
                fmt = words[1]
            elif words[0] == "element" and len(words) == 3 and words[2].isdigit():
                elements.append((words[1], int(words[2]), []))
            elif words[0] == "property" and elements:
                if words[1] == "list" and len(words) >= 5:
                    elements[-1][2].append(("list", (words[2], words[3])))
                elif len(words) >= 3:
                    elements[-1][2].append(("scalar", words[1]))
            elif words[0] == "end_header":
                return {"format": fmt, "length": length}, elements
            if length > 1 << 20:
                break
    return None, []


def pcd_header(path: Path) -> dict[str, list[str]]:
    """A PCD file's header fields up to ``DATA``: upper-case name to its words (comments skipped)."""
    return _pcd_header_and_body(path)[0]


def _pcd_header_and_body(path: Path) -> tuple[dict[str, list[str]], int]:
    """The header fields, ``DATA`` included, and the byte offset where the body starts."""
    fields: dict[str, list[str]] = {}
    offset = 0
    with open(path, "rb") as handle:
        for raw in handle:
            offset += len(raw)
            words = raw.decode("ascii", errors="replace").split()
            if not words or words[0].startswith("#"):
                continue
            fields.setdefault(words[0].upper(), words[1:])
            if words[0].upper() == "DATA" or offset > 1 << 20:
                break
    return fields, offset

"""BOP datasets (LINEMOD, Occlusion-LINEMOD, T-LESS, YCB-V as the BOP benchmark ships them).

Layout (https://github.com/thodan/bop_toolkit/blob/master/docs/bop_datasets_format.md)::

    DATASET/models/models_info.json, obj_NNNNNN.ply        (millimetres)
    DATASET/<split>/<scene:06d>/scene_camera.json           cam_K, depth_scale
                                scene_gt.json               cam_R_m2c, cam_t_m2c (mm), obj_id
                                scene_gt_info.json          optional: visib_fract, bboxes
                                depth/<im:06d>.png          uint16, depth_mm = value * depth_scale
                                rgb/<im:06d>.png|jpg
                                mask_visib/<im:06d>_<gt:06d>.png   optional

The reader converts millimetres to metres as data leaves it; the writer converts back. Frames
are read lazily: a :class:`Frame` holds paths and annotations, its images load on demand.
"""
from __future__ import annotations

import json
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from pointvotenet import atomic
from pointvotenet.errors import DatasetError, ImageError
from pointvotenet.geometry.symmetry import symmetry_transforms
from pointvotenet.geometry.transforms import make_transform
from pointvotenet.io.cloud import PointCloud, depth_to_cloud
from pointvotenet.io.images import image_size, read_depth_raw, read_mask, read_rgb, write_image
from pointvotenet.io.mesh import Mesh, read_mesh, write_mesh

MM = 1e-3
_SCENE_RE = re.compile(r"^\d{6}$")


@dataclass
class ObjectInfo:
    """One entry of ``models_info.json``, in metres.

    Attributes:
        obj_id: BOP object id.
        diameter_m: largest distance between two model points.
        min_m, size_m: ``(3,)`` bounding box corner and size in the model frame.
        symmetries_discrete: ``(4, 4)`` model-frame transforms, translation in metres.
        symmetries_continuous: ``(axis (3,), offset (3,) metres)`` pairs.
    """

    obj_id: int
    diameter_m: float
    min_m: np.ndarray
    size_m: np.ndarray
    symmetries_discrete: list[np.ndarray] = field(default_factory=list)
    symmetries_continuous: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)

    @property
    def diagonal_m(self) -> float:
        """Bounding-box diagonal (the paper's sphere radius is 0.6 x this)."""
        return float(np.linalg.norm(self.size_m))

    @property
    def symmetric(self) -> bool:
        return bool(self.symmetries_discrete or self.symmetries_continuous)

    def symmetry_transforms(self, continuous_step_deg: float = 5.0) -> np.ndarray:
        """``(S, 4, 4)`` symmetry transforms, identity first (see :mod:`pointvotenet.geometry.symmetry`)."""
        return symmetry_transforms(self.symmetries_discrete, self.symmetries_continuous, continuous_step_deg)

    @staticmethod
    def from_mesh(obj_id: int, mesh: Mesh, symmetries_discrete=(), symmetries_continuous=()) -> "ObjectInfo":
        """Bounding box and diameter of a mesh (diameter from its convex hull, exact)."""
        from scipy.spatial import ConvexHull, distance

        v = mesh.vertices
        hull = v[ConvexHull(v).vertices] if len(v) > 4 else v
        diameter = float(distance.pdist(hull).max())
        lo, hi = v.min(axis=0), v.max(axis=0)
        return ObjectInfo(obj_id, diameter, lo, hi - lo, list(symmetries_discrete), list(symmetries_continuous))

    def to_bop(self) -> dict[str, Any]:
        """The ``models_info.json`` entry, in millimetres."""
        out: dict[str, Any] = {"diameter": self.diameter_m / MM}
        for i, axis in enumerate("xyz"):
            out[f"min_{axis}"] = float(self.min_m[i] / MM)
            out[f"size_{axis}"] = float(self.size_m[i] / MM)
        if self.symmetries_discrete:
            out["symmetries_discrete"] = [_T_to_bop(T) for T in self.symmetries_discrete]
        if self.symmetries_continuous:
            out["symmetries_continuous"] = [
                {"axis": [float(a) for a in axis], "offset": [float(o / MM) for o in offset]}
                for axis, offset in self.symmetries_continuous
            ]
        return out


@dataclass
class Camera:
    """Pinhole intrinsics of one frame.

    Attributes:
        K: ``(3, 3) float64`` in pixels.
        depth_scale: millimetres per raw depth unit (BOP ``depth_scale``).
    """

    K: np.ndarray
    depth_scale: float = 1.0


@dataclass
class GtInstance:
    """One annotated object instance.

    Attributes:
        obj_id: BOP object id.
        T_cam_model: ``(4, 4) float64`` model-to-camera transform, metres.
        gt_index: position in the frame's ``scene_gt`` list (names the ``mask_visib`` file).
        visib_fract: visible fraction from ``scene_gt_info.json``, or None.
    """

    obj_id: int
    T_cam_model: np.ndarray
    gt_index: int = 0
    visib_fract: float | None = None


@dataclass
class Frame:
    """One RGB-D frame of a BOP scene, with lazy image access."""

    split: str
    scene_id: int
    im_id: int
    camera: Camera
    instances: list[GtInstance]
    scene_dir: Path
    image_size: tuple[int, int] | None = None  # (width, height) from the dataset's camera.json

    @property
    def depth_path(self) -> Path:
        return self.scene_dir / "depth" / f"{self.im_id:06d}.png"

    @property
    def rgb_path(self) -> Path | None:
        """The colour image (PNG or JPEG), or None when the frame has none."""
        for ext in (".png", ".jpg", ".jpeg", ".tif"):
            for folder in ("rgb", "gray"):
                path = self.scene_dir / folder / f"{self.im_id:06d}{ext}"
                if path.is_file():
                    return path
        return None

    def mask_visib_path(self, gt_index: int) -> Path:
        return self.scene_dir / "mask_visib" / f"{self.im_id:06d}_{gt_index:06d}.png"

    def depth_m(self) -> np.ndarray:
        """``(H, W) float64`` depth in metres; 0 where the sensor gave none."""
        depth = read_depth_raw(self.depth_path) * self.camera.depth_scale * MM
        self._check_size(depth.shape, self.depth_path)
        return depth

    def rgb(self) -> np.ndarray | None:
        """``(H, W, 3) uint8`` colour image, or None when absent."""
        path = self.rgb_path
        if path is None:
            return None
        image = read_rgb(path)
        self._check_size(image.shape[:2], path)
        return image

    def mask_visib(self, gt_index: int) -> np.ndarray | None:
        """``(H, W) bool`` visible mask of instance ``gt_index``, or None when not provided."""
        path = self.mask_visib_path(gt_index)
        return read_mask(path) if path.is_file() else None

    def cloud(self, with_rgb: bool = True, depth_m: np.ndarray | None = None) -> PointCloud:
        """The frame as a camera-frame point cloud in metres (invalid pixels dropped).

        ``depth_m``: this frame's depth image when the caller has already read it.
        """
        depth = self.depth_m() if depth_m is None else depth_m
        rgb = self.rgb() if with_rgb else None
        if rgb is not None and rgb.shape[:2] != depth.shape:
            raise ImageError(f"colour image is {rgb.shape[1]}x{rgb.shape[0]} but depth is {depth.shape[1]}x{depth.shape[0]}", self.rgb_path)
        return depth_to_cloud(depth, self.camera.K, rgb, source=self.depth_path)

    def require_rgb(self) -> None:
        """Refuse a frame without a colour image, naming it (for a run trained on colour)."""
        if self.rgb_path is None:
            raise ImageError("no colour image for this frame, and the run was trained with colour (RGB); "
                             "expected rgb/ beside depth/", self.scene_dir / "rgb" / f"{self.im_id:06d}.png")

    def check_images(self, need_rgb: bool = False) -> None:
        """Check the image sizes from their headers (cheap): depth and colour agree with each
        other, with the dataset's camera.json and with cam_K; with ``need_rgb`` (a run trained
        on colour) the colour image is there. Commands call it on every chosen frame before
        the work starts."""
        width, height = image_size(self.depth_path)
        self._check_size((height, width), self.depth_path)
        if need_rgb:
            self.require_rgb()
        rgb_path = self.rgb_path
        if rgb_path is not None:
            w, h = image_size(rgb_path)
            if (w, h) != (width, height):
                raise ImageError(f"colour image is {w}x{h} but depth is {width}x{height}", rgb_path)

    def _check_size(self, shape: tuple[int, ...], path: Path) -> None:
        height, width = shape[:2]
        if self.image_size is not None and (width, height) != tuple(self.image_size):
            raise ImageError(f"image is {width}x{height} but the dataset's camera.json says "
                             f"{self.image_size[0]}x{self.image_size[1]}", path)
        cx, cy = self.camera.K[0, 2], self.camera.K[1, 2]
        if not (0 < cx < width and 0 < cy < height):
            raise ImageError(
                f"image is {width}x{height} but the intrinsics put the principal point at ({cx:.1f}, {cy:.1f}); "
                "expected an image matching cam_K",
                path,
            )


class BopDataset:
    """Lazy reader of a BOP dataset folder; everything comes out in metres.

    Args:
        root: the dataset folder (holding ``models/`` and split folders).
        models_dir: name of the models folder (``models``, ``models_eval``, ``models_cad``).
    """

    def __init__(self, root: str | Path, models_dir: str = "models"):
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError("dataset folder not found; expected a BOP dataset folder", self.root)
        self.models_dir = self.root / models_dir
        self._scene_cache: dict[tuple[str, int], tuple[dict, dict, dict | None]] = {}

    @cached_property
    def image_size(self) -> tuple[int, int] | None:
        """``(width, height)`` from the dataset's ``camera.json``, None when it has none (or no size)."""
        path = self.root / "camera.json"
        if not path.is_file():
            return None
        data = _read_json(path)
        try:
            size = (int(data["width"]), int(data["height"]))
        except (KeyError, TypeError, ValueError):
            return None
        return size if size[0] > 0 and size[1] > 0 else None

    # --- models ---------------------------------------------------------------------------
    @cached_property
    def objects(self) -> dict[int, ObjectInfo]:
        """``models_info.json`` as ``{obj_id: ObjectInfo}``."""
        path = self.models_dir / "models_info.json"
        data = _entries(_read_json(path), path, dict)
        return {int(k): _object_info(int(k), v, path) for k, v in data.items()}

    def object(self, obj_id: int) -> ObjectInfo:
        if obj_id not in self.objects:
            raise DatasetError(f"object {obj_id} is not in models_info.json (has {sorted(self.objects)})", self.models_dir)
        return self.objects[obj_id]

    def model_path(self, obj_id: int) -> Path:
        return self.models_dir / f"obj_{obj_id:06d}.ply"

    def load_model(self, obj_id: int) -> Mesh:
        """The object's mesh in metres (BOP models are millimetres).

        Its size must agree with the diameter in ``models_info.json``: a diameter lies between
        the bounding box's diagonal over sqrt(3) and the diagonal itself, so a diameter in
        metres beside a model in millimetres (or the reverse) is an error, not a wrong score.
        """
        info = self.object(obj_id)
        mesh = read_mesh(self.model_path(obj_id), units="mm")
        diagonal = float(np.linalg.norm(np.ptp(mesh.vertices, axis=0))) if len(mesh.vertices) else 0.0
        if diagonal > 0 and not diagonal / np.sqrt(3) * 0.5 <= info.diameter_m <= diagonal * 1.5:
            raise DatasetError(f"object {obj_id} has a diameter of {info.diameter_m / MM:.4g} mm but its model "
                               f"{self.model_path(obj_id).name} spans {diagonal / MM:.4g} mm (bounding-box diagonal): "
                               "is one of them in other units?", self.models_dir / "models_info.json")
        return mesh

    # --- splits, scenes, frames -------------------------------------------------------------
    def splits(self) -> list[str]:
        """Split folders (``train``, ``test``, ``train_pbr``, ...) that hold scene folders."""
        out = []
        for child in sorted(self.root.iterdir()):
            if child.is_dir() and not child.name.startswith("models") and any(
                _SCENE_RE.match(s.name) and s.is_dir() for s in child.iterdir()
            ):
                out.append(child.name)
        return out

    def scene_ids(self, split: str) -> list[int]:
        split_dir = self.root / split
        if not split_dir.is_dir():
            raise DatasetError(f"split {split!r} not found (has {self.splits()})", split_dir)
        return sorted(int(s.name) for s in split_dir.iterdir() if s.is_dir() and _SCENE_RE.match(s.name))

    def scene_dir(self, split: str, scene_id: int) -> Path:
        return self.root / split / f"{scene_id:06d}"

    def frame_ids(self, split: str, scene_id: int) -> list[int]:
        camera, _, _ = self._scene(split, scene_id)
        return sorted(int(k) for k in camera)

    def frame(self, split: str, scene_id: int, im_id: int) -> Frame:
        """One frame's camera and annotations (images are read when asked for)."""
        camera_json, gt_json, info_json = self._scene(split, scene_id)
        scene_dir = self.scene_dir(split, scene_id)
        key = str(im_id)
        if key not in camera_json:
            raise DatasetError(f"frame {im_id} not in scene_camera.json", scene_dir / "scene_camera.json")
        camera = _camera(camera_json[key], scene_dir / "scene_camera.json", key)
        instances = []
        gt_path = scene_dir / "scene_gt.json"
        infos = (info_json or {}).get(key, [])
        for index, entry in enumerate(gt_json.get(key, [])):
            info = infos[index] if index < len(infos) else {}
            if not isinstance(info, dict):
                raise DatasetError(f"entry {key}[{index}] must be an object", scene_dir / "scene_gt_info.json")
            visib = _number(info, "visib_fract", scene_dir / "scene_gt_info.json", f"{key}[{index}]") \
                if "visib_fract" in info else None
            instances.append(_instance(entry, index, visib, gt_path, key))
        return Frame(split, scene_id, im_id, camera, instances, scene_dir, self.image_size)

    def frames(
        self, split: str, scene_ids: Sequence[int] | None = None, im_ids: Sequence[int] | None = None
    ) -> Iterator[Frame]:
        """Frames of a split in scene and image order, optionally restricted."""
        for scene_id in scene_ids if scene_ids is not None else self.scene_ids(split):
            for im_id in self.frame_ids(split, scene_id):
                if im_ids is None or im_id in im_ids:
                    yield self.frame(split, scene_id, im_id)

    def _scene(self, split: str, scene_id: int) -> tuple[dict, dict, dict | None]:
        key = (split, scene_id)
        if key not in self._scene_cache:
            scene_dir = self.scene_dir(split, scene_id)
            if not scene_dir.is_dir():
                raise DatasetError(f"scene {scene_id} of split {split!r} not found", scene_dir)
            info_path = scene_dir / "scene_gt_info.json"
            self._scene_cache[key] = (
                _entries(_read_json(scene_dir / "scene_camera.json"), scene_dir / "scene_camera.json", dict),
                _entries(_read_json(scene_dir / "scene_gt.json"), scene_dir / "scene_gt.json", list),
                _entries(_read_json(info_path), info_path, list) if info_path.is_file() else None,
            )
        return self._scene_cache[key]


# --- writer ---------------------------------------------------------------------------------
def write_models(root: str | Path, models: dict[int, tuple[Mesh, ObjectInfo]]) -> None:
    """Write ``models/obj_NNNNNN.ply`` (mm, with vertex colours) and ``models_info.json``."""
    models_dir = Path(root) / "models"
    for obj_id, (mesh, _) in models.items():
        write_mesh(mesh, models_dir / f"obj_{obj_id:06d}.ply", units="mm")
    atomic.write_json(models_dir / "models_info.json", {str(k): info.to_bop() for k, (_, info) in sorted(models.items())})


class BopSceneWriter:
    """Writes the frames of one scene, each atomically, and resumes an interrupted scene.

    Images are written first, then the scene's JSON files are rewritten atomically, so that a
    frame listed in ``scene_camera.json`` always has its images on disk.
    """

    def __init__(self, root: str | Path, split: str, scene_id: int, rgb_ext: str = "png"):
        self.scene_dir = Path(root) / split / f"{scene_id:06d}"
        self.rgb_ext = rgb_ext
        self.camera_json: dict[str, Any] = {}
        self.gt_json: dict[str, Any] = {}
        self.info_json: dict[str, Any] = {}
        # A scene is written by one process at a time: what a killed writer left half-done goes.
        for folder in (self.scene_dir, *(self.scene_dir / name for name in ("rgb", "depth", "mask", "mask_visib"))):
            atomic.remove_stale_temporaries(folder)
        if (self.scene_dir / "scene_camera.json").is_file():
            self.camera_json = _read_json(self.scene_dir / "scene_camera.json")
            self.gt_json = _read_json(self.scene_dir / "scene_gt.json")
            info = self.scene_dir / "scene_gt_info.json"
            self.info_json = _read_json(info) if info.is_file() else {}

    def has_frame(self, im_id: int) -> bool:
        return str(im_id) in self.camera_json

    def add_frame(
        self,
        im_id: int,
        camera: Camera,
        depth_m: np.ndarray,
        rgb: np.ndarray | None,
        instances: Sequence[GtInstance],
        masks_visib: Sequence[np.ndarray] | None = None,
        gt_info: Sequence[dict[str, Any]] | None = None,
    ) -> None:
        """Write one frame: depth (uint16, ``depth_scale`` mm per unit), RGB, masks and JSON."""
        d = self.scene_dir
        raw = np.round(np.nan_to_num(depth_m, nan=0.0, posinf=0.0) / MM / camera.depth_scale)
        if raw.max(initial=0) > np.iinfo(np.uint16).max:
            raise DatasetError(f"depth exceeds the uint16 range at depth_scale {camera.depth_scale}", d)
        write_image(d / "depth" / f"{im_id:06d}.png", raw.astype(np.uint16))
        if rgb is not None:
            write_image(d / "rgb" / f"{im_id:06d}.{self.rgb_ext}", np.asarray(rgb, dtype=np.uint8))
        for index, mask in enumerate(masks_visib or []):
            write_image(d / "mask_visib" / f"{im_id:06d}_{index:06d}.png", np.asarray(mask, dtype=bool))
        key = str(im_id)
        self.camera_json[key] = {"cam_K": [float(x) for x in camera.K.reshape(-1)], "depth_scale": float(camera.depth_scale)}
        self.gt_json[key] = [
            {
                "cam_R_m2c": [float(x) for x in inst.T_cam_model[:3, :3].reshape(-1)],
                "cam_t_m2c": [float(x / MM) for x in inst.T_cam_model[:3, 3]],
                "obj_id": int(inst.obj_id),
            }
            for inst in instances
        ]
        if gt_info is not None:
            self.info_json[key] = list(gt_info)
        atomic.write_json(d / "scene_gt.json", _sorted(self.gt_json))
        if self.info_json:
            atomic.write_json(d / "scene_gt_info.json", _sorted(self.info_json))
        # Written last: a frame counts as present once it is in scene_camera.json.
        atomic.write_json(d / "scene_camera.json", _sorted(self.camera_json))


# --- helpers --------------------------------------------------------------------------------
def _sorted(data: dict[str, Any]) -> dict[str, Any]:
    return {k: data[k] for k in sorted(data, key=int)}


def _read_json(path: Path) -> Any:
    if not path.is_file():
        raise DatasetError("file not found; expected a BOP JSON file", path)
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DatasetError(f"not valid JSON ({exc})", path) from None


def _require(entry: Any, key: str, path: Path, where: str, length: int | None = None) -> Any:
    if not isinstance(entry, dict) or key not in entry:
        raise DatasetError(f"missing key {key!r} in entry {where}", path)
    value = entry[key]
    if length is not None:
        try:
            value = np.asarray(value, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise DatasetError(f"{key!r} in entry {where} must be a list of numbers", path) from None
        if value.size != length or not np.all(np.isfinite(value)):
            raise DatasetError(f"{key!r} in entry {where} must hold {length} finite numbers, got {value.size}", path)
    return value


def _number(entry: Any, key: str, path: Path, where: str, kind: type = float, positive: bool = False) -> float | int:
    """``entry[key]`` as a finite number of ``kind`` (int: whole numbers only), or a one-line error."""
    value = _require(entry, key, path, where)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) \
            or (kind is int and value != int(value)):
        raise DatasetError(f"{key!r} in entry {where} must be {'a whole' if kind is int else 'a'} number, got {value!r}", path)
    if positive and not value > 0:
        raise DatasetError(f"{key!r} in entry {where} must be positive, got {value!r}", path)
    return kind(value)


def _entries(data: Any, path: Path, of: type) -> dict[str, Any]:
    """A BOP JSON file's top level: an object whose keys are ids and whose values are ``of``."""
    if not isinstance(data, dict):
        raise DatasetError(f"expected an object keyed by id at the top level, got {type(data).__name__}", path)
    for key, value in data.items():
        if not key.lstrip("-").isdigit():
            raise DatasetError(f"expected integer ids as keys, got {key!r}", path)
        if not isinstance(value, of):
            raise DatasetError(f"entry {key} must be {'a list' if of is list else 'an object'}, got {type(value).__name__}",
                               path)
    return data


def _object_info(obj_id: int, entry: dict, path: Path) -> ObjectInfo:
    where = str(obj_id)
    diameter = _number(entry, "diameter", path, where, positive=True)
    lo = np.array([_number(entry, f"min_{a}", path, where) for a in "xyz"]) * MM
    size = np.array([_number(entry, f"size_{a}", path, where) for a in "xyz"]) * MM
    discrete = []
    for T in entry.get("symmetries_discrete", []):
        try:
            T = np.asarray(T, dtype=np.float64).reshape(4, 4).copy()
        except (TypeError, ValueError):
            raise DatasetError(f"symmetries_discrete of entry {where} must be lists of 16 numbers", path) from None
        T[:3, 3] *= MM
        discrete.append(T)
    continuous = []
    for sym in entry.get("symmetries_continuous", []):
        axis = _require(sym, "axis", path, f"{where} symmetries_continuous", 3)
        offset = _require(sym, "offset", path, f"{where} symmetries_continuous", 3) * MM
        continuous.append((axis / np.linalg.norm(axis), offset))
    return ObjectInfo(obj_id, diameter * MM, lo, size, discrete, continuous)


def _camera(entry: dict, path: Path, key: str) -> Camera:
    K = _require(entry, "cam_K", path, key, 9).reshape(3, 3)
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise DatasetError(f"'cam_K' in entry {key} needs positive focal lengths, got fx={K[0, 0]:g}, fy={K[1, 1]:g}", path)
    scale = _number(entry, "depth_scale", path, key, positive=True) if "depth_scale" in entry else 1.0
    return Camera(K, scale)


def _instance(entry: dict, index: int, visib: float | None, path: Path, key: str) -> GtInstance:
    where = f"{key}[{index}]"
    R = _require(entry, "cam_R_m2c", path, where, 9).reshape(3, 3)
    t = _require(entry, "cam_t_m2c", path, where, 3) * MM
    return GtInstance(_number(entry, "obj_id", path, where, int), make_transform(R, t), index, visib)


def _T_to_bop(T: np.ndarray) -> list[float]:
    T = np.array(T, dtype=np.float64)
    T[:3, 3] /= MM
    return [float(x) for x in T.reshape(-1)]

"""PointVoteNet: detection and 6-DoF pose estimation of known rigid objects in point clouds.

Metres and radians inside; BOP millimetres only at the BOP reader and writer. Transforms are
named by frames: ``T_cam_model`` maps model points to camera points (see docs/conventions.md).
"""
from __future__ import annotations

__version__ = "0.1.0"

from pointvotenet.bop import BopDataset, BopSceneWriter, Camera, Frame, GtInstance, ObjectInfo
from pointvotenet.cloud import PointCloud, depth_to_cloud, read_cloud, read_scene_cloud, write_cloud
from pointvotenet.config import Config, load_config, preset, save_config
from pointvotenet.errors import PointVoteNetError
from pointvotenet.mesh import Mesh, read_mesh, write_mesh

__all__ = [
    "__version__",
    "BopDataset",
    "Detector",
    "BopSceneWriter",
    "Camera",
    "Config",
    "Frame",
    "GtInstance",
    "Mesh",
    "ObjectInfo",
    "PointCloud",
    "PointVoteNetError",
    "depth_to_cloud",
    "load_config",
    "preset",
    "read_cloud",
    "read_scene_cloud",
    "read_mesh",
    "save_config",
    "write_cloud",
    "write_mesh",
]


def __getattr__(name: str):
    # The detector needs PyTorch: imported on first use, so that `import pointvotenet` stays light.
    if name == "Detector":
        from pointvotenet.detector import Detector

        return Detector
    raise AttributeError(f"module 'pointvotenet' has no attribute {name!r}")

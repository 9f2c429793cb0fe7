"""PointVoteNet: detection and 6-DoF pose estimation of known rigid objects in point clouds.

Metres and radians inside; BOP millimetres only at the BOP reader and writer. Transforms are
named by frames: ``T_cam_model`` maps model points to camera points (see docs/conventions.md).
"""
from __future__ import annotations

from pointvotenet._moved import install as _install_moved_paths
from pointvotenet.version import __version__

_install_moved_paths()

from pointvotenet.config import Config, load_config, preset, save_config
from pointvotenet.errors import PointVoteNetError
from pointvotenet.evaluation.add_recall import Evaluation, evaluate
from pointvotenet.evaluation.bop_recall import BopRecall, evaluate_bop
from pointvotenet.io.bop import BopDataset, BopSceneWriter, Camera, Frame, GtInstance, ObjectInfo
from pointvotenet.io.cloud import PointCloud, depth_to_cloud, read_cloud, read_scene_cloud, write_cloud
from pointvotenet.io.mesh import Mesh, read_mesh, write_mesh

__all__ = [
    "__version__",
    "BopDataset",
    "BopRecall",
    "Detector",
    "ModelSetDetector",
    "BopSceneWriter",
    "Camera",
    "Config",
    "Frame",
    "GtInstance",
    "Mesh",
    "ObjectInfo",
    "PointCloud",
    "PointVoteNetError",
    "Evaluation",
    "depth_to_cloud",
    "evaluate",
    "evaluate_bop",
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
    # The detectors need PyTorch: imported on first use, so that `import pointvotenet` stays light.
    if name == "Detector":
        from pointvotenet.detection.detector import Detector

        return Detector
    if name == "ModelSetDetector":
        from pointvotenet.detection.model_set import ModelSetDetector

        return ModelSetDetector
    raise AttributeError(f"module 'pointvotenet' has no attribute {name!r}")

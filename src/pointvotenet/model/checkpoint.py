"""Checkpoints: everything detection needs, in one file, written atomically.

A checkpoint holds the network weights and shape, the whole config, the object model
(keypoints, labels, symmetries, diameter, metres), the input features (RGB or not), the
training state for ``--resume``, and the package version that wrote it. Only tensors and
plain Python values are stored, so it loads with ``torch.load(weights_only=True)``.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pointvotenet import atomic
from pointvotenet.config import Config, from_dict, to_dict
from pointvotenet.errors import InputError
from pointvotenet.model.keypoints import ObjectModel
from pointvotenet.version import __version__

FORMAT = "pointvotenet-checkpoint"
# What reading or decoding a damaged file can raise (torch.load of stray bytes included).
_DECODE_ERRORS = (KeyError, TypeError, ValueError, AttributeError, RuntimeError, IndexError)
FORMAT_VERSION = 1
# Settings that change l_loc, added to the presets after checkpoints were written (section,
# key): a threshold calibrated without them is stale.
LOSS_ADDITIONS = (("verification", "explained_exponent"), ("verification", "missing_depth_hides"),
                  ("verification", "support_plane"), ("verification", "color_gain_min"),
                  ("verification", "color_gain_max"), ("voting", "normals_per_keypoint"),
                  ("verification", "out_of_image_hides"), ("verification", "max_view_angle_deg"),
                  ("verification", "probability_exponent"), ("verification", "depth_exponent"))
# Settings a checkpoint written before they existed reads as it was trained and calibrated, not as
# its preset now sets them: one learning rate throughout (before the decay), the silhouette's
# edges not read (its calibration holds for the loss without them).
ABSENT_BEFORE = {("training", "decay_epochs"): 0, ("verification", "boundary_exponent"): 0.0}


@dataclass
class Checkpoint:
    """A loaded checkpoint."""

    config: Config
    model: ObjectModel
    use_rgb: bool
    in_channels: int
    state_dict: dict
    epoch: int
    metrics: list[dict]
    optimizer: dict | None = None
    best_score: float = -1.0
    package_version: str = __version__

    @property
    def obj_id(self) -> int:
        return self.model.obj_id

    def network(self):
        """The trained :class:`~pointvotenet.model.network.PointVoteNet`, float32, in eval mode."""
        from pointvotenet.model.network import PointVoteNet

        net = PointVoteNet(self.in_channels, self.model.num_keypoints, self.config.network)
        net.load_state_dict(self.state_dict)
        return net.eval()


def save_checkpoint(path: str | Path, ckpt: Checkpoint) -> None:
    """Write ``ckpt`` to ``path`` through a temporary file and a rename."""
    import torch

    data: dict[str, Any] = {
        "format": FORMAT, "format_version": FORMAT_VERSION, "package_version": __version__, "units": "m",
        "obj_id": ckpt.obj_id, "use_rgb": ckpt.use_rgb, "in_channels": ckpt.in_channels,
        "num_keypoints": ckpt.model.num_keypoints, "config": to_dict(ckpt.config),
        "object_model": {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in ckpt.model.to_arrays().items()},
        "state_dict": ckpt.state_dict, "epoch": ckpt.epoch, "metrics": ckpt.metrics,
        "optimizer": ckpt.optimizer, "best_score": ckpt.best_score,
    }
    with atomic.atomic_path(path) as tmp:
        torch.save(data, tmp)


def load_checkpoint(path: str | Path, map_location: str = "cpu") -> Checkpoint:
    """Read a checkpoint written by :func:`save_checkpoint`; a file of another format is an error."""
    import pickle
    import zipfile

    import torch

    path = Path(path)
    if not path.is_file():
        raise InputError("checkpoint not found", path)
    try:
        data = torch.load(path, map_location=map_location, weights_only=True)
    except (pickle.UnpicklingError, zipfile.BadZipFile, EOFError, OSError, *_DECODE_ERRORS) as exc:
        raise InputError(f"not a readable PointVoteNet checkpoint ({exc.__class__.__name__})", path) from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise InputError("not a PointVoteNet checkpoint", path)
    if data.get("format_version") != FORMAT_VERSION:
        raise InputError(
            f"checkpoint format {data.get('format_version')} (written by pointvotenet {data.get('package_version')}); "
            f"this version reads format {FORMAT_VERSION}: retrain",
            path,
        )
    missing = [k for k in ("object_model", "config", "state_dict", "use_rgb", "in_channels", "epoch", "metrics")
               if k not in data]
    if missing:
        raise InputError(f"checkpoint lacks {', '.join(missing)}: damaged or not written by 'pointvotenet train'", path)
    try:  # every decoding step in one place: a damaged field is named with the file
        ckpt = _decode(data, path)
        ckpt.network()  # the weights fit the network the config describes
    except _DECODE_ERRORS as exc:
        raise InputError(f"damaged checkpoint: cannot decode it ({exc.__class__.__name__}: {str(exc).splitlines()[0][:80]})",
                         path) from None
    return ckpt


def _decode(data: dict, path: Path) -> Checkpoint:
    """The checkpoint's fields from the dict ``torch.load`` gave (any error: a damaged file)."""
    arrays = {k: v.numpy() for k, v in data["object_model"].items()}
    config = from_dict(data["config"], path)
    for (section, key), value in ABSENT_BEFORE.items():
        if key not in data["config"].get(section, {}):
            setattr(getattr(config, section), key, value)
    paper = Config()
    added = [key for section, key in LOSS_ADDITIONS if key not in data["config"].get(section, {})
             and getattr(getattr(config, section), key) != getattr(getattr(paper, section), key)]
    if added and np.isfinite(config.verification.max_l_loc):
        warnings.warn(f"{path}: its l_loc threshold was calibrated for the verification loss of pointvotenet "
                      f"{data['package_version']}, which its preset has changed since ({', '.join(added)}); run 'pointvotenet calibrate'",
                      stacklevel=3)
    return Checkpoint(
        config=config, model=ObjectModel.from_arrays(arrays), use_rgb=bool(data["use_rgb"]),
        in_channels=int(data["in_channels"]), state_dict=data["state_dict"], epoch=int(data["epoch"]),
        metrics=list(data["metrics"]), optimizer=data.get("optimizer"), best_score=float(data.get("best_score", -1.0)),
        package_version=str(data["package_version"]),
    )

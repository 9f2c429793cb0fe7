"""Training examples of one object from a BOP split, generated once and cached on disk.

The cache key is a hash of everything the examples depend on: the dataset's annotation files
(by content), the object, the split, the seed, and the config sections used (object,
sampling, training, features). Same inputs, same file; anything changed, a new one.
"""
from __future__ import annotations

import hashlib
import json
import warnings
from pathlib import Path

import numpy as np

from pointvotenet import atomic
from pointvotenet.bop import BopDataset, Frame
from pointvotenet.config import Config, to_dict
from pointvotenet.errors import DatasetError
from pointvotenet.features import prepare_scene
from pointvotenet.keypoints import ObjectModel, build_object_model
from pointvotenet.training_data import Examples, instance_examples, label_scene

CACHE_VERSION = 1


def object_model(dataset: BopDataset, obj_id: int, config: Config, seed: int = 0) -> ObjectModel:
    """Keypoints, labels and symmetries of a dataset object."""
    info = dataset.object(obj_id)
    mesh = dataset.load_model(obj_id)
    symmetries = info.symmetry_transforms(config.object.continuous_symmetry_step_deg)
    return build_object_model(obj_id, mesh, info.diameter_m, symmetries, config.object.keypoint_voxel_m,
                              config.object.surface_samples, np.random.default_rng(seed))


def training_frames(dataset: BopDataset, split: str, obj_id: int) -> list[Frame]:
    """Frames of a split with at least one annotated (and, where known, visible) instance of
    ``obj_id``, in dataset order: the example groups of :func:`build_examples` index this list."""
    out = []
    for frame in dataset.frames(split):
        if any(i.obj_id == obj_id and (i.visib_fract is None or i.visib_fract > 0) for i in frame.instances):
            out.append(frame)
    return out


def cache_key(dataset: BopDataset, split: str, obj_id: int, config: Config, use_rgb: bool, seed: int) -> str:
    digest = hashlib.sha256()
    sections = {k: to_dict(config)[k] for k in ("object", "sampling", "training", "features")}
    sections["training"] = {k: v for k, v in sections["training"].items() if k not in
                            ("learning_rate", "adam_beta1", "batch_size", "epochs", "validation_fraction")}
    digest.update(json.dumps([CACHE_VERSION, split, obj_id, use_rgb, seed, sections], sort_keys=True).encode())
    for scene_id in dataset.scene_ids(split):
        scene_dir = dataset.scene_dir(split, scene_id)
        for name in ("scene_gt.json", "scene_camera.json"):
            digest.update((scene_dir / name).read_bytes())
    digest.update((dataset.models_dir / "models_info.json").read_bytes())
    model = dataset.model_path(obj_id)
    digest.update(str(model.stat().st_size).encode() + str(model.stat().st_mtime_ns).encode())
    return digest.hexdigest()[:20]


def build_examples(
    dataset: BopDataset,
    split: str,
    model: ObjectModel,
    config: Config,
    use_rgb: bool,
    seed: int,
    cache_dir: Path | None,
    progress: bool = True,
) -> Examples:
    """All training examples of ``model.obj_id`` in ``split`` (from the cache when possible)."""
    from tqdm import tqdm

    obj_id = model.obj_id
    path = None
    if cache_dir is not None:
        path = Path(cache_dir) / f"examples_obj{obj_id:06d}_{cache_key(dataset, split, obj_id, config, use_rgb, seed)}.npz"
        if path.is_file():
            with np.load(path) as data:
                return Examples(*(data[f] for f in ("features", "labels", "classes", "groups", "kinds")))
    frames = training_frames(dataset, split, obj_id)
    if not frames:
        raise DatasetError(f"split {split!r} has no annotated instance of object {obj_id}", dataset.root / split)
    parts, skipped = [], 0
    for group, frame in enumerate(tqdm(frames, desc=f"examples obj {obj_id}", unit="frame", disable=not progress)):
        rng = np.random.default_rng(np.random.SeedSequence([seed, frame.scene_id, frame.im_id]))
        if use_rgb and frame.rgb_path is None:
            raise DatasetError("training with RGB needs colour images; this frame has none (use --no-rgb)", frame.scene_dir)
        cloud = frame.cloud(with_rgb=use_rgb)
        scene = prepare_scene(cloud.points, cloud.colors, config.features.normal_radius_m, config.features.max_neighbours,
                              config.features.scene_voxel_m)
        poses = [i.T_cam_model for i in frame.instances if i.obj_id == obj_id]
        segmentation = label_scene(scene, model, poses, config.training.foreground_threshold_m, config.training.background_threshold_m)
        # One set of examples per instance, as the paper counts them; instances share the labels.
        for _ in poses:
            examples = instance_examples(scene, segmentation, model, config.training, config.sampling, use_rgb, rng, group)
            if examples is None:
                skipped += 1
            else:
                parts.append(examples)
    if skipped:
        warnings.warn(f"{skipped} instance(s) of object {obj_id} had no visible foreground points and were skipped", stacklevel=2)
    if not parts:
        raise DatasetError(f"no instance of object {obj_id} in split {split!r} has visible foreground points", dataset.root / split)
    examples = Examples.concatenate(parts)
    if path is not None:
        with atomic.atomic_path(path) as tmp:
            with open(tmp, "wb") as handle:
                np.savez(handle, features=examples.features, labels=examples.labels, classes=examples.classes,
                         groups=examples.groups, kinds=examples.kinds)
    return examples

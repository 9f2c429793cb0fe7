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


def cache_path(cache_dir: Path, dataset: BopDataset, split: str, obj_id: int, config: Config, use_rgb: bool, seed: int) -> Path:
    """The cache file of an object's examples."""
    return Path(cache_dir) / f"examples_obj{obj_id:06d}_{cache_key(dataset, split, obj_id, config, use_rgb, seed)}.npz"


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
    obj_id = model.obj_id
    path = cache_path(cache_dir, dataset, split, obj_id, config, use_rgb, seed) if cache_dir is not None else None
    if path is not None and path.is_file():
        cached = _load(path)
        if cached is not None:
            return cached
    return build_examples_for_objects(dataset, split, {obj_id: model}, config, use_rgb, seed, cache_dir, progress)[obj_id]


def build_examples_for_objects(
    dataset: BopDataset,
    split: str,
    models: dict[int, ObjectModel],
    config: Config,
    use_rgb: bool,
    seed: int,
    cache_dir: Path | None,
    progress: bool = True,
) -> dict[int, Examples]:
    """The examples of several objects in one pass over the frames (cached ones are read).

    Each frame is read, thinned and given its features once, then labelled and sampled for
    every object it shows. An object's examples and their groups are exactly those of a pass
    for that object alone: each object draws from its own generator seeded by
    ``(seed, scene, frame)``, and its groups index :func:`training_frames`.
    """
    from tqdm import tqdm

    out: dict[int, Examples] = {}
    paths = {i: cache_path(cache_dir, dataset, split, i, config, use_rgb, seed) if cache_dir is not None else None for i in models}
    for obj_id, path in paths.items():
        if path is not None and path.is_file():
            cached = _load(path)
            if cached is not None:
                out[obj_id] = cached
    todo = [i for i in models if i not in out]
    if not todo:
        return out
    groups: dict[int, dict[tuple[int, int], int]] = {}
    for obj_id in todo:
        frames = training_frames(dataset, split, obj_id)
        if not frames:
            raise DatasetError(f"split {split!r} has no annotated instance of object {obj_id}", dataset.root / split)
        groups[obj_id] = {(f.scene_id, f.im_id): g for g, f in enumerate(frames)}
    parts: dict[int, list[Examples]] = {i: [] for i in todo}
    skipped = dict.fromkeys(todo, 0)
    frames = [f for f in dataset.frames(split) if any((f.scene_id, f.im_id) in groups[i] for i in todo)]
    label = f"examples obj {todo[0]}" if len(todo) == 1 else f"examples of {len(todo)} objects"
    for frame in tqdm(frames, desc=label, unit="frame", disable=not progress):
        if use_rgb and frame.rgb_path is None:
            raise DatasetError("training with RGB needs colour images; this frame has none (use --no-rgb)", frame.scene_dir)
        cloud = frame.cloud(with_rgb=use_rgb)
        scene = prepare_scene(cloud.points, cloud.colors, config.features.normal_radius_m, config.features.max_neighbours,
                              config.features.scene_voxel_m)
        for obj_id in todo:
            group = groups[obj_id].get((frame.scene_id, frame.im_id))
            if group is None:
                continue
            rng = np.random.default_rng(np.random.SeedSequence([seed, frame.scene_id, frame.im_id]))
            model = models[obj_id]
            poses = [i.T_cam_model for i in frame.instances if i.obj_id == obj_id]
            segmentation = label_scene(scene, model, poses, config.training.foreground_threshold_m,
                                       config.training.background_threshold_m)
            # One set of examples per instance, as the paper counts them; instances share the labels.
            for _ in poses:
                examples = instance_examples(scene, segmentation, model, config.training, config.sampling, use_rgb, rng, group)
                if examples is None:
                    skipped[obj_id] += 1
                else:
                    parts[obj_id].append(examples)
    for obj_id in todo:
        if skipped[obj_id]:
            warnings.warn(f"{skipped[obj_id]} instance(s) of object {obj_id} had no visible foreground points and were skipped",
                          stacklevel=2)
        if not parts[obj_id]:
            raise DatasetError(f"no instance of object {obj_id} in split {split!r} has visible foreground points", dataset.root / split)
        out[obj_id] = Examples.concatenate(parts[obj_id])
        if paths[obj_id] is not None:
            _save(paths[obj_id], out[obj_id])
    return out


def _load(path: Path) -> Examples | None:
    """The cached examples, or None (with a warning) when the file is damaged: it is then built again."""
    import zipfile

    try:
        with np.load(path) as data:
            return Examples(*(data[f] for f in ("features", "labels", "classes", "groups", "kinds")))
    except (zipfile.BadZipFile, OSError, ValueError, KeyError, EOFError) as exc:
        warnings.warn(f"{path}: damaged example cache ({exc.__class__.__name__}); building the examples again", stacklevel=2)
        return None


def _save(path: Path, examples: Examples) -> None:
    with atomic.atomic_path(path) as tmp:
        with open(tmp, "wb") as handle:
            np.savez(handle, features=examples.features, labels=examples.labels, classes=examples.classes,
                     groups=examples.groups, kinds=examples.kinds)

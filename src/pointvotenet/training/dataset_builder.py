"""Training examples of one object from a BOP split, generated once and cached on disk in shards.

The cache key is a hash of everything the examples depend on: the dataset's annotation files
(by content), the object, the split, the seed, and the config sections used (object,
sampling, training, features). Same inputs, same folder; anything changed, a new one.

An object's examples are stored by shards of ``FRAMES_PER_SHARD`` of its training frames,
each shard a folder of ``.npy`` arrays written as one step (a temporary folder renamed), and
read back memory-mapped: training gathers each batch from the files, so a set of examples
larger than memory trains. Under data-parallel training every rank builds its own share of
the shards (shard ``s`` on rank ``s mod world``), with no rank building for the others, and
reads the others' shards when they appear.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pointvotenet.config import Config, to_dict
from pointvotenet.errors import DatasetError
from pointvotenet.geometry.features import prepare_scene
from pointvotenet.io.bop import BopDataset, Frame
from pointvotenet.model.keypoints import ObjectModel, build_object_model
from pointvotenet.training.training_data import Examples, instance_examples, label_scene
from pointvotenet.workers import in_workers

CACHE_VERSION = 2
FRAMES_PER_SHARD = 32
FIELDS = ("features", "labels", "classes", "groups", "kinds")
# How long a rank waits for a shard another rank builds before giving up (seconds).
SHARD_WAIT_S = 24 * 3600.0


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
                            ("learning_rate", "adam_beta1", "batch_size", "epochs", "validation_fraction", "network_dtype")
                            and not k.startswith("colour_")}  # applied per batch, not to the stored examples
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
    """The cache folder of an object's examples (its shards inside)."""
    return Path(cache_dir) / f"examples_obj{obj_id:06d}_{cache_key(dataset, split, obj_id, config, use_rgb, seed)}"


@dataclass
class ExampleStore:
    """An object's training examples: shards in frame order, each an :class:`Examples` whose
    arrays are memory-mapped ``.npy`` files (or in memory, without a cache). Indices run over
    the shards' examples in order, as if they were one array."""

    shards: list[Examples]
    offsets: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.offsets = np.cumsum([0] + [len(s) for s in self.shards])

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def _column(self, name: str) -> np.ndarray:
        return np.concatenate([np.asarray(getattr(s, name)) for s in self.shards])

    @property
    def classes(self) -> np.ndarray:
        return self._column("classes")

    @property
    def groups(self) -> np.ndarray:
        return self._column("groups")

    @property
    def kinds(self) -> np.ndarray:
        return self._column("kinds")

    @property
    def shape(self) -> tuple[int, int]:
        """``(points, channels)`` of each example."""
        return tuple(self.shards[0].features.shape[1:])

    def batch(self, index: np.ndarray) -> Examples:
        """The examples at ``index``, in that order, read from their shards into memory."""
        index = np.asarray(index, dtype=np.int64)
        shard = np.searchsorted(self.offsets, index, side="right") - 1
        first = self.shards[0]
        out = Examples(*(np.empty((len(index), *getattr(first, f).shape[1:]), getattr(first, f).dtype) for f in FIELDS))
        for s in np.unique(shard):
            rows = np.flatnonzero(shard == s)
            local = index[rows] - self.offsets[s]
            for f in FIELDS:
                getattr(out, f)[rows] = getattr(self.shards[s], f)[local]
        return out


def build_examples(
    dataset: BopDataset,
    split: str,
    model: ObjectModel,
    config: Config,
    use_rgb: bool,
    seed: int,
    cache_dir: Path | None,
    progress: bool = True,
    rank: int = 0,
    world: int = 1,
    workers: int = 1,
) -> ExampleStore:
    """All training examples of ``model.obj_id`` in ``split`` (see :func:`build_examples_for_objects`)."""
    return build_examples_for_objects(dataset, split, {model.obj_id: model}, config, use_rgb, seed, cache_dir,
                                      progress, rank, world, workers)[model.obj_id]


def build_examples_for_objects(
    dataset: BopDataset,
    split: str,
    models: dict[int, ObjectModel],
    config: Config,
    use_rgb: bool,
    seed: int,
    cache_dir: Path | None,
    progress: bool = True,
    rank: int = 0,
    world: int = 1,
    workers: int = 1,
) -> dict[int, ExampleStore]:
    """The examples of several objects in one pass over the frames (cached shards are read).

    Each frame is read, thinned and given its features once, then labelled and sampled for
    every object it shows. An object's examples and their groups are exactly those of a pass
    for that object alone: each object draws from its own generator seeded by
    ``(seed, scene, frame)``, and its groups index :func:`training_frames`. A shard is written
    as soon as its frames are done, so memory holds at most one shard per object.

    With ``world`` > 1 (data-parallel training), this rank builds the missing shards ``s``
    with ``s mod world == rank`` and then waits for the others' (they share ``cache_dir``).
    With ``workers`` > 1 the frames are read and sampled by that many processes
    (:func:`~pointvotenet.workers.in_workers`): the same examples, in the same order.
    """
    from tqdm import tqdm

    if world > 1 and cache_dir is None:
        raise ValueError("data-parallel example building needs a cache folder: the ranks share their shards through it")
    frames_of = {}
    for obj_id in models:
        frames_of[obj_id] = training_frames(dataset, split, obj_id)
        if not frames_of[obj_id]:
            raise DatasetError(f"split {split!r} has no annotated instance of object {obj_id}", dataset.root / split)
    folders = {i: cache_path(cache_dir, dataset, split, i, config, use_rgb, seed) if cache_dir is not None else None
               for i in models}
    shard_count = {i: -(-len(frames_of[i]) // FRAMES_PER_SHARD) for i in models}
    held: dict[int, dict[int, Examples]] = {i: {} for i in models}  # this rank's shards, cached or built
    todo: dict[int, set[int]] = {i: set() for i in models}  # this rank's shards to build
    for obj_id in models:
        for shard in range(rank, shard_count[obj_id], world):
            cached = _load_shard(folders[obj_id], shard) if folders[obj_id] is not None else None
            if cached is None:
                todo[obj_id].add(shard)
            else:
                held[obj_id][shard] = cached
    need: dict[tuple[int, int], list[tuple[int, int]]] = {}  # frame -> (object, group) to build
    left = {i: {s: 0 for s in todo[i]} for i in models}  # frames still to do per shard
    for obj_id, frames in frames_of.items():
        for group, frame in enumerate(frames):
            if group // FRAMES_PER_SHARD in todo[obj_id]:
                need.setdefault((frame.scene_id, frame.im_id), []).append((obj_id, group))
                left[obj_id][group // FRAMES_PER_SHARD] += 1
    parts: dict[int, dict[int, list[Examples]]] = {i: {s: [] for s in todo[i]} for i in models}
    skipped = dict.fromkeys(models, 0)
    frames = [f for f in dataset.frames(split) if (f.scene_id, f.im_id) in need]
    if use_rgb:
        for frame in frames:
            if frame.rgb_path is None:
                raise DatasetError("training with RGB needs colour images; this frame has none (use --no-rgb)",
                                   frame.scene_dir)
    built = sorted({i for i in models if todo[i]})
    label = f"examples obj {built[0]}" if len(built) == 1 else f"examples of {len(built)} objects"
    items = [(frame, need[(frame.scene_id, frame.im_id)]) for frame in frames]
    maker = FrameExamples({i: models[i] for i in built}, config, use_rgb, seed)
    if workers > 1 and len(items) > 1:
        results = in_workers("pointvotenet.training.dataset_builder:FrameExamples", vars(maker),
                             "pointvotenet.training.dataset_builder:_frame_examples", items, workers,
                             failure="an example worker process stopped before its frames were done")
    else:
        results = (maker(*item) for item in items)
    for per_object in tqdm(results, total=len(items), desc=label, unit="frame", disable=not progress or not items):
        for obj_id, group, examples, skipped_instances in per_object:
            shard = group // FRAMES_PER_SHARD
            parts[obj_id][shard] += examples
            skipped[obj_id] += skipped_instances
            left[obj_id][shard] -= 1
            if left[obj_id][shard] == 0:
                done = _joined(parts[obj_id].pop(shard), config.sampling.num_points, use_rgb)
                if folders[obj_id] is not None:  # written, then read back memory-mapped
                    _save_shard(folders[obj_id], shard, done)
                    mapped = _load_shard(folders[obj_id], shard)
                    done = done if mapped is None else mapped
                held[obj_id][shard] = done
    out = {}
    for obj_id in models:
        if skipped[obj_id]:
            warnings.warn(f"{skipped[obj_id]} instance(s) of object {obj_id} had no visible foreground points and were skipped",
                          stacklevel=2)
        shards = [held[obj_id][s] if s in held[obj_id] else _wait_for_shard(folders[obj_id], s)
                  for s in range(shard_count[obj_id])]
        out[obj_id] = ExampleStore(shards)
        if len(out[obj_id]) == 0:
            raise DatasetError(f"no instance of object {obj_id} in split {split!r} has visible foreground points", dataset.root / split)
    return out


@dataclass
class FrameExamples:
    """The examples one frame gives every object that needs them: the frame read, thinned and
    given its features once, then labelled and sampled per object, each object drawing from
    its own generator seeded by ``(seed, scene, frame)`` (so a frame gives the same examples
    in any process and order)."""

    models: dict[int, ObjectModel]
    config: Config
    use_rgb: bool
    seed: int

    def __call__(self, frame: Frame, wanted: list[tuple[int, int]]) -> list[tuple[int, int, list[Examples], int]]:
        """For each ``(object, group)`` of ``wanted``: the object, the group, its examples (one
        set per instance) and how many of its instances gave none (no visible foreground)."""
        config = self.config
        cloud = frame.cloud(with_rgb=self.use_rgb)
        scene = prepare_scene(cloud.points, cloud.colors, config.features.normal_radius_m, config.features.max_neighbours,
                              config.features.scene_voxel_m)
        out = []
        for obj_id, group in wanted:
            rng = np.random.default_rng(np.random.SeedSequence([self.seed, frame.scene_id, frame.im_id]))
            model = self.models[obj_id]
            poses = [i.T_cam_model for i in frame.instances if i.obj_id == obj_id]
            segmentation = label_scene(scene, model, poses, config.training.foreground_threshold_m,
                                       config.training.background_threshold_m)
            examples, skipped = [], 0
            # One set of examples per instance, as the paper counts them; instances share the labels.
            for _ in poses:
                made = instance_examples(scene, segmentation, model, config.training, config.sampling, self.use_rgb, rng,
                                         group)
                if made is None:
                    skipped += 1
                else:
                    examples.append(made)
            out.append((obj_id, group, examples, skipped))
        return out


def _frame_examples(maker: FrameExamples, frame: Frame, wanted: list[tuple[int, int]]):
    """An example worker's task (:func:`~pointvotenet.workers.in_workers`)."""
    return maker(frame, wanted)


def _joined(parts: list[Examples], num_points: int, use_rgb: bool) -> Examples:
    """One shard's examples (with no rows when none of its instances gave any)."""
    if parts:
        return Examples.concatenate(parts)
    channels = 10 if use_rgb else 7
    return Examples(np.zeros((0, num_points, channels), np.float32), np.zeros((0, num_points), np.int64),
                    np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int8))


def _shard_dir(folder: Path, shard: int) -> Path:
    return folder / f"shard_{shard:05d}"


def _save_shard(folder: Path, shard: int, examples: Examples) -> None:
    """Write a shard as one step: its arrays into a temporary folder, renamed into place."""
    folder.mkdir(parents=True, exist_ok=True)
    target = _shard_dir(folder, shard)
    tmp = folder / f".{target.name}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    for name in FIELDS:
        np.save(tmp / f"{name}.npy", getattr(examples, name))
    shutil.rmtree(target, ignore_errors=True)
    os.replace(tmp, target)


def _load_shard(folder: Path, shard: int) -> Examples | None:
    """A cached shard, memory-mapped; None when it is not there, or (with a warning, the folder
    removed) when it is damaged: it is then built again."""
    path = _shard_dir(folder, shard)
    if not path.is_dir():
        return None
    try:
        arrays = []
        for name in FIELDS:
            try:
                arrays.append(np.load(path / f"{name}.npy", mmap_mode="r"))
            except ValueError:  # an array of no rows cannot be mapped
                arrays.append(np.load(path / f"{name}.npy"))
        examples = Examples(*arrays)
        if any(len(a) != len(examples.classes) for a in arrays):
            raise ValueError("arrays of different lengths")
        return examples
    except (OSError, ValueError, EOFError) as exc:
        warnings.warn(f"{path}: damaged example shard ({exc.__class__.__name__}); building it again", stacklevel=2)
        shutil.rmtree(path, ignore_errors=True)
        return None


def _wait_for_shard(folder: Path, shard: int) -> Examples:
    """A shard that another rank builds, as soon as it is on disk."""
    start = time.monotonic()
    while (examples := _load_shard(folder, shard)) is None:
        if time.monotonic() - start > SHARD_WAIT_S:
            raise DatasetError(f"waited {SHARD_WAIT_S / 3600:.0f} h for shard {shard}, which another rank builds", folder)
        time.sleep(1.0)
    return examples

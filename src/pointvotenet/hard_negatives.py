"""Hard negatives from the classifier's own mistakes (bootstrapping; ours, not in the paper).

Before epoch ``training.mine_before_epoch`` the network, as trained so far, scores the anchors
of the training frames exactly as the detector's proposal does (the anchor grid, the anchors
worth scoring, sphere samples of ``proposal.num_points`` points). An anchor farther than one
sphere radius from every instance of the object (its sphere holds none of it) that scores
above ``training.mined_min_probability`` is a false positive. The ``mined_negatives_per_frame``
highest of each frame become negatives (class 0, kind :data:`MINED`), sphere samples of
``sampling.num_points`` points built as every other example is, and training goes on with
them. The frames a run holds out for validation are not mined, so the validation score that
picks ``best.pt`` stays comparable across the mining epoch.

Every frame is read, thinned and given its features once, for all the objects mined together
(:func:`mine_hard_negatives`); the mined examples are kept in the run folder
(``hard_negatives.npz``), so a resumed run trains on the same ones.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from pointvotenet import atomic
from pointvotenet.bop import BopDataset
from pointvotenet.config import Config
from pointvotenet.errors import InputError
from pointvotenet.features import SceneCloud, prepare_scene
from pointvotenet.keypoints import ObjectModel
from pointvotenet.neighbourhoods import sphere_neighbourhoods
from pointvotenet.proposal import PointNet, Proposer
from pointvotenet.training_data import Examples, finish_example, label_scene
from pointvotenet.transforms import apply

# Examples.kinds of a mined negative.
MINED = 6
FIELDS = ("features", "labels", "classes", "groups", "kinds")


def far_false_positives(anchors: np.ndarray, logits: np.ndarray, object_points: np.ndarray, radius: float,
                        min_probability: float, count: int) -> np.ndarray:
    """Indices of the ``count`` highest-scoring anchors farther than ``radius`` from every point
    of ``object_points`` (the posed instances; none: every anchor is far) with a probability
    above ``min_probability``, highest first."""
    far = np.ones(len(anchors), bool)
    if len(object_points):
        far = cKDTree(object_points).query(anchors, distance_upper_bound=radius)[0] > radius
    probability = 1.0 / (1.0 + np.exp(-logits.astype(np.float64)))
    picked = np.flatnonzero(far & (probability > min_probability))
    return picked[np.argsort(-logits[picked], kind="stable")][:count]


def inference_network(net, config: Config, device: str) -> PointNet:
    """The training network as the detector runs it (folded on the CPU), for scoring anchors."""
    from pointvotenet.network import FoldedPointVoteNet, torch_dtype

    dtype = torch_dtype(config.proposal.network_dtype, device)
    folded = FoldedPointVoteNet(net, dtype) if device == "cpu" else net.eval()
    return PointNet(folded, device, config.proposal)


def frame_negatives(scene: SceneCloud, model: ObjectModel, T_cam_models: list[np.ndarray], network: PointNet,
                    config: Config, use_rgb: bool, rng: np.random.Generator) -> Examples | None:
    """One frame's mined negatives of one object (None when no anchor is a false positive)."""
    t = config.training
    radius = config.sampling.radius_diagonal_factor * model.diagonal_m
    proposer = Proposer(config, network, radius)
    anchors, indices = proposer.sample(scene, rng)
    if len(anchors) == 0:
        return None
    logits = proposer.score(scene.point_features(use_rgb), indices)
    posed = np.concatenate([apply(T, model.surface_points) for T in T_cam_models]) if T_cam_models else np.zeros((0, 3))
    picked = far_false_positives(anchors, logits, posed, radius, t.mined_min_probability, t.mined_negatives_per_frame)
    if len(picked) == 0:
        return None
    # Labelled as the other examples are (a sphere's rim may touch the object's band).
    segmentation = label_scene(scene, model, T_cam_models, t.foreground_threshold_m, t.background_threshold_m)
    keep = segmentation.keep
    rows = np.concatenate([scene.point_features(use_rgb)[keep], segmentation.labels[keep, None].astype(np.float32)], 1)
    n = config.sampling.num_points
    samples = sphere_neighbourhoods(scene.points[keep], anchors[picked], radius, n, rng).indices
    built = np.stack([finish_example(rows[idx], n, t, rng) for idx in samples])
    return Examples(built[..., :-1].astype(np.float32), built[..., -1].round().astype(np.int64),
                    np.zeros(len(built), np.int64), np.full(len(built), -1, np.int64),
                    np.full(len(built), MINED, np.int8))


def mine_hard_negatives(dataset: BopDataset, split: str, nets: dict, models: dict[int, ObjectModel],
                        held_out: dict[int, set[tuple[int, int]]], config: Config, use_rgb: bool, seed: int,
                        device: str = "cpu", progress: bool = True) -> dict[int, Examples]:
    """Every object's mined negatives over the frames of ``split``, each frame prepared once.

    Args:
        nets: object id -> its :class:`~pointvotenet.network.PointVoteNet` as trained so far
            (left in eval mode).
        held_out: object id -> the ``(scene_id, im_id)`` frames it holds out for validation
            (not mined for it).
        seed: with each frame's ids, seeds the anchors' samples.
    """
    from tqdm import tqdm

    networks = {i: inference_network(net, config, device) for i, net in nets.items()}
    parts: dict[int, list[Examples]] = {i: [] for i in nets}
    f = config.features
    frames = list(dataset.frames(split))
    for frame in tqdm(frames, desc=f"mining hard negatives of {len(nets)} object(s)", unit="frame",
                      disable=not progress or not frames):
        mined_here = [i for i in nets if (frame.scene_id, frame.im_id) not in held_out.get(i, set())]
        if not mined_here:
            continue
        if use_rgb and frame.rgb_path is None:
            raise InputError("training with RGB needs colour images; this frame has none (use --no-rgb)", frame.scene_dir)
        cloud = frame.cloud(with_rgb=use_rgb)
        scene = prepare_scene(cloud.points, cloud.colors, f.normal_radius_m, f.max_neighbours, f.scene_voxel_m)
        for obj_id in mined_here:
            rng = np.random.default_rng(np.random.SeedSequence([seed, frame.scene_id, frame.im_id, obj_id, MINED]))
            poses = [i.T_cam_model for i in frame.instances if i.obj_id == obj_id]
            found = frame_negatives(scene, models[obj_id], poses, networks[obj_id], config, use_rgb, rng)
            if found is not None:
                parts[obj_id].append(found)
    return {i: Examples.concatenate(p) if p else _no_examples(config, use_rgb) for i, p in parts.items()}


def _no_examples(config: Config, use_rgb: bool) -> Examples:
    n, channels = config.sampling.num_points, 10 if use_rgb else 7
    return Examples(np.zeros((0, n, channels), np.float32), np.zeros((0, n), np.int64), np.zeros(0, np.int64),
                    np.zeros(0, np.int64), np.zeros(0, np.int8))


def save_mined(path: Path, examples: Examples) -> None:
    """Write mined negatives as one step."""
    with atomic.atomic_path(path) as tmp, open(tmp, "wb") as out:  # a file object: savez adds no suffix
        np.savez(out, **{k: getattr(examples, k) for k in FIELDS})


def load_mined(path: Path) -> Examples:
    """Mined negatives written by :func:`save_mined`."""
    try:
        with np.load(path) as data:
            return Examples(*(data[k] for k in FIELDS))
    except (OSError, ValueError, KeyError, EOFError):
        raise InputError("damaged hard-negative file; delete it and resume to mine again", path) from None

"""Scoring pose results against a BOP dataset's ground truth.

A *target* is one annotated instance of an evaluated object whose visible fraction is at
least ``min_visib`` (BOP's 0.1; instances without ``scene_gt_info`` always count). In each
frame the estimates of an object are matched to its targets greedily, highest score first,
each taking the unmatched target it fits best; a target left without an estimate is a
failure. A target is correct when its error (ADD, or ADD-S for objects with symmetries in
``models_info.json``) is below ``threshold x diameter``. Errors are measured over the model's
vertices, as bop_toolkit measures them, or on points sampled uniformly over its surface
(``surface_samples``, fixed seed). BOP's average recalls are in :mod:`pointvotenet.evaluation.bop_recall`.
"""
from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from pointvotenet.errors import InputError
from pointvotenet.evaluation.metrics import pose_error
from pointvotenet.io.bop import BopDataset, Frame
from pointvotenet.io.mesh import sample_surface
from pointvotenet.io.results import PoseRow


@dataclass
class ObjectScore:
    """The scores of one object.

    Attributes:
        metric: ``add`` or ``adds``. n: number of targets. detected: targets with an estimate.
        recall: fraction correct at each threshold (key: the threshold x diameter).
        mean_error_mm: mean ADD(-S) over the targets with an estimate (NaN if none).
    """

    obj_id: int
    metric: str
    n: int
    detected: int
    recall: dict[float, float]
    mean_error_mm: float


@dataclass
class Evaluation:
    """Per-object scores, their mean at the main threshold and the median seconds per frame."""

    objects: dict[int, ObjectScore]
    threshold: float
    median_time_s: float
    errors_m: dict[int, list[float]] = field(default_factory=dict, repr=False)

    @property
    def mean_recall(self) -> float:
        scores = [s.recall[self.threshold] for s in self.objects.values()]
        return float(np.mean(scores)) if scores else float("nan")

    @property
    def mean_error_mm(self) -> float:
        errors = [e for errs in self.errors_m.values() for e in errs if np.isfinite(e)]
        return float(np.mean(errors) * 1e3) if errors else float("nan")

    def to_json(self) -> dict:
        """The documented JSON: ``objects`` (recall, n, metric, ...), ``mean_recall``, ``median_time_s``."""
        objects = {}
        for obj_id, s in sorted(self.objects.items()):
            objects[str(obj_id)] = {"recall": s.recall[self.threshold], "n": s.n, "metric": s.metric,
                                    "detected": s.detected, "mean_error_mm": _finite_or_none(s.mean_error_mm),
                                    "recall_at": {f"{t:g}": r for t, r in s.recall.items()}}
        return {"objects": objects, "mean_recall": _finite_or_none(self.mean_recall),
                "median_time_s": _finite_or_none(self.median_time_s), "threshold_diameter": self.threshold}


def evaluate(
    dataset: BopDataset,
    rows: Sequence[PoseRow],
    split: str = "test",
    object_ids: Iterable[int] | None = None,
    scene_ids: Sequence[int] | None = None,
    im_ids: Sequence[int] | None = None,
    thresholds: Sequence[float] = (0.1,),
    min_visib: float = 0.1,
    frames: Iterable[Frame] | None = None,
    surface_samples: int = 0,
) -> Evaluation:
    """Score pose rows (metres) against the ground truth of a split.

    Args:
        object_ids: objects to evaluate (default: those the rows name).
        scene_ids, im_ids: restrict the frames (default: the whole split).
        thresholds: ADD(-S) thresholds as fractions of the diameter; the first is the main one.
        min_visib: targets need at least this visible fraction.
        frames: evaluate exactly these frames instead (then ``scene_ids``/``im_ids`` are unused).
        surface_samples: measure on this many points sampled uniformly over the surface
            (seed 0) instead of the vertices (0, BOP's way).
    """
    if not thresholds:
        raise InputError("give at least one ADD threshold")
    objects = chosen_objects(dataset, rows, object_ids)
    by_frame = estimates_by_frame(rows)
    times: dict[tuple[int, int], float] = {}
    for r in rows:
        times[(r.scene_id, r.im_id)] = max(times.get((r.scene_id, r.im_id), 0.0), r.time_s)
    points = {i: _points(dataset.load_model(i), surface_samples) for i in objects}
    errors: dict[int, list[float]] = {i: [] for i in objects}
    evaluated: set[tuple[int, int]] = set()
    for frame in frames if frames is not None else dataset.frames(split, scene_ids, im_ids):
        evaluated.add((frame.scene_id, frame.im_id))
        for obj_id in objects:
            targets = frame_targets(frame, obj_id, min_visib)
            if not targets:
                continue
            info = dataset.object(obj_id)
            estimates = by_frame.get((frame.scene_id, frame.im_id, obj_id), [])
            errors[obj_id].extend(e for e, _ in _match(estimates, targets, points[obj_id], info.symmetric))
    check_every_object_scored([i for i in objects if not errors[i]], min_visib, split, dataset)
    scores = {}
    for obj_id in objects:
        info = dataset.object(obj_id)
        e = np.array(errors[obj_id])
        finite = e[np.isfinite(e)]
        scores[obj_id] = ObjectScore(
            obj_id, "adds" if info.symmetric else "add", len(e), len(finite),
            {float(t): float(np.mean(e < t * info.diameter_m)) for t in thresholds},
            float(finite.mean() * 1e3) if len(finite) else float("nan"))
    # Over the chosen frames that have a pose (the CSV has no row, hence no time, for the others).
    chosen_times = [t for key, t in times.items() if key in evaluated]
    median_time = float(np.median(chosen_times)) if chosen_times else float("nan")
    return Evaluation(scores, float(thresholds[0]), median_time, errors)


def chosen_objects(dataset: BopDataset, rows: Sequence[PoseRow], object_ids: Iterable[int] | None) -> list[int]:
    """The objects to score: ``object_ids``, or those the rows name; each must be in the dataset."""
    objects = sorted(set(object_ids) if object_ids is not None else {r.obj_id for r in rows})
    if not objects:
        raise InputError("nothing to evaluate: the results hold no poses and no --objects were given")
    for obj_id in objects:
        dataset.object(obj_id)  # a clear error for an object the dataset lacks
    return objects


def estimates_by_frame(rows: Sequence[PoseRow]) -> dict[tuple[int, int, int], list[PoseRow]]:
    """The rows of each ``(scene_id, im_id, obj_id)``, highest score first."""
    by_frame: dict[tuple[int, int, int], list[PoseRow]] = defaultdict(list)
    for r in rows:
        by_frame[(r.scene_id, r.im_id, r.obj_id)].append(r)
    return {key: sorted(found, key=lambda r: -r.score) for key, found in by_frame.items()}


def frame_targets(frame: Frame, obj_id: int, min_visib: float) -> list:
    """The annotated instances of an object that count in a frame (instances without a
    visible fraction always do)."""
    return [g for g in frame.instances if g.obj_id == obj_id and (g.visib_fract is None or g.visib_fract >= min_visib)]


def check_every_object_scored(empty: list[int], min_visib: float, split: str, dataset: BopDataset) -> None:
    """Refuse to report a score for objects that had no target in the chosen frames."""
    if empty:
        raise InputError(f"object(s) {', '.join(map(str, empty))} have no annotated instance with a visible fraction "
                         f">= {min_visib:g} in the chosen frames of split {split!r}", dataset.root)


def check_rows_in_split(dataset: BopDataset, rows: Sequence[PoseRow], split: str, source) -> None:
    """Refuse results that name frames the split lacks: they were computed on another dataset
    or split, and scoring would count every target as missed in silence."""
    known = {(s, i) for s in dataset.scene_ids(split) for i in dataset.frame_ids(split, s)}
    unknown = sorted({(r.scene_id, r.im_id) for r in rows} - known)
    if unknown:
        scene, im = unknown[0]
        raise InputError(f"{len(unknown)} frame(s) of the results are not in split {split!r} of {dataset.root} "
                         f"(first: scene {scene}, image {im}): results of another dataset or split?", source)


def _points(mesh, surface_samples: int) -> np.ndarray:
    """The points errors are measured on: the vertices, or a seeded area-uniform sample."""
    if surface_samples > 0:
        return sample_surface(mesh, surface_samples, np.random.default_rng(0))[0]
    if len(mesh.vertices) == 0:
        raise InputError("the object model has no vertices to measure errors on")
    return mesh.vertices


def _match(estimates: list[PoseRow], targets: list, points: np.ndarray, symmetric: bool) -> list[tuple[float, PoseRow | None]]:
    """Greedy matching, best score first: ``(error m, estimate)`` per target, ``(inf, None)`` when unmatched."""
    out: list[tuple[float, PoseRow | None]] = [(float("inf"), None)] * len(targets)
    for est in estimates:
        free = [k for k in range(len(targets)) if out[k][1] is None]
        if not free:
            break
        errs = [pose_error(est.T_cam_model, targets[k].T_cam_model, points, symmetric)[0] for k in free]
        best = int(np.argmin(errs))
        out[free[best]] = (errs[best], est)
    return out


def _finite_or_none(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


@dataclass
class ProposalScore:
    """How well the proposal classifier singled out the object in one frame.

    Attributes:
        anchors: anchors scored. on_object: anchors within ``on_distance`` of the posed model.
        far: anchors farther than one diameter from the object's centre.
        far_above: the share of ``far`` anchors with an object probability above 0.5.
        rank: the best on-object anchor's rank by logit (1 = first; 0 when none is on the object).
        rank_float32: its rank by float32 probability, as ``(first, last)`` place among the
            anchors it ties with (saturated probabilities tie at 1.0).
    """

    anchors: int
    on_object: int
    far: int
    far_above: float
    rank: int
    rank_float32: tuple[int, int]


def score_proposal(anchors: np.ndarray, logits: np.ndarray, T_cam_model: np.ndarray, model_points: np.ndarray,
                   centre_model: np.ndarray, diameter: float, on_distance: float = 0.01) -> ProposalScore:
    """Score the classifier's logits of ``(A, 3)`` anchors against the true pose of the object.

    ``model_points`` (model frame, metres) stand for its surface; ``centre_model`` is its centre.
    """
    from scipy.spatial import cKDTree

    points_cam = model_points @ T_cam_model[:3, :3].T + T_cam_model[:3, 3]
    centre_cam = T_cam_model[:3, :3] @ centre_model + T_cam_model[:3, 3]
    on = cKDTree(points_cam).query(anchors)[0] <= on_distance
    far = np.linalg.norm(anchors - centre_cam, axis=1) > diameter
    p32 = (1.0 / (1.0 + np.exp(-logits.astype(np.float64)))).astype(np.float32)
    far_above = float(np.mean(p32[far] > 0.5)) if far.any() else float("nan")
    if not on.any():
        return ProposalScore(len(anchors), 0, int(far.sum()), far_above, 0, (0, 0))
    best = int(np.flatnonzero(on)[np.argmax(logits[on])])
    rank = int(np.sum(logits > logits[best])) + 1
    first = int(np.sum(p32 > p32[best])) + 1
    return ProposalScore(len(anchors), int(on.sum()), int(far.sum()), far_above, rank,
                         (first, first + int(np.sum(p32 == p32[best])) - 1))

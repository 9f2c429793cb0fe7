"""BOP's average recall of pose estimates: AR_VSD, AR_MSSD, AR_MSPD and their mean AR.

As the BOP Challenge (since 2019) defines and bop_toolkit computes them:

- **Targets:** the annotated instances of each evaluated object with a visible fraction of at
  least ``min_visib`` (BOP: 0.1). Estimates of an object in a frame are ranked by score and
  only the ``n`` best are kept, ``n`` being the number of its annotated instances there.
- **Errors** over the model's vertices: MSSD (metres) and MSPD (pixels) under every symmetry
  transform (continuous ones discretised so that no vertex moves more than 1 % of the
  diameter between steps); VSD from depth renderings of the model (ray cast through the
  pixel centres) against the frame's depth image, with ``delta`` = 15 mm and the misalignment
  tolerances tau = 0.05-0.5 x diameter.
- **Matching, per threshold:** estimates best score first, each taking the unmatched target
  with the lowest error below the threshold.
- **Recall** at a threshold is matched targets / targets, pooled over all objects (BOP's
  ``recall``); AR_MSSD averages it over theta = 0.05-0.5 x diameter, AR_MSPD over
  5-50 px x image width / 640, AR_VSD over the 10 x 10 pairs of tau and theta = 0.05-0.5. AR is
  the mean of the three. Per object the same, over that object's targets.
"""
from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from pointvotenet.evaluation.add_recall import check_every_object_scored, chosen_objects, estimates_by_frame, frame_targets
from pointvotenet.evaluation.metrics import distance_image, mspd_error, mssd_error, vsd_from_distances
from pointvotenet.io.bop import BopDataset, Frame
from pointvotenet.io.results import PoseRow

VSD_DELTA_M = 0.015
VSD_TAUS = np.arange(0.05, 0.51, 0.05)  # x diameter
VSD_THRESHOLDS = np.arange(0.05, 0.51, 0.05)
MSSD_THRESHOLDS = np.arange(0.05, 0.51, 0.05)  # x diameter
MSPD_THRESHOLDS = np.arange(5, 51, 5)  # pixels at an image width of 640
MAX_SYMMETRY_STEP = 0.01  # largest vertex displacement between discretisation steps, x diameter


@dataclass
class AverageRecall:
    """The three average recalls of one object (or of all, pooled) and its target count."""

    vsd: float
    mssd: float
    mspd: float
    targets: int

    @property
    def ar(self) -> float:
        return float(np.mean([self.vsd, self.mssd, self.mspd]))

    def to_json(self) -> dict:
        return {"ar": self.ar, "ar_vsd": self.vsd, "ar_mssd": self.mssd, "ar_mspd": self.mspd, "targets": self.targets}


@dataclass
class BopRecall:
    """The pooled average recalls (BOP's headline numbers) and those of each object."""

    overall: AverageRecall
    objects: dict[int, AverageRecall]

    def to_json(self) -> dict:
        return {**self.overall.to_json(), "objects": {str(i): a.to_json() for i, a in sorted(self.objects.items())}}


class _Hits:
    """Matched-target counts of one object at every threshold of the three errors."""

    def __init__(self) -> None:
        self.targets = 0
        self.vsd = np.zeros((len(VSD_TAUS), len(VSD_THRESHOLDS)), dtype=np.int64)
        self.mssd = np.zeros(len(MSSD_THRESHOLDS), dtype=np.int64)
        self.mspd = np.zeros(len(MSPD_THRESHOLDS), dtype=np.int64)

    def __iadd__(self, other: "_Hits") -> "_Hits":
        self.targets += other.targets
        self.vsd += other.vsd
        self.mssd += other.mssd
        self.mspd += other.mspd
        return self

    def recall(self) -> AverageRecall:
        n = max(self.targets, 1)  # no targets: recall 0, as bop_toolkit's calc_recall
        return AverageRecall(float(self.vsd.mean() / n), float(self.mssd.mean() / n), float(self.mspd.mean() / n),
                             self.targets)


def symmetry_step_deg() -> float:
    """BOP's discretisation of continuous symmetries: ceil(pi / 0.01) steps per turn."""
    return 360.0 / int(np.ceil(np.pi / MAX_SYMMETRY_STEP))


def match_count(errors: np.ndarray, threshold: float) -> int:
    """Targets matched at one threshold: ``errors (E, G)``, rows in descending score order.

    Each estimate in turn takes the unmatched target with its lowest error below the threshold.
    """
    free = np.ones(errors.shape[1], dtype=bool)
    for row in errors:
        candidates = np.flatnonzero(free & (row < threshold))
        if len(candidates):
            free[candidates[np.argmin(row[candidates])]] = False
    return int((~free).sum())


def evaluate_bop(
    dataset: BopDataset,
    rows: Sequence[PoseRow],
    split: str = "test",
    object_ids: Iterable[int] | None = None,
    scene_ids: Sequence[int] | None = None,
    im_ids: Sequence[int] | None = None,
    min_visib: float = 0.1,
    delta: float = VSD_DELTA_M,
    frames: Iterable[Frame] | None = None,
) -> BopRecall:
    """BOP's average recalls of pose rows (metres) on the ground truth of a split.

    Arguments as :func:`pointvotenet.evaluation.add_recall.evaluate`; ``delta`` is VSD's visibility
    tolerance in metres.
    """
    from pointvotenet.synth.render import MeshDepth

    objects = chosen_objects(dataset, rows, object_ids)
    infos = {i: dataset.object(i) for i in objects}
    by_frame = estimates_by_frame(rows)
    meshes = {i: dataset.load_model(i) for i in objects}
    renderers = {i: MeshDepth(meshes[i]) for i in objects}
    symmetries = {i: infos[i].symmetry_transforms(symmetry_step_deg()) for i in objects}
    hits = {i: _Hits() for i in objects}
    for frame in frames if frames is not None else dataset.frames(split, scene_ids, im_ids):
        depth = None
        for obj_id in objects:
            targets = frame_targets(frame, obj_id, min_visib)
            if not targets:
                continue
            if depth is None:
                depth = frame.depth_m()
                distance = distance_image(depth, frame.camera.K)
            instances = sum(g.obj_id == obj_id for g in frame.instances)
            estimates = by_frame.get((frame.scene_id, frame.im_id, obj_id), [])[:instances]
            hits[obj_id] += _frame_hits(estimates, targets, distance, frame.camera.K, infos[obj_id].diameter_m,
                                        meshes[obj_id].vertices, symmetries[obj_id], renderers[obj_id], delta)
    check_every_object_scored([i for i in objects if hits[i].targets == 0], min_visib, split, dataset)
    pooled = _Hits()
    for h in hits.values():
        pooled += h
    return BopRecall(pooled.recall(), {i: h.recall() for i, h in hits.items()})


def _frame_hits(estimates: list[PoseRow], targets: list, distance: np.ndarray, K: np.ndarray, diameter: float,
                vertices: np.ndarray, symmetries: np.ndarray, renderer, delta: float) -> _Hits:
    """Matched counts of one object in one frame at every threshold (``distance``: the frame's
    depth image as a distance image)."""
    out = _Hits()
    out.targets = len(targets)
    if not estimates:
        return out
    height, width = distance.shape

    def rendered(T_cam_model: np.ndarray) -> np.ndarray:
        return distance_image(renderer.render(T_cam_model, K, width, height), K)

    gt_distances = [rendered(g.T_cam_model) for g in targets]
    vsd = np.empty((len(estimates), len(targets), len(VSD_TAUS)))
    mssd = np.empty((len(estimates), len(targets)))
    mspd = np.empty((len(estimates), len(targets)))
    for e, est in enumerate(estimates):
        est_distance = rendered(est.T_cam_model)
        for g, gt in enumerate(targets):
            vsd[e, g] = vsd_from_distances(distance, est_distance, gt_distances[g], delta, VSD_TAUS, diameter)
            mssd[e, g] = mssd_error(est.T_cam_model, gt.T_cam_model, vertices, symmetries)
            mspd[e, g] = mspd_error(est.T_cam_model, gt.T_cam_model, vertices, symmetries, K)
    for i in range(len(VSD_TAUS)):
        for j, theta in enumerate(VSD_THRESHOLDS):
            out.vsd[i, j] = match_count(vsd[:, :, i], theta)
    out.mssd[:] = [match_count(mssd, t * diameter) for t in MSSD_THRESHOLDS]
    out.mspd[:] = [match_count(mspd, t * width / 640) for t in MSPD_THRESHOLDS]
    return out

"""The detection threshold of a run, calibrated on frames the network never saw.

l_loc = l_geometric * l_color / s_KDE has no fixed scale: s_KDE grows with the number of
correspondences and depends on the voting settings, so a threshold that keeps the right
poses and drops the false ones differs per object and per inference preset. Calibration runs
the detector, with no threshold, on the run's validation frames (held out of training, the
object present) and on frames of the split without the object. A best pose on a frame with
the object is *right* when its ADD (ADD-S for symmetric objects) is under
``max_error_diameter`` of the diameter, *wrong* otherwise; any pose on a frame without the
object is *false*. The threshold keeps the most right poses minus false ones (ties: the
larger, for recall), placed halfway (geometrically) to the next loss above, and at most
``margin`` times the largest kept one. Wrong poses on frames with the object do not set it:
they are the pose estimator's errors, their losses mingle with the right ones', and a
threshold fitted between the two on 30 frames drops right poses on new frames (measured on
the drill). The threshold is an artefact of the run: ``calibration.json`` holds it with the
epoch of the checkpoint it was calibrated for and what it was chosen from; the detector
applies it to that checkpoint (:func:`~pointvotenet.layout.stored_calibration`). Calibration writes nothing
else, so a run folder is never left half-calibrated.

A dataset in which every frame shows the object has no frame without it. With
``calibration.erase_object`` each validation frame is then also run with the object erased
(:func:`erase_object`: its pixels get no depth), and the best pose there counts as false.

With ``calibration.acceptor`` (the ``cpu`` and ``fast`` presets) calibration also fits an
:class:`~pointvotenet.detection.acceptance.Acceptor` on the right best poses against the false ones (the
validation frames are then also run with the object erased), stored beside the threshold; the
detector lets it decide instead of the threshold.
"""
from __future__ import annotations

import json
import os
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from pointvotenet import atomic
from pointvotenet.atomic import check_output_file
from pointvotenet.config import loss_name
from pointvotenet.detection.acceptance import MIN_EACH, Acceptor, fit
from pointvotenet.errors import InputError
from pointvotenet.evaluation.metrics import pose_error
from pointvotenet.io.bop import BopDataset, Frame
from pointvotenet.layout import RunFolder


@dataclass
class Calibration:
    """A calibrated threshold and what it was chosen from: the l_loc of each frame's best pose,
    right or wrong where the object is, false where it is not."""

    max_l_loc: float
    right: list[float]
    wrong: list[float]
    false: list[float]
    present_frames: int
    absent_frames: int
    no_pose_frames: int
    acceptor: Acceptor | None = None
    accepted: tuple[int, int, int] = (0, 0, 0)  # right, wrong and false poses the acceptor reports

    @property
    def kept_right(self) -> int:
        return int(np.sum(np.asarray(self.right) <= self.max_l_loc))

    @property
    def kept_wrong(self) -> int:
        return int(np.sum(np.asarray(self.wrong) <= self.max_l_loc))

    @property
    def kept_false(self) -> int:
        return int(np.sum(np.asarray(self.false) <= self.max_l_loc))

    def summary(self) -> str:
        text = (f"max l_loc {self.max_l_loc:.3g}: of the {self.present_frames} validation frames with the object, keeps "
                f"{self.kept_right} of {len(self.right)} right poses and {self.kept_wrong} of {len(self.wrong)} wrong ones; "
                f"of the {self.absent_frames} frames without it, {self.kept_false} of {len(self.false)} false poses "
                f"({self.no_pose_frames} frames gave no pose)")
        if self.acceptor is not None:
            text += (f"; the acceptor, which decides instead, accepts {self.accepted[0]} of the {len(self.right)} right "
                     f"poses and {self.accepted[2]} of the {len(self.false)} false ones at probability >= "
                     f"{self.acceptor.min_probability:g}")
        return text


def choose_threshold(right: np.ndarray, false: np.ndarray, margin: float) -> float:
    """The l_loc threshold that keeps the most right poses minus false ones; ``inf`` when
    no threshold keeps more right than false poses (then verification does not separate)."""
    right, false = np.asarray(right, float), np.asarray(false, float)
    if len(right) == 0:
        return float("inf")
    values = np.unique(np.concatenate([right, false]))
    gain = np.searchsorted(np.sort(right), values, "right") - np.searchsorted(np.sort(false), values, "right")
    best = int(np.flatnonzero(gain == gain.max())[-1])
    if gain[best] <= 0:
        return float("inf")
    kept = values[best]
    above = values[best + 1] if best + 1 < len(values) else np.inf
    return float(min(np.sqrt(kept * above), margin * kept))


def write_validation_frames(run_dir: Path, split: str, frames: list[Frame]) -> None:
    """Record the frames a run held out for validation (read by :func:`calibrate_run`)."""
    atomic.write_text(RunFolder(Path(run_dir)).validation_frames, json.dumps(
        {"split": split, "frames": [[f.scene_id, f.im_id] for f in frames]}) + "\n")


def read_validation_frames(run_dir: Path) -> tuple[str, list[tuple[int, int]]]:
    path = RunFolder(Path(run_dir)).validation_frames
    if not path.is_file():
        raise InputError("the run has no record of its validation frames (trained by an older version): retrain", path)
    try:
        data = json.loads(path.read_text())
        return str(data["split"]), [(int(s), int(i)) for s, i in data["frames"]]
    except (ValueError, KeyError, TypeError):
        raise InputError("not a validation frame list written by pointvotenet train", path) from None


def erase_object(frame: Frame, obj_id: int, model_points: np.ndarray, distance_m: float) -> np.ndarray:
    """The frame's depth image (metres) with no depth where an annotated instance of ``obj_id``
    is seen: every pixel whose point lies within ``distance_m`` of a posed copy of
    ``model_points``. The frame as it would look without the object, but for the hole."""
    from scipy.spatial import cKDTree

    from pointvotenet.geometry.transforms import apply
    from pointvotenet.io.cloud import depth_to_cloud

    depth = frame.depth_m()
    poses = [i.T_cam_model for i in frame.instances if i.obj_id == obj_id]
    if not poses or not np.any(depth > 0):
        return depth
    cloud = depth_to_cloud(depth, frame.camera.K, source=frame.depth_path)
    posed = np.concatenate([apply(T, model_points) for T in poses])
    near = cKDTree(posed).query(cloud.points, distance_upper_bound=distance_m, workers=-1)[0] < distance_m
    erased = depth.copy()
    erased[cloud.pixels[near, 0], cloud.pixels[near, 1]] = 0.0
    return erased


def _detect_erased(detector, frame: Frame, distance_m: float):
    """The detector on ``frame`` with its object erased (:func:`erase_object`); the hole has
    no depth for the occlusion test too (filling it with the frame's farthest depth instead
    gave the same eight thresholds of the LM-O set, docs/results.md)."""
    depth = erase_object(frame, detector.object_id, detector.model.surface_points, distance_m)
    if not np.any(depth > 0):
        return []
    return detector.detect(frame.cloud(detector.use_rgb, depth), frame.camera.K, (depth.shape[1], depth.shape[0]), 1,
                           depth_m=depth).detections


def _best_pose(detector, frame: Frame, has_object: bool | None, erase_distance_m: float | None):
    """The detector's best pose on ``frame``, every verified pose reported (None: no pose);
    ``has_object`` None: with the object erased."""
    from pointvotenet.detection.detector import everything_reported

    with everything_reported(detector):
        found = _detect_erased(detector, frame, erase_distance_m) if has_object is None else \
            detector.detect_frame(frame).detections
    return found[0] if found else None


def calibrate(detector, present: list[Frame], absent: list[Frame], symmetric: bool, max_error_diameter: float,
              margin: float, progress: bool = True, wrong_as_false: bool = False,
              erase_distance_m: float | None = None, min_probability: float | None = None,
              workers: int = 1) -> Calibration:
    """Run ``detector`` (its threshold lifted) on the frames and choose its threshold; with
    ``wrong_as_false`` the wrong best poses on frames with the object count as false ones;
    with ``erase_distance_m`` every frame with the object is also run with the object erased
    (its points within that distance), and the best pose there counts as false. With
    ``min_probability``, an :class:`~pointvotenet.detection.acceptance.Acceptor` is also fitted on the
    right poses against the false ones, and reports poses of at least that probability.

    With ``workers`` > 1 the frames are detected by that many processes
    (:func:`~pointvotenet.workers.in_workers`), each building the detector again from its
    checkpoint, device and seed: ``detector`` must be one built that way with its preset
    unchanged, as :func:`calibrate_run` builds it. The poses are those of one process; their
    losses can differ in the last digits (the network's sums round with the thread count)."""
    from tqdm import tqdm

    from pointvotenet.workers import in_workers

    model, obj_id = detector.model, detector.object_id
    if not present:  # no right pose to keep: the threshold would be infinite, and the run "calibrated"
        raise InputError(f"calibrating object {obj_id} needs at least one validation frame with the object; got none",
                         detector.checkpoint_path.parent)
    right, wrong, false, no_pose = [], [], [], 0
    frames = [(f, True) for f in present] + [(f, False) for f in absent]
    if erase_distance_m is not None:
        frames += [(f, None) for f in present]  # None: the object erased
    items = [(frame, has_object, erase_distance_m) for frame, has_object in frames]
    if workers > 1:
        options = dict(run=str(detector.checkpoint_path), device=detector.device, seed=detector.seed)
        poses = in_workers("pointvotenet.detection.detector:Detector", options,
                           "pointvotenet.training.calibration:_best_pose", items, workers,
                           failure="a calibration worker process stopped before its frames were done")
    else:
        poses = (_best_pose(detector, *item) for item in items)
    for (frame, has_object), best in tqdm(zip(frames, poses), total=len(frames), desc=f"calibrating obj {obj_id}",
                                          unit="frame", disable=not progress):
        if best is None:
            no_pose += 1
            continue
        if has_object is not True:
            false.append(best)
            continue
        targets = [i.T_cam_model for i in frame.instances if i.obj_id == obj_id]
        error = min(pose_error(best.T_cam_model, T, model.surface_points, symmetric)[0] for T in targets)
        (right if error < max_error_diameter * model.diameter_m else wrong).append(best)
    negatives = false + wrong if wrong_as_false else false
    threshold = choose_threshold(np.array([d.l_loc for d in right]), np.array([d.l_loc for d in negatives]), margin)
    erased = len(present) if erase_distance_m is not None else 0
    result = Calibration(threshold, *([d.l_loc for d in kind] for kind in (right, wrong, false)), len(present),
                         len(absent) + erased, no_pose)
    if min_probability is not None:
        result.acceptor = fit(right, negatives, min_probability)
        if result.acceptor is not None:
            result.accepted = tuple(sum(map(result.acceptor.accepts, kind)) for kind in (right, wrong, false))
    return result


def calibrate_run(run_dir: str | Path, dataset_dir: str | Path, max_absent: int | None = None, device: str = "cpu",
                  seed: int = 0, progress: bool = True, wrong_as_false: bool | None = None,
                  erase_object: bool | None = None, acceptor: bool | None = None, workers: int = 1) -> Calibration:
    """Calibrate a run folder on its validation frames of ``dataset_dir`` and store the threshold
    (and the acceptor).

    Args:
        run_dir: a folder written by ``pointvotenet train`` (with its validation frame list).
        dataset_dir: the BOP dataset it was trained on.
        max_absent: at most this many frames of the split without the object, evenly spread
            (None: the run's ``calibration.absent_frames``).
        wrong_as_false: count wrong best poses as false ones (None: the run's
            ``calibration.wrong_as_false``).
        erase_object: also run every validation frame with the object erased, its best pose
            false (None: the run's ``calibration.erase_object``); the erased points are those
            within ``training.background_threshold_m`` of the posed model.
        acceptor: also fit the :class:`~pointvotenet.detection.acceptance.Acceptor`, which then decides
            instead of the threshold (None: the run's ``calibration.acceptor``); its false poses
            come from frames without the object and from the validation frames with the object
            erased, so it turns ``erase_object`` on.
    """
    from pointvotenet.detection.detector import Detector
    from pointvotenet.evaluation.benchmark import frames_without_object

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise InputError("expected a run folder written by 'pointvotenet train'", run_dir)
    split, ids = read_validation_frames(run_dir)
    run = RunFolder(run_dir)
    if not ids:
        raise InputError("lists no validation frame (training had too few frames to hold one out): calibration "
                         "needs frames with the object that training did not see; train on more frames",
                         run.validation_frames)
    check_output_file(run.calibration)
    if run.calibration.exists() and not os.access(run.calibration, os.W_OK):
        raise InputError("is not writable; calibration rewrites it", run.calibration)
    dataset = BopDataset(dataset_dir)
    detector = Detector(run_dir, None, device, seed)
    obj_id = detector.object_id
    wanted = set(ids)
    frames = list(dataset.frames(split))
    present = [f for f in frames if (f.scene_id, f.im_id) in wanted]
    if len(present) < len(wanted):
        raise InputError(f"holds {len(present)} of the run's {len(wanted)} validation frames: is it the training dataset?",
                         dataset.root / split)
    for frame in present:
        frame.check_images(need_rgb=detector.use_rgb)
    v = detector.config.calibration
    if max_absent is None:
        max_absent = v.absent_frames
    if wrong_as_false is None:
        wrong_as_false = v.wrong_as_false
    if acceptor is None:
        acceptor = v.acceptor
    if erase_object is None:
        erase_object = v.erase_object
    erase_object = erase_object or acceptor  # the acceptor's false poses come from the erased frames
    without = frames_without_object(dataset, split, obj_id)
    absent = [without[i] for i in np.unique(np.linspace(0, len(without) - 1, min(max_absent, len(without))).astype(int))] \
        if without else []
    result = calibrate(detector, present, absent, dataset.object(obj_id).symmetric, v.error_diameter,
                       v.margin, progress, wrong_as_false,
                       detector.config.training.background_threshold_m if erase_object else None,
                       v.min_probability if acceptor else None, workers)
    # What the acceptor and the threshold were fitted against: the false poses, and with
    # wrong_as_false the wrong ones too.
    negatives = f"{len(result.false)} false on frames without the object" + (
        f" and {len(result.wrong)} wrong ones counted as false" if wrong_as_false else "")
    if acceptor and result.acceptor is None:
        warnings.warn(f"run {run_dir}: fewer than {MIN_EACH} right or false poses ({len(result.right)} right, "
                      f"{negatives}): no acceptor, the l_loc threshold decides", stacklevel=2)
    if not np.isfinite(result.max_l_loc):
        warnings.warn(f"run {run_dir}: no threshold keeps more right poses than false ones ({len(result.right)} right "
                      f"on validation frames, {negatives}); every verified pose will be reported", stacklevel=2)
    report = asdict(result) | {"max_l_loc": result.max_l_loc if np.isfinite(result.max_l_loc) else None,
                               "kept_right": result.kept_right, "kept_wrong": result.kept_wrong, "kept_false": result.kept_false,
                               "checkpoint_epoch": detector.checkpoint.epoch, "loss": loss_name(detector.config.verification),
                               "wrong_as_false": wrong_as_false,
                               "erase_object": erase_object,
                               "acceptor": None if result.acceptor is None else result.acceptor.to_json()}
    atomic.write_text(run.calibration, json.dumps(report, indent=1) + "\n")
    return result


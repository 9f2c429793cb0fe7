"""Every object of a model set in one pass over a frame.

The frame is read once and its scene stage (thinning, normals, curvature, the k-d tree) runs
once for all detectors that share its settings (:attr:`Detector.scene_key`); then each
object's own stages run (anchors sized to its diameter, its networks, voting, ICP,
verification). A single run folder is a model set of one.

With ``object_workers`` the objects are shared among that many lasting worker processes
(:class:`~pointvotenet.workers.Worker`), each holding its objects' detectors and running the
scene stage for them itself: one frame's objects side by side, for the time of a frame rather
than the frames per hour (``detect --workers`` runs whole frames side by side instead).
"""
from __future__ import annotations

import time
import warnings
import weakref
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pointvotenet.detection.depth_check import claims_overlap
from pointvotenet.detection.detector import Detection, Detector
from pointvotenet.errors import InputError, PointVoteNetError
from pointvotenet.io.bop import Frame
from pointvotenet.io.cloud import PointCloud
from pointvotenet.io.results import PoseRow
from pointvotenet.layout import ModelSet, is_model_set
from pointvotenet.workers import Worker, threads_per_worker


@dataclass
class FrameDetections:
    """The detections of every object in one frame, the seconds per stage summed over the
    objects, and the frame's total seconds (reading it included, for :meth:`detect_frame`)."""

    detections: dict[int, list[Detection]]
    timings: dict[str, float] = field(default_factory=dict)
    seconds: float = 0.0

    def all(self) -> list[Detection]:
        return [d for dets in self.detections.values() for d in dets]

    def rows(self, scene_id: int, im_id: int) -> list[PoseRow]:
        """BOP result rows of this frame, every object's; BOP wants one time per image, the same
        on every row of it: the frame's total seconds for all objects."""
        return [PoseRow(scene_id, im_id, d.object_id, d.score, d.T_cam_model, self.seconds) for d in self.all()]


class ModelSetDetector:
    """The detectors of a model-set folder (or of one run folder), used together.

    Args:
        path: a model set written by ``train --objects`` or a run folder.
        preset_name, device, seed, network_dtype: as :class:`Detector`'s, for every object.
        skip_broken: detect with the readable runs when some are broken (with a warning);
            without it a broken run stops with an error naming it.
        max_l_loc: report only poses with l_loc at most this, for every object, instead of
            the calibrated acceptor or threshold (None: each
            run's calibrated threshold, or none with ``preset_name``).
        max_depth_m: detect only in the points at most this far in front of the camera
            (metres, :meth:`PointCloud.within_depth`); the occlusion test still sees the whole
            depth image. None: every point.
        object_workers: share the objects among this many worker processes (each loads its
            objects' runs and uses cores / workers threads; the same poses as one process,
            their losses in the last digits): one frame's objects side by side. 1: all here.
            Stop them with :meth:`close` (or a ``with`` block); they stop with the detector too.
        objects: of a model set, load only the runs of these object ids (None: every run);
            what each object worker loads.

    Raises:
        InputError: no run, a broken run (without ``skip_broken``), runs of different presets,
            a ``max_l_loc`` or ``max_depth_m`` that is not positive, ``object_workers`` below 1,
            or ``objects`` with an id the set has no run of (or with a run folder).
    """

    def __init__(self, path: str | Path, preset_name: str | None = None, device: str = "cpu", seed: int = 0,
                 skip_broken: bool = False, network_dtype: str | None = None, max_l_loc: float | None = None,
                 max_depth_m: float | None = None, object_workers: int = 1, objects: Sequence[int] | None = None):
        for name, value in (("max_l_loc", max_l_loc), ("max_depth_m", max_depth_m)):
            if value is not None and not value > 0:
                raise InputError(f"{name} must be positive, got {value}")
        if object_workers < 1:
            raise InputError(f"object_workers must be at least 1, got {object_workers}")
        self.max_depth_m = max_depth_m
        path = Path(path)
        one_run = not is_model_set(path)
        if one_run and objects is not None:
            raise InputError("is a run folder; choosing objects needs a model set", path)
        runs = {} if one_run else ModelSet(path).runs()
        if objects is not None:
            missing = sorted(set(objects) - set(runs))
            if missing:
                raise InputError(f"holds no run of object(s) {', '.join(map(str, missing))}", path)
            runs = {i: run for i, run in runs.items() if i in objects}
        folders = [path] if one_run else [run.root for run in runs.values()]
        if not folders:
            raise InputError("holds no run folder obj_XXXXXX; expected a model set or a run folder", path)
        detectors, broken = [], []
        for folder in folders:
            try:
                detectors.append(Detector(folder, preset_name, device, seed, network_dtype))
            except PointVoteNetError as exc:
                if one_run:  # its own error, naming its file
                    raise
                broken.append(str(exc))
        if broken and (not skip_broken or not detectors):
            more = f" (and {len(broken) - 1} more)" if len(broken) > 1 else ""
            raise InputError(f"a run of the model set cannot be used: {broken[0]}{more}; "
                             "pass --skip-broken to detect with the others", path)
        for message in broken:
            warnings.warn(f"skipped a broken run: {message}", stacklevel=2)
        presets = sorted({d.config.name for d in detectors})
        if len(presets) > 1:
            raise InputError(f"mixes runs of the presets {', '.join(presets)}; a model set is trained with one preset", path)
        ids = [d.object_id for d in detectors]
        if len(set(ids)) < len(ids):
            raise InputError("holds two runs of the same object", path)
        if max_l_loc is not None:  # an l_loc threshold asked for: it decides, not the calibrated acceptor
            for detector in detectors:
                detector.config.verification.max_l_loc = max_l_loc
                detector.acceptor = None
        self.detectors: dict[int, Detector] = {d.object_id: d for d in sorted(detectors, key=lambda d: d.object_id)}
        self._workers: list[Worker] = []
        count = min(object_workers, len(self.detectors))
        if count > 1:
            ids = list(self.detectors)
            options = dict(path=str(path), preset_name=preset_name, device=device, seed=seed, skip_broken=skip_broken,
                           network_dtype=network_dtype, max_l_loc=max_l_loc, max_depth_m=max_depth_m)
            self._workers = [Worker("pointvotenet.detection.model_set:ModelSetDetector", options | {"objects": ids[k::count]},
                                    threads_per_worker(count), "an object worker process stopped")
                             for k in range(count)]
            self._stop = weakref.finalize(self, _close_workers, self._workers)

    def close(self) -> None:
        """Stop the object workers (nothing to do without them); the detector then runs every object here."""
        if self._workers:
            self._stop()
            self._workers = []

    def __enter__(self) -> "ModelSetDetector":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def use_rgb(self) -> bool:
        return any(d.use_rgb for d in self.detectors.values())

    def detect(self, cloud: PointCloud, K: np.ndarray | None = None, image_size: tuple[int, int] | None = None,
               max_instances: int = 1, depth_m: np.ndarray | None = None) -> FrameDetections:
        """Every object in one cloud: the scene stage once per group of equal settings, the
        observed image once (for the depth comparison), then each object's stages, and with
        ``verification.exclusive_pixels`` one decision across the objects (:func:`exclusive`)."""
        found = self._every_object("detections", cloud, K, image_size, depth_m, max_instances)
        if any(d.config.verification.exclusive_pixels for d in self.detectors.values()):
            found.detections = exclusive(found.detections, min(d.config.verification.conflict_overlap
                                                               for d in self.detectors.values()))
        return found

    def candidates(self, cloud: PointCloud, K: np.ndarray | None = None, image_size: tuple[int, int] | None = None,
                   depth_m: np.ndarray | None = None, top_k: int | None = None) -> FrameDetections:
        """Every object's verified poses, one per anchor of its ``top_k`` (default
        ``proposal.top_k``) and voting mode, whatever their l_loc, each compared with the depth image
        (:meth:`Detector.candidates`): what the verification chose from."""
        return self._every_object("candidates", cloud, K, image_size, depth_m, top_k)

    def _every_object(self, kind: str, cloud: PointCloud, K, image_size, depth_m, arg) -> FrameDetections:
        """:meth:`_each_object` here, or in the object workers side by side (their detections
        joined in object order, their stage times summed; ``seconds`` the wall clock's)."""
        if not self._workers:
            return self._each_object(kind, cloud, K, image_size, depth_m, arg)
        start = time.perf_counter()
        self._check_cloud(cloud)  # refused here, before any work; the workers do not check it again
        futures = [w.submit("pointvotenet.detection.model_set:_in_object_worker", kind, cloud, K, image_size, depth_m, arg)
                   for w in self._workers]
        parts = [w.result(f) for w, f in zip(self._workers, futures)]
        detections = {i: d for part in parts for i, d in part.detections.items()}
        timings: dict[str, float] = {}
        for part in parts:
            for stage, seconds in part.timings.items():
                timings[stage] = timings.get(stage, 0.0) + seconds
        return FrameDetections({i: detections[i] for i in self.detectors if i in detections}, timings,
                               time.perf_counter() - start)

    def _check_cloud(self, cloud: PointCloud) -> None:
        """Refuse a cloud that a detector of the set cannot use (checked once per kind of check)."""
        for detector in {d.use_rgb: d for d in self.detectors.values()}.values():  # what a check depends on
            detector.check_cloud(cloud)

    def _each_object(self, kind: str, cloud: PointCloud, K, image_size, depth_m, arg,
                     checked: bool = False) -> FrameDetections:
        """Every object's ``detections`` (``arg``: the instances per object) or ``candidates``
        (``arg``: the anchors' top_k), what they share made once: the scene stage per group of
        equal settings, and the observed image when a detector's l_loc reads it (for
        candidates, always). ``checked``: the cloud was checked already (by the parent of an
        object worker)."""
        start = time.perf_counter()
        if not checked:
            self._check_cloud(cloud)
        timings: dict[str, float] = {}
        if self.max_depth_m is not None:
            cloud = cloud.within_depth(self.max_depth_m)
            if len(cloud) == 0:  # nothing within the working range: no pose, not an error
                return FrameDetections({obj_id: [] for obj_id in self.detectors}, timings, time.perf_counter() - start)
        prepared = {}
        detections = {}
        observed = None
        for obj_id, detector in self.detectors.items():
            key = detector.scene_key
            if key not in prepared:
                clock = time.perf_counter()
                prepared[key] = detector.prepare(cloud)
                timings["features"] = timings.get("features", 0.0) + time.perf_counter() - clock
            if observed is None and (kind == "candidates" or detector.verifier.uses_depth):  # once per frame, for every object
                clock = time.perf_counter()
                observed = detector.observe(cloud, K, image_size, depth_m)
                timings["verification"] = timings.get("verification", 0.0) + time.perf_counter() - clock
            if kind == "detections":
                result = detector.detect(cloud, K, image_size, arg, depth_m, prepared=prepared[key], observed=observed)
                detections[obj_id], stages = result.detections, result.timings
            else:
                detections[obj_id], stages = detector.candidates(cloud, K, image_size, depth_m, prepared[key],
                                                                 observed=observed, top_k=arg, depth_check=True)
            for stage, seconds in stages.items():
                timings[stage] = timings.get(stage, 0.0) + seconds
        return FrameDetections(detections, timings, time.perf_counter() - start)

    def detect_frame(self, frame: Frame, max_instances: int = 1, candidates_top_k: int | None = None) -> FrameDetections:
        """Every object in one BOP frame, read once; ``seconds`` includes the reading. With
        ``candidates_top_k``, every object's candidates from that many anchors instead
        (:meth:`candidates`)."""
        start = time.perf_counter()
        if self.use_rgb:
            frame.require_rgb()
        depth = frame.depth_m()
        cloud = frame.cloud(self.use_rgb, depth)
        size = (depth.shape[1], depth.shape[0])
        if candidates_top_k is not None:
            result = self.candidates(cloud, frame.camera.K, size, depth, candidates_top_k)
        else:
            result = self.detect(cloud, frame.camera.K, size, max_instances, depth)
        result.seconds = time.perf_counter() - start
        return result


def exclusive(detections: dict[int, list[Detection]], max_overlap: float) -> dict[int, list[Detection]]:
    """One decision per frame across objects: of two poses of different objects whose inlier
    pixels overlap by more than ``max_overlap`` of the smaller claim
    (:func:`~pointvotenet.detection.depth_check.claims_overlap`), only the better-explained one stays
    (the larger share of its silhouette explained; without a depth comparison, a pose is kept)."""
    ranked = sorted((d for dets in detections.values() for d in dets if d.depth is not None),
                    key=lambda d: -d.depth.explained)
    kept: list[Detection] = []
    dropped: set[int] = set()
    for det in ranked:
        if any(k.object_id != det.object_id and claims_overlap(k.depth, det.depth) > max_overlap for k in kept):
            dropped.add(id(det))
        else:
            kept.append(det)
    return {obj_id: [d for d in dets if id(d) not in dropped] for obj_id, dets in detections.items()}


def _in_object_worker(group: ModelSetDetector, kind: str, cloud: PointCloud, K, image_size, depth_m, arg) -> FrameDetections:
    return group._each_object(kind, cloud, K, image_size, depth_m, arg, checked=True)


def _close_workers(workers: list[Worker]) -> None:
    for worker in workers:
        worker.close()

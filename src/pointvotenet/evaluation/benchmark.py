"""Running pose estimators over the frames of a BOP split, and comparing them on one table.

Every method is a function from a :class:`~pointvotenet.io.bop.Frame` to poses, best first;
:func:`run_frames` times it per frame (reading the images included, alike for all) and
turns its output into BOP result rows, which :func:`~pointvotenet.evaluation.add_recall.evaluate`
scores the same way whichever method made them.
"""
from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from pointvotenet.evaluation.add_recall import Evaluation, evaluate
from pointvotenet.io.bop import BopDataset, Frame
from pointvotenet.io.results import PoseRow

Estimator = Callable[[Frame], list[tuple[np.ndarray, float]]]
"""A method: a frame to ``(T_cam_model (4, 4) metres, score)`` pairs, best first."""


@dataclass
class MethodRun:
    """One method's poses on the frames, its seconds per frame and its set-up seconds."""

    name: str
    rows: list[PoseRow]
    frame_seconds: list[float]
    setup_seconds: float = 0.0

    @property
    def median_seconds(self) -> float:
        return float(np.median(self.frame_seconds)) if self.frame_seconds else float("nan")


def frames_with_object(dataset: BopDataset, split: str, obj_id: int, scene_ids: Sequence[int] | None = None,
                       im_ids: Sequence[int] | None = None, min_visib: float = 0.1, max_frames: int | None = None) -> list[Frame]:
    """Frames of a split where ``obj_id`` is annotated with at least ``min_visib`` visible."""
    frames = [f for f in dataset.frames(split, scene_ids, im_ids)
              if any(i.obj_id == obj_id and (i.visib_fract is None or i.visib_fract >= min_visib) for i in f.instances)]
    return frames[:max_frames]


def frames_without_object(dataset: BopDataset, split: str, obj_id: int) -> list[Frame]:
    """Frames of a split where ``obj_id`` is not annotated at all (any pose there is false)."""
    return [f for f in dataset.frames(split) if all(i.obj_id != obj_id for i in f.instances)]


def run_frames(name: str, estimate: Estimator, frames: Sequence[Frame], obj_id: int, max_instances: int = 1,
               progress: bool = True) -> MethodRun:
    """Run one method over frames: its best ``max_instances`` poses per frame as rows."""
    from tqdm import tqdm

    rows, seconds = [], []
    for frame in tqdm(frames, desc=f"{name} obj {obj_id}", unit="frame", disable=not progress):
        start = time.perf_counter()
        poses = estimate(frame)[:max_instances]
        elapsed = time.perf_counter() - start
        seconds.append(elapsed)
        rows.extend(PoseRow(frame.scene_id, frame.im_id, obj_id, float(score), T, elapsed) for T, score in poses)
    return MethodRun(name, rows, seconds)


def detector_estimator(detector, max_instances: int = 1, timings: dict[str, float] | None = None) -> Estimator:
    """PointVoteNet as a method; ``timings``, if given, accumulates the seconds per stage."""
    def estimate(frame: Frame) -> list[tuple[np.ndarray, float]]:
        result = detector.detect_frame(frame, max_instances)
        if timings is not None:
            for stage, seconds in result.timings.items():
                timings[stage] = timings.get(stage, 0.0) + seconds
        return [(d.T_cam_model, d.score) for d in result.detections]
    return estimate


def peer_estimator(peer) -> Estimator:
    """A classical peer (:mod:`pointvotenet.evaluation.baselines`) as a method."""
    def estimate(frame: Frame) -> list[tuple[np.ndarray, float]]:
        return [(h.T_cam_model, h.score) for h in peer.estimate_frame(frame)]
    return estimate


@dataclass
class Comparison:
    """The table row of one method: its run and its evaluation on the shared frames."""

    run: MethodRun
    evaluation: Evaluation


def compare(dataset: BopDataset, runs: Sequence[MethodRun], obj_id: int, frames: Sequence[Frame], split: str,
            min_visib: float = 0.1) -> list[Comparison]:
    """Evaluate each run on exactly the given frames."""
    return [Comparison(run, evaluate(dataset, run.rows, split, [obj_id], min_visib=min_visib, frames=frames)) for run in runs]

"""Detection over the frames of a dataset in worker processes (``detect --workers``).

Each worker (:func:`pointvotenet.workers.in_workers`) loads the model set once, with its share
of the cores, and detects whole frames. What a frame gives does not depend on the worker that
took it nor on the order: every detection draws its samples from the detector's seed afresh.
Frames come back in the order they were given.
"""
from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import TYPE_CHECKING, Any

from pointvotenet.workers import in_workers, threads_per_worker

if TYPE_CHECKING:  # the parent imports no network before the workers start
    from pointvotenet.detection.model_set import FrameDetections, ModelSetDetector
    from pointvotenet.io.bop import Frame

__all__ = ["detect_frames", "threads_per_worker"]


def _detect(model_set: "ModelSetDetector", frame: "Frame", max_instances: int,
            candidates_top_k: int | None) -> "FrameDetections":
    return model_set.detect_frame(frame, max_instances, candidates_top_k)


def detect_frames(frames: Sequence["Frame"], max_instances: int, workers: int,
                  options: dict[str, Any], candidates_top_k: int | None = None) -> Iterator["FrameDetections"]:
    """Every object of a model set in each of ``frames``, by ``workers`` processes.

    Args:
        frames: the BOP frames, detected in any order and yielded in this one.
        max_instances: as :meth:`ModelSetDetector.detect_frame`'s.
        workers: how many processes (at least 1); each loads the model set and runs with
            :func:`~pointvotenet.workers.threads_per_worker` threads.
        options: the keyword arguments of :class:`ModelSetDetector` (``path``,
            ``preset_name``, ``device``, ``seed``, ``skip_broken``, ``network_dtype``,
            ``max_l_loc``, ``max_depth_m``), for every worker.
        candidates_top_k: every object's candidates from that many anchors instead of its
            detections (:meth:`ModelSetDetector.candidates`).

    Returns:
        An iterator of one :class:`FrameDetections` per frame (its ``seconds`` are the frame's
        in its worker); it raises :class:`~pointvotenet.errors.PointVoteNetError` if a worker
        process dies (out of memory, say).

    Raises:
        InputError: ``workers`` below 1 (at once, before any process starts).
    """
    return in_workers("pointvotenet.detection.model_set:ModelSetDetector", options,
                      "pointvotenet.detection.frame_workers:_detect",
                      [(frame, max_instances, candidates_top_k) for frame in frames], workers,
                      failure="a detection worker process stopped before its frames were done")

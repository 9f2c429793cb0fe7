"""Detection over the frames of a dataset in worker processes (``detect --workers``).

Each worker is a fresh process (spawned, not forked: OpenMP's thread pools do not survive a
fork) that loads the model set once, with its share of the cores, and detects whole frames.
What a frame gives does not depend on the worker that took it nor on the order: every
detection draws its samples from the detector's seed afresh. Frames come back in the order
they were given.

On a few cores, workers use the time that one process leaves idle in its single-threaded
stages (the Python around the arrays, ICP); on many cores, they scale where one frame's
stages do not.
"""
from __future__ import annotations

import multiprocessing
import os
import signal
import warnings
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import TYPE_CHECKING, Any

from pointvotenet.errors import InputError, PointVoteNetError
from pointvotenet.threads import cpu_threads

if TYPE_CHECKING:  # the parent imports no network before the workers start
    from pointvotenet.detection.model_set import FrameDetections, ModelSetDetector
    from pointvotenet.io.bop import Frame


# Read when torch and Open3D load: OpenMP's thread count, and that of the MKL inside torch.
THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS")

_worker_set: "ModelSetDetector | None" = None  # the model set of this worker process


def threads_per_worker(workers: int) -> int:
    """Each of ``workers`` processes' share of this process's threads (:func:`~pointvotenet.threads.cpu_threads`,
    so a limit the user set with ``OMP_NUM_THREADS`` is shared, not multiplied; at least one)."""
    return max(1, cpu_threads() // workers)


def _start_worker(options: dict[str, Any], threads: int) -> None:
    """Initialiser of a worker process: its thread count, before any library that reads it
    is imported, then its own copy of the model set."""
    global _worker_set
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle: it stops the workers
    for name in THREAD_VARIABLES:
        os.environ[name] = str(threads)
    import torch

    torch.set_num_threads(threads)
    from pointvotenet.detection.model_set import ModelSetDetector

    with warnings.catch_warnings():  # the parent has shown what loading the set warns of
        warnings.simplefilter("ignore")
        _worker_set = ModelSetDetector(**options)


def _detect_in_worker(frame: "Frame", max_instances: int, candidates_top_k: int | None) -> "FrameDetections":
    assert _worker_set is not None, "the worker was not started by detect_frames"
    return _worker_set.detect_frame(frame, max_instances, candidates_top_k)


def detect_frames(frames: Sequence["Frame"], max_instances: int, workers: int,
                  options: dict[str, Any], candidates_top_k: int | None = None) -> Iterator["FrameDetections"]:
    """Every object of a model set in each of ``frames``, by ``workers`` processes.

    Args:
        frames: the BOP frames, detected in any order and yielded in this one.
        max_instances: as :meth:`ModelSetDetector.detect_frame`'s.
        workers: how many processes (at least 1); each loads the model set and runs with
            :func:`threads_per_worker` threads.
        options: the keyword arguments of :class:`ModelSetDetector` (``path``,
            ``preset_name``, ``device``, ``seed``, ``skip_broken``, ``network_dtype``,
            ``max_l_loc``, ``max_depth_m``), for every worker.
        candidates_top_k: every object's candidates from that many anchors instead of its
            detections (:meth:`ModelSetDetector.candidates`).

    Returns:
        An iterator of one :class:`FrameDetections` per frame (its ``seconds`` are the frame's
        in its worker); it raises :class:`PointVoteNetError` if a worker process dies (out of
        memory, say).

    Raises:
        InputError: ``workers`` below 1 (at once, before any process starts).
    """
    if workers < 1:
        raise InputError(f"workers must be at least 1, got {workers}")
    pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"), initializer=_start_worker,
                               initargs=(options, threads_per_worker(workers)))
    return _in_order(pool, [pool.submit(_detect_in_worker, frame, max_instances, candidates_top_k) for frame in frames])


def _in_order(pool: ProcessPoolExecutor, futures: list) -> Iterator["FrameDetections"]:
    """The futures' results in their order; the pool shut down at the end, or stopped at once
    when the caller leaves early or is interrupted (the frames not yet returned are dropped)."""
    finished = False
    try:
        for future in futures:
            yield future.result()
        finished = True
    except BrokenProcessPool:
        raise PointVoteNetError("a detection worker process stopped before its frames were done (out of memory, "
                                "or its model set could not be read); rerun with fewer --workers") from None
    finally:
        if not finished:  # interrupted, or the caller stopped early: the frames under way are dropped
            _stop_workers(pool)
        pool.shutdown(wait=True, cancel_futures=True)


def _stop_workers(pool: ProcessPoolExecutor) -> None:
    """Terminate the pool's processes now, without waiting for the frames they hold."""
    terminate = getattr(pool, "terminate_workers", None)  # Python 3.14 and later
    if terminate is not None:
        terminate()
        return
    for process in list((getattr(pool, "_processes", None) or {}).values()):
        process.terminate()

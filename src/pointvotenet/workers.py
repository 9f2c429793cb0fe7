"""Work over worker processes: frames detected, calibrated or turned into training examples.

Each worker is a fresh process (spawned, not forked: OpenMP's thread pools do not survive a
fork) that sets its share of the cores, builds its state once (a model set, a detector, the
object models) and then runs one task per item. Results come back in the order of the items.
What an item gives must not depend on the worker that took it nor on the order: the detector
draws each frame's samples from its seed afresh, the example builder from the frame's ids.

On a few cores, workers use the time that one process leaves idle in its single-threaded
stages (the Python around the arrays, ICP, the k-d tree queries); on many, they scale where
one item's stages do not.
"""
from __future__ import annotations

import importlib
import multiprocessing
import os
import signal
import warnings
from collections.abc import Iterator, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from pointvotenet.errors import InputError, PointVoteNetError
from pointvotenet.threads import cpu_threads

# Read when torch and Open3D load: OpenMP's thread count, and that of the MKL inside torch.
THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS")

_state: Any = None  # what this worker process built once (None in the parent)


def default_workers() -> int:
    """How many processes ``train`` and ``calibrate`` use unless told: two, or one on one core
    (two worker processes on two cores build examples and calibrate 1.3-1.4 times as fast
    as one process, docs/results.md)."""
    return min(2, cpu_threads())


def threads_per_worker(workers: int) -> int:
    """Each of ``workers`` processes' share of this process's threads (:func:`~pointvotenet.threads.cpu_threads`,
    so a limit the user set with ``OMP_NUM_THREADS`` is shared, not multiplied; at least one)."""
    return max(1, cpu_threads() // workers)


def _named(name: str):
    """The object ``module:attribute`` names (imported only here, in the worker)."""
    module, attribute = name.split(":")
    return getattr(importlib.import_module(module), attribute)


def _start_worker(factory: str, options: dict[str, Any], threads: int) -> None:
    """Initialiser of a worker process: its thread count, before any library that reads it
    is imported, then its state, ``factory(**options)``."""
    global _state
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle: it stops the workers
    for name in THREAD_VARIABLES:
        os.environ[name] = str(threads)
    import torch

    torch.set_num_threads(threads)
    with warnings.catch_warnings():  # the parent has shown what loading warns of
        warnings.simplefilter("ignore")
        _state = _named(factory)(**options)


def _nothing(state: Any) -> None:
    return None


def _run_task(task: str, args: tuple) -> Any:
    return _named(task)(_state, *args)


def in_workers(factory: str, options: dict[str, Any], task: str, items: Sequence[tuple], workers: int,
               failure: str = "a worker process stopped before its work was done") -> Iterator[Any]:
    """``task(state, *item)`` for each of ``items``, by ``workers`` processes.

    Args:
        factory: ``"module:callable"`` that builds a worker's state from ``options`` (once per worker).
        options: its keyword arguments (picklable).
        task: ``"module:function"`` run on ``(state, *item)``; its result must be picklable.
        items: the argument tuples, run in any order and yielded in this one.
        workers: how many processes (at least 1); each runs with :func:`threads_per_worker` threads.
        failure: what the error says when a worker dies (out of memory, say).

    Returns:
        An iterator of the results. Leaving it early (or Ctrl-C) stops the workers at once.

    Raises:
        InputError: ``workers`` below 1 (at once, before any process starts).
        PointVoteNetError: from the iterator, when a worker process dies.
    """
    if workers < 1:
        raise InputError(f"workers must be at least 1, got {workers}")
    pool = _pool(workers, factory, options, threads_per_worker(workers))
    return _in_order(pool, [pool.submit(_run_task, task, tuple(item)) for item in items], failure)


class Worker:
    """One lasting worker process with its state (``factory(**options)``, built once, with
    ``threads`` threads): the tasks given to it run there, one after another, until :meth:`close`.

    ``failure`` is what the error says when the process dies (out of memory, say)."""

    def __init__(self, factory: str, options: dict[str, Any], threads: int,
                 failure: str = "a worker process stopped before its work was done") -> None:
        self.failure = failure
        self._pool = _pool(1, factory, options, threads)
        self._pool.submit(_run_task, "pointvotenet.workers:_nothing", ())  # the process starts and loads now

    def submit(self, task: str, *args: Any) -> Future:
        """Start ``task(state, *args)`` (``"module:function"``) in the worker; :meth:`result` waits for it."""
        return self._pool.submit(_run_task, task, args)

    def result(self, future: Future) -> Any:
        """What a submitted task returned (its exception raised here); PointVoteNetError when the process died."""
        try:
            return future.result()
        except BrokenProcessPool:
            raise _died(self.failure) from None

    def close(self) -> None:
        """Stop the process (tasks not started are dropped; one under way ends first)."""
        self._pool.shutdown(wait=True, cancel_futures=True)


def _pool(workers: int, factory: str, options: dict[str, Any], threads: int) -> ProcessPoolExecutor:
    """``workers`` spawned processes, each started by :func:`_start_worker` with ``threads`` threads."""
    return ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"), initializer=_start_worker,
                               initargs=(factory, options, threads))


def _died(failure: str, advice: str = "") -> PointVoteNetError:
    return PointVoteNetError(f"{failure} (out of memory, or what it loads could not be read){advice}")


def _in_order(pool: ProcessPoolExecutor, futures: list, failure: str) -> Iterator[Any]:
    """The futures' results in their order; the pool shut down at the end, or stopped at once
    when the caller leaves early or is interrupted (the items not yet returned are dropped)."""
    finished = False
    try:
        for future in futures:
            yield future.result()
        finished = True
    except BrokenProcessPool:
        raise _died(failure, "; rerun with fewer workers") from None
    finally:
        if not finished:  # interrupted, or the caller stopped early: the items under way are dropped
            _stop_workers(pool)
        pool.shutdown(wait=True, cancel_futures=True)


def _stop_workers(pool: ProcessPoolExecutor) -> None:
    """Terminate the pool's processes now, without waiting for the items they hold."""
    terminate = getattr(pool, "terminate_workers", None)  # Python 3.14 and later
    if terminate is not None:
        terminate()
        return
    for process in list((getattr(pool, "_processes", None) or {}).values()):
        process.terminate()

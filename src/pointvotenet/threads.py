"""How many threads this process's parallel kernels may use (k-d trees, frame workers)."""
from __future__ import annotations

import os


def cpu_threads() -> int:
    """The threads this process's parallel kernels may use: ``OMP_NUM_THREADS`` when it is a
    positive integer (a frame worker's share), else every core."""
    value = os.environ.get("OMP_NUM_THREADS", "").split(",")[0].strip()
    return int(value) if value.isdigit() and int(value) > 0 else (os.cpu_count() or 1)

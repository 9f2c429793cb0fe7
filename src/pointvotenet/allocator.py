"""The process's memory allocator, set to keep freed memory for reuse (by the detector and
by training).

Detection makes many large temporary arrays per frame (the sphere samples' pairs, the votes,
the network's activations), from a few hundred kilobytes to a hundred megabytes, and a
training step makes its activations and gradients anew each time. glibc's malloc serves the
large ones from fresh ``mmap`` pages and returns them to the system when they are freed, so
every frame and every step pays the kernel for mapping and zeroing the same memory again:
about a sixth of the detection time of the eight LM-O objects and of the ``fast`` preset's
training step (docs/results.md). Here malloc is told to serve every size from its heap and to
keep what is freed (``mallopt``), for the next frame or step to reuse. The process's memory
then stays near its peak instead of shrinking between frames (the peak of a detection run
was the same, 1.04-1.11 GB either way).

Only glibc (Linux) has these settings; elsewhere nothing changes. Set the environment variable
``POINTVOTENET_KEEP_FREED_MEMORY=0`` to leave the allocator as it is; it is also left as it
is when glibc's own malloc settings are in the environment (``MALLOC_*`` variables or a
``glibc.malloc`` tunable).
"""
from __future__ import annotations

import ctypes
import functools
import os

# glibc's malloc.h: the mallopt parameters.
M_TRIM_THRESHOLD = -1
M_TOP_PAD = -2
M_MMAP_MAX = -4
# Keep up to 2 GiB (mallopt's int limit) free at the top of the heap, and grow it 256 MiB at a
# time (untouched pages cost no memory).
TRIM_THRESHOLD_BYTES = 2**31 - 1
TOP_PAD_BYTES = 256 * 2**20
ENV_SWITCH = "POINTVOTENET_KEEP_FREED_MEMORY"


@functools.lru_cache(maxsize=None)
def keep_freed_memory() -> bool:
    """Tell glibc's malloc to keep freed memory for reuse (once per process; see the module
    docstring). Returns whether the allocator is set so."""
    user_set = any(k.startswith("MALLOC_") for k in os.environ) or "glibc.malloc" in os.environ.get("GLIBC_TUNABLES", "")
    if os.environ.get(ENV_SWITCH, "1") == "0" or user_set:
        return False
    try:
        libc = ctypes.CDLL(None)
        mallopt, _ = libc.mallopt, libc.gnu_get_libc_version  # glibc only: musl and others lack these
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return all(mallopt(param, value) == 1 for param, value in
               ((M_MMAP_MAX, 0), (M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES), (M_TOP_PAD, TOP_PAD_BYTES)))

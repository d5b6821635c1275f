"""Keep large CPU tensors' memory in the process between training steps.

glibc serves allocations above its mmap threshold (128 KiB at first) with fresh
mmap'd pages and unmaps them on free, so every update pays page faults on its
multi-MB activations and composed weights: measured at 2.6x the cost of a 6.4 MB
composition GEMM that writes into reused memory. Raising the thresholds lets freed
blocks be reused (what jemalloc or tcmalloc, which PyTorch's CPU guides recommend,
would do). No effect off glibc; the variables MALLOC_MMAP_THRESHOLD_ and
MALLOC_TRIM_THRESHOLD_, if set, take precedence.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import os

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters
MMAP_THRESHOLD = 32 * 1024 * 1024  # glibc's upper limit on 64-bit systems
TRIM_THRESHOLD = 1024 * 1024 * 1024


@functools.cache
def keep_freed_memory() -> bool:
    """Tune glibc's malloc once per process; True if it took effect."""
    if os.environ.get("MALLOC_MMAP_THRESHOLD_") or os.environ.get("MALLOC_TRIM_THRESHOLD_"):
        return False
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    return bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(
        mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD))

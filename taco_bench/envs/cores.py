"""Which cores the env worker processes run on: one worker per usable core, pinned
when they take every core."""

from __future__ import annotations

import os


def _usable_cores() -> list[int]:
    if hasattr(os, "sched_getaffinity"):
        return sorted(os.sched_getaffinity(0))
    return []  # no affinity control (macOS): workers are left to the scheduler


def default_workers(num_envs: int) -> int:
    cores = len(_usable_cores()) or os.cpu_count() or 1
    return max(1, min(num_envs, cores))


def worker_cores(workers: int, pin: bool | None = None) -> list[int | None]:
    """The core each of ``workers`` processes is pinned to (None: not pinned).

    ``pin=None`` pins only when the workers take every usable core anyway: pinning a
    smaller run would pile concurrent runs onto the same first cores.
    """
    cores = _usable_cores()
    if pin is None:
        pin = workers == len(cores)
    return [cores[i % len(cores)] if pin and cores else None for i in range(workers)]

"""Gymnasium side: the TaCoBench namespace on real Meta-World v3 environments.

The env classes load Meta-World and MuJoCo (about a second); they are imported on first
use, so that ``import taco_bench`` (which registers the namespace) and the command-line
tools answer ``--help`` without them.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from taco_bench.envs.registration import (
    NAMESPACE,
    register_envs,
    single_task_id,
    task_set_id,
)

if TYPE_CHECKING:
    from taco_bench.envs.task_set_env import TaskSetEnv, make_single_task_env

_LAZY = {"TaskSetEnv": "taco_bench.envs.task_set_env",
         "make_single_task_env": "taco_bench.envs.task_set_env"}


def __getattr__(name: str) -> object:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "NAMESPACE",
    "TaskSetEnv",
    "make_single_task_env",
    "register_envs",
    "single_task_id",
    "task_set_id",
]

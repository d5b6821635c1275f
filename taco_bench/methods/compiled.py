"""``torch.compile`` of an update step, as ``--compile`` asks for it."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

# A protocol builds an agent per stage and per seed (a transfer: per target, and the
# SAC-scratch baseline's too), and each new agent's optimisers make torch.compile
# recompile the same step; past dynamo's default limit of 8 it would silently run the
# rest of the process eager.
RECOMPILE_LIMIT = 256


def compile_step(step: Callable[..., Any], mode: str) -> Callable[..., Any]:
    """``step`` compiled in torch.compile's ``mode`` ('default': its default mode), for
    static shapes only (``dynamic=False``). By default dynamo recompiles a step it has
    seen at two shapes as one kernel for any shape, whose float rounding differs in the
    last bits from the static kernel's: a run's numbers would then depend on what else
    its process compiled before (another stage, a test), and a run resumed in a fresh
    process would not continue the one it resumes. With static kernels a new shape costs
    a compile of its own (a batch layout changes within a stage only where TaCo-online
    regroups its tasks)."""
    config = torch._dynamo.config
    name = "recompile_limit" if hasattr(config, "recompile_limit") else "cache_size_limit"
    setattr(config, name, max(getattr(config, name), RECOMPILE_LIMIT))
    return torch.compile(step, mode=None if mode == "default" else mode, dynamic=False)


def compile_unavailable(device: str) -> str | None:
    """Why ``--compile`` cannot run on ``device`` here, or None. torch's CPU backend
    (inductor, torch 2.13) writes kernels against ATen's vector types, which a process
    whose ATen kernels are pinned to no vector instruction set
    (ATEN_CPU_CAPABILITY=default) does not declare: every compile fails in g++ with
    "'at::vec' has not been declared" (seen here)."""
    kind = device.split(":")[0]
    if kind == "auto":  # evaluate's default: CUDA where there is one
        kind = "cuda" if torch.cuda.is_available() else "cpu"
    if kind == "cpu" and torch.backends.cpu.get_cpu_capability() == "DEFAULT":
        return ("torch.compile cannot build CPU kernels while ATen's are pinned to no vector "
                "instruction set (ATEN_CPU_CAPABILITY=default): unset it, or leave out "
                "--compile (the same numbers, eager)")
    return None


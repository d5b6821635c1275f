"""Policies on numpy arrays, as the envs and the evaluator use them.

An agent acts on torch tensors (``Method.act``); collection and evaluation hand it
numpy observations from the envs and step the envs with numpy actions.
"""

from __future__ import annotations

import contextlib
from typing import Any

import numpy as np
import torch

from taco_bench.methods.base import Method
from taco_bench.runner.evaluation import Policy


@contextlib.contextmanager
def one_cpu_thread():
    """Act on one CPU thread: a batch of E observations gains nothing from more, and
    torch's idle threads spin for a while after each parallel op, taking the cores the
    env workers are about to step on (measured on 2 cores: acting took 2x, and the envs
    1.5x, as long with 2 threads as with 1)."""
    threads = torch.get_num_threads()
    if threads == 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def agent_policy(agent: Method, device: torch.device, deterministic: bool) -> Policy:
    """``agent.act`` as a policy on numpy arrays (what the envs and ``evaluate`` use),
    on one thread when on the CPU."""
    threads = one_cpu_thread if device.type == "cpu" else contextlib.nullcontext

    def policy(obs: np.ndarray, task_ids: np.ndarray) -> np.ndarray:
        with threads():
            actions = agent.act(torch.as_tensor(obs, dtype=torch.float32, device=device),
                                torch.as_tensor(task_ids, dtype=torch.long, device=device),
                                deterministic)
        return actions.cpu().numpy()

    return policy


class UniformExplorer:
    """Uniform random actions in [-1, 1]: the exploration stage of a method with no
    exploration policy of its own (``Method.explore`` returned None)."""

    def __init__(self, seed: int, action_dim: int):
        self.rng = np.random.default_rng(seed)
        self.action_dim = action_dim

    def __call__(self, num_envs: int) -> np.ndarray:
        return self.rng.uniform(-1.0, 1.0, size=(num_envs, self.action_dim)).astype(np.float32)

    def state(self) -> dict[str, Any]:
        return self.rng.bit_generator.state

    def restore(self, state: dict[str, Any]) -> None:
        self.rng.bit_generator.state = state

"""Policies on numpy arrays, as the envs and the evaluator use them.

An agent acts on torch tensors (``Method.act``); collection and evaluation hand it
numpy observations from the envs and step the envs with numpy actions.
"""

from __future__ import annotations

import contextlib
import re
import traceback
from typing import Any

import numpy as np
import torch

from taco_bench.loop.evaluation import Policy
from taco_bench.methods.base import Method
from taco_bench.store.checkpoint import State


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

    def state(self) -> State:
        return self.rng.bit_generator.state

    def restore(self, state: State) -> None:
        self.rng.bit_generator.state = state


# -- a policy file that does not fit its method's network (leaderboard --verify) ----------
_SIZE = re.compile(r"size mismatch for (\S+): copying a param with shape "
                   r"torch\.Size\(\[([^\]]*)\]\) from checkpoint, the shape in current "
                   r"model is torch\.Size\(\[([^\]]*)\]\)")
_KEYS = re.compile(r"(Missing|Unexpected) key\(s\) in state_dict: (.*?)\.?\s*$", re.MULTILINE)
_LOADERS = frozenset({"load_policy_state", "load_state_dict"})


def _tensor_paths(state: Any, prefix: str = "") -> dict[str, list[int]]:
    """Every tensor in a (nested) policy state: dotted path -> shape."""
    if isinstance(state, torch.Tensor):
        return {prefix: list(state.shape)}
    if not isinstance(state, dict):
        return {}
    found: dict[str, list[int]] = {}
    for key, value in state.items():
        found.update(_tensor_paths(value, f"{prefix}.{key}" if prefix else str(key)))
    return found


def _full_name(name: str, tensors: dict[str, list[int]], shape: list[int] | None = None) -> str:
    """torch names a tensor within its module (``layers.1.weight``); the file's path to it
    (``actor.layers.1.weight``) where one path alone ends so (and has that shape)."""
    paths = [path for path, found in tensors.items()
             if (path == name or path.endswith("." + name)) and shape in (None, found)]
    return paths[0] if len(paths) == 1 else name


def policy_error(err: BaseException, state: Any) -> str:
    """One line for an error raised while a policy file's ``state`` was loaded into its
    method's network and evaluated: a file that does not fit the network (a policy of
    another card, method or task set) names each tensor that is missing, unexpected or
    of another shape; any other error is named by its type and message."""
    message = " ".join(str(err).split())
    if isinstance(err, KeyError) and err.args:
        message = str(err.args[0])
    loading = any(frame.f_code.co_name in _LOADERS
                  for frame, _ in traceback.walk_tb(err.__traceback__))
    if not loading:
        return f"re-evaluating it raised {type(err).__name__}: {message}"
    tensors = _tensor_paths(state)
    parts = []
    for name, found, wanted in _SIZE.findall(str(err)):
        shape = [int(n) for n in found.split(",") if n.strip()]
        parts.append(f"tensor {_full_name(name, tensors, shape)} is [{found}] in the file, "
                     f"[{wanted}] in the network")
    for kind, names in _KEYS.findall(str(err)):
        listed = ", ".join(_full_name(n, tensors) if kind == "Unexpected" else n
                           for n in re.findall(r'"([^"]+)"', names))
        parts.append(f"{'no tensor' if kind == 'Missing' else 'an unexpected tensor'} "
                     f"{listed}" + (" in the file" if kind == "Missing" else ""))
    if not parts and isinstance(err, KeyError):  # a part of the state the method reads
        held = ", ".join(map(str, state)) if isinstance(state, dict) else type(state).__name__
        parts.append(f"no {message!r} in the file (it holds: {held or 'nothing'})")
    if not parts:  # not torch's own message
        parts.append(f"{type(err).__name__}: {message}")
    return ("does not fit the network its method and card build (a policy of another "
            "card, method or task set?): " + "; ".join(parts))

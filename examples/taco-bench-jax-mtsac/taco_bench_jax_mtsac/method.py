"""Multi-task SAC in JAX, as a taco-bench method (a plugin example).

A method is one class that meets the contract in ``taco_bench/methods/base.py``. The
contract speaks torch; this one keeps JAX inside and crosses the boundary through
``taco_bench.methods.interop``: the runner's torch batches and observations become
JAX arrays without a copy (DLPack), actions and diagnostics go back the same way, and
the whole state (networks, optax states, PRNG keys) is saved as torch tensors under
its pytree key paths, so the runner checkpoints and resumes it as it does a torch
method's.

Transfer: the reference ``mtsac`` runs MTRL protocols only. This one runs the
'finetune' transfer protocols too (transfer-3to1, transfer-mt10, ...): each target
starts from the source run's best agent (``from_source``), its actor, critics, target
critics and temperatures, the one-hot input grown by the new task.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, ClassVar

import jax
import numpy as np
import torch

from taco_bench.cards.schema import CardError, param
from taco_bench.methods.base import Batch, Method, TaskSpec, TransferSource
from taco_bench.methods.interop import (
    batch_to_jax,
    jax_device,
    tensors_to_tree,
    to_jax,
    to_torch,
    tree_to_tensors,
)
from taco_bench_jax_mtsac.transfer import grown_state
from taco_bench_jax_mtsac.update import (
    Hyper,
    Optimizers,
    initial_state,
    make_act,
    make_update,
    with_fresh_optimizers,
)

# what state_dict() holds, so that a checkpoint of another layout is named, not misread
STATE_FORMAT = "taco-bench-jax-mtsac state 1"


@dataclass(frozen=True, kw_only=True)
class JaxMTSACConfig:
    """The plugin's card: these defaults are what its results are hashed under. Each is
    the reference mtsac card's value (baselines/mtsac.toml, which cites its sources)."""

    batch_size: int = param(1280, help="transitions per gradient step, over all tasks")
    hidden_sizes: tuple[int, ...] = param((400, 400, 400), help="MLP hidden layer widths")
    actor_lr: float = param(3e-4, help="policy learning rate (Adam)")
    critic_lr: float = param(3e-4, help="Q learning rate (Adam)")
    alpha_lr: float = param(3e-4, help="temperature learning rate (Adam)")
    discount: float = param(0.99, help="discount factor gamma")
    tau: float = param(0.005, help="Polyak factor of the target critics, every update")
    init_temperature: float = param(1.0, help="initial temperature alpha of every task")
    log_std_min: float = param(-20.0, help="lower bound of the policy's log-std")
    log_std_max: float = param(2.0, help="upper bound of the policy's log-std")
    replay_capacity: int = param(1_000_000, help="replay buffer size, all tasks together")
    updates_per_vector_step: int = param(1, help="gradient steps per step of the vector env")

    def validate(self, source: str) -> None:
        for name in ("batch_size", "actor_lr", "critic_lr", "alpha_lr", "init_temperature",
                     "replay_capacity", "updates_per_vector_step"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise CardError(source, name, "must be a positive finite number")
        if not 0.0 <= self.discount < 1.0 or not 0.0 < self.tau <= 1.0:
            raise CardError(source, "discount", "discount must be in [0, 1), tau in (0, 1]")
        if not self.log_std_min < self.log_std_max:
            raise CardError(source, "log_std_min", "must be below log_std_max")
        if not self.hidden_sizes or min(self.hidden_sizes) <= 0:
            raise CardError(source, "hidden_sizes", "widths must be positive")


class JaxMTSAC(Method):
    """Multi-task SAC in JAX (equinox, optax): one MLP, one-hot task id in the input."""

    name: ClassVar[str] = "taco_bench_jax_mtsac:mtsac"
    Config: ClassVar[type] = JaxMTSACConfig
    protocol_kinds: ClassVar[frozenset[str]] = frozenset({"mtrl", "transfer"})
    transfer_modes: ClassVar[frozenset[str]] = frozenset({"finetune"})
    needs_source: ClassVar[bool] = True

    def __init__(self, config: JaxMTSACConfig, spec: TaskSpec, device: torch.device,
                 seed: int):
        super().__init__(config, spec, device, seed)
        self.hyper = Hyper(num_tasks=spec.num_tasks, discount=config.discount, tau=config.tau,
                           log_std_min=config.log_std_min, log_std_max=config.log_std_max,
                           target_entropy=-float(spec.action_dim))  # -|A|, as mtrl's
        self.optimizers = Optimizers.adam(config.actor_lr, config.critic_lr, config.alpha_lr)
        self.jax_device = jax_device(device)
        self.state = self.placed(initial_state(
            spec.obs_dim, spec.action_dim, spec.num_tasks, tuple(config.hidden_sizes),
            config.init_temperature, self.optimizers, seed))
        self._update = make_update(self.hyper, self.optimizers)
        self._mean_action, self._sampled_action = make_act(self.hyper)
        self.updates = 0

    @classmethod
    def from_source(cls, config: JaxMTSACConfig, spec: TaskSpec, source: TransferSource,
                    device: torch.device, seed: int) -> JaxMTSAC:
        """The 'finetune' transfer: the target's agent is the source's best, grown by the
        new task (transfer.py), with fresh optimisers and keys."""
        trained = cls(config, source.spec, device, seed)
        trained.load_state_dict(source.state)
        agent = cls(config, spec, device, seed)
        agent.state = agent.placed(with_fresh_optimizers(
            grown_state(agent.state, trained.state, source.spec, spec), agent.optimizers))
        return agent

    def placed(self, tree: Any) -> Any:
        """``tree`` on the agent's JAX device, committed there (see interop.jax_device)."""
        return jax.device_put(tree, self.jax_device)

    # -- acting and learning: torch in, JAX inside, torch out ------------------------
    def act(self, obs: torch.Tensor, task_ids: torch.Tensor, deterministic: bool
            ) -> torch.Tensor:
        obs_j, tasks_j = to_jax(obs), to_jax(task_ids)
        if deterministic:
            return to_torch(self._mean_action(self.state.actor, obs_j, tasks_j))
        actions, key = self._sampled_action(self.state.actor, self.state.act_key, obs_j,
                                            tasks_j)
        self.state = dataclasses.replace(self.state, act_key=key)
        return to_torch(actions)

    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        self.state, stats = self._update(self.state, batch_to_jax(batch))
        self.updates += 1
        return {name: to_torch(value) for name, value in stats.items()}

    def compile_update(self, mode: str) -> bool:
        """The update is always compiled, by XLA (jax.jit); torch's mode has no say."""
        return True

    def temperatures(self) -> list[float]:
        return np.exp(np.asarray(self.state.log_alpha)).tolist()

    # -- checkpoints: the pytree as torch tensors under its key paths -----------------
    def state_dict(self) -> dict[str, Any]:
        return {"format": STATE_FORMAT, "tree": tree_to_tensors(self.state),
                "updates": self.updates}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self._check_format(state)
        self.state = self.placed(tensors_to_tree(state["tree"], self.state,
                                                 "the checkpoint's agent"))
        self.updates = int(state["updates"])

    def policy_state(self) -> dict[str, Any]:
        """The actor: all a deterministic evaluation runs."""
        return {"format": STATE_FORMAT, "actor": tree_to_tensors(self.state.actor)}

    def load_policy_state(self, state: dict[str, Any]) -> None:
        self._check_format(state)
        actor = self.placed(tensors_to_tree(state["actor"], self.state.actor,
                                            "the policy's actor"))
        self.state = dataclasses.replace(self.state, actor=actor)

    @staticmethod
    def _check_format(state: dict[str, Any]) -> None:
        if state.get("format") != STATE_FORMAT:
            raise ValueError(f"not a state of this method: format {state.get('format')!r}, "
                             f"this version reads {STATE_FORMAT!r}")


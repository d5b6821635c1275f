"""``random``: uniform random actions, the floor every protocol is measured against."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import torch

from taco_bench.methods.base import Method, TaskSpec
from taco_bench.store.checkpoint import State


@dataclass(frozen=True)
class RandomConfig:
    """Uniform random actions have no hyper-parameters."""


class RandomMethod(Method):
    """Uniform random actions (the runner never updates it: learns is False)."""

    name: ClassVar[str] = "random"
    Config: ClassVar[type] = RandomConfig
    protocol_kinds: ClassVar[frozenset[str]] = frozenset({"mtrl", "transfer"})
    transfer_modes: ClassVar[frozenset[str]] = frozenset({"finetune", "fixed-phi"})
    learns: ClassVar[bool] = False

    def __init__(self, config: RandomConfig, spec: TaskSpec, device: torch.device, seed: int):
        super().__init__(config, spec, device, seed)
        self.generator = torch.Generator(device="cpu").manual_seed(seed)

    def act(self, obs: torch.Tensor, task_ids: torch.Tensor, deterministic: bool) -> torch.Tensor:
        shape = (obs.shape[0], self.spec.action_dim)
        actions = torch.rand(shape, generator=self.generator) * 2.0 - 1.0
        return actions.to(self.device)

    def update(self, batch: Any) -> dict[str, float]:
        return {}

    def state_dict(self) -> State:
        return {"generator": self.generator.get_state()}

    def load_state_dict(self, state: State) -> None:
        self.generator.set_state(state["generator"])

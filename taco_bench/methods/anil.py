"""``anil``: multi-head SAC trained on the source tasks; transfer learns a new head only.

ANIL ("almost no inner loop") adapts only the output layer: for the new task the
actor's shared trunk is frozen as trained and a new output head, a fresh critic
and a fresh temperature are learned.
"""

from __future__ import annotations

from typing import ClassVar

import torch

from taco_bench.methods.base import TaskSpec, TransferSource
from taco_bench.methods.mhsac import MultiHeadSAC
from taco_bench.methods.sac import SACConfig


class ANIL(MultiHeadSAC):
    """ANIL: multi-head SAC on the source tasks; the new task trains its own head."""

    name: ClassVar[str] = "anil"
    protocol_kinds: ClassVar[frozenset[str]] = frozenset({"transfer"})
    transfer_modes: ClassVar[frozenset[str]] = frozenset({"finetune"})
    needs_source: ClassVar[bool] = True

    @classmethod
    def from_source(cls, config: SACConfig, spec: TaskSpec, source: TransferSource,
                    device: torch.device, seed: int) -> ANIL:
        agent = cls(config, spec, device, seed)
        trained = source.spec.num_tasks
        actor = source.state["modules"]["actor"]
        *trunk, head = agent.actor.layers
        with torch.no_grad():
            for i, layer in enumerate(trunk):
                layer.weight.copy_(actor[f"layers.{i}.weight"])
                layer.bias.copy_(actor[f"layers.{i}.bias"])
                layer.requires_grad_(False)
            last = len(trunk)
            head.weight[:trained] = actor[f"layers.{last}.weight"]
            head.bias[:trained] = actor[f"layers.{last}.bias"]
        agent.optimizers = agent.make_optimizers()  # the frozen trunk gets no optimiser
        return agent

"""Multi-task SAC whose hidden layers are layer-normalised (a plugin example).

A method is one class that meets the contract in ``taco_bench/methods/base.py``.
Building on taco-bench's SAC core keeps it short: a network family and a config.
Everything the runner needs (act, update, state_dict, load_state_dict) is inherited.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import nn

from taco_bench.cards.schema import param
from taco_bench.methods.sac import SACAgent, SACConfig
from taco_bench.nn.layers import OneHotInputLinear, SharedLinear, TaskContext
from taco_bench.nn.mlp import Family


class LayerNormLinear(SharedLinear):
    """A shared linear layer followed by LayerNorm (the MLP applies the ReLU)."""

    def __init__(self, in_features: int, out_features: int, size: int):
        super().__init__(in_features, out_features, size)
        self.norm = nn.LayerNorm(out_features)

    def forward(self, x: torch.Tensor, ctx: TaskContext, detach: bool = False) -> torch.Tensor:
        out = super().forward(x, ctx, detach)
        if detach:
            return nn.functional.layer_norm(out, self.norm.normalized_shape,
                                            self.norm.weight.detach(), self.norm.bias.detach())
        return self.norm(out)


@dataclass(frozen=True, kw_only=True)
class LayerNormConfig(SACConfig):
    """The plugin's card: these defaults are what its results are hashed under."""

    hidden_sizes: tuple[int, ...] = param((256, 256), help="hidden widths")


class LayerNormMTSAC(SACAgent):
    """Multi-task SAC with layer-normalised hidden layers (one-hot task id in the input)."""

    name: ClassVar[str] = "taco_bench_example:lnsac"
    Config: ClassVar[type] = LayerNormConfig
    family: ClassVar[Family] = Family(OneHotInputLinear, LayerNormLinear, SharedLinear)
    protocol_kinds: ClassVar[frozenset[str]] = frozenset({"mtrl"})

"""MLPs built from task-conditioned layers: one builder, one family per method kind."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import nn

from taco_bench.nn.layers import (
    CompositionalLinear,
    MultiHeadLinear,
    OneHotInputLinear,
    SharedLinear,
    TaskContext,
)


@dataclass(frozen=True)
class Family:
    """Which layer type goes first, in the middle and last, and whether the layers are
    compositional (they then read each chunk's w). The size the layers take (the number
    of tasks for one-hot and multi-head layers, K for compositional ones; shared layers
    ignore it) is the agent's ``network_size()``, not the family's."""

    first: type[nn.Module]
    middle: type[nn.Module]
    last: type[nn.Module]
    compositional: bool = False


PLAIN = Family(SharedLinear, SharedLinear, SharedLinear)
ONE_HOT = Family(OneHotInputLinear, SharedLinear, SharedLinear)
MULTI_HEAD = Family(SharedLinear, SharedLinear, MultiHeadLinear)
COMPOSITIONAL = Family(CompositionalLinear, CompositionalLinear, CompositionalLinear,
                       compositional=True)


class TaskMLP(nn.Module):
    """ReLU MLP whose layers take ``(x [C, c, in], ctx)``; returns ``[C, c, out]``."""

    def __init__(self, family: Family, in_dim: int, hidden: Sequence[int], out_dim: int,
                 size: int, name: str | None = None):
        """``name`` tells this network apart from the others that share a TaskContext
        (an agent's two critics): its compositional layers cache their weights in the
        context under (name, index), a key that is the same in every agent, so that a
        compiled update serves a new agent without recompiling."""
        super().__init__()
        dims = [in_dim, *hidden, out_dim]
        kinds = [family.first] + [family.middle] * (len(dims) - 3) + [family.last]
        if len(dims) == 2:  # no hidden layer: the only layer is both first and last
            kinds = [family.last if family.last is not SharedLinear else family.first]
        self.layers = nn.ModuleList(
            kind(d_in, d_out, size) for kind, d_in, d_out in zip(kinds, dims[:-1], dims[1:])
        )
        self.compositional = family.compositional
        if name is not None:
            for index, layer in enumerate(self.layers):
                layer.cache_key = (name, index)

    def forward(self, x: torch.Tensor, ctx: TaskContext, detach: bool = False) -> torch.Tensor:
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            x = layer(x, ctx, detach)
            if i < last:
                # In place: the layer's output is needed by nothing else, and relu's
                # backward reads its own result; saves a [C, c, width] pass. Layers
                # must return fresh tensors, not views (see layers._affine): on an
                # autograd view the backward would copy the whole gradient.
                x = torch.relu_(x)
        return x

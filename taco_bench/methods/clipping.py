"""Gradient clipping by global norm, for a lone agent and for S seeds stacked."""

from __future__ import annotations

from collections.abc import Sequence

import torch


def clip_grad_norms(groups: Sequence[Sequence[torch.Tensor]], max_norm: float,
                    per_seed: bool = False) -> None:
    """Scale each group's gradients so that its global L2 norm is at most ``max_norm``
    (``per_seed``: the tensors are S seeds stacked on dim 0, each seed's norm its own).
    Tensor operations only: no host sync."""
    for params in groups:
        grads = [p.grad for p in params if p.grad is not None]
        if not grads:
            continue
        if per_seed:
            squares = sum(g.pow(2).flatten(1).sum(1) for g in grads)  # [S]
        else:
            squares = sum(g.pow(2).sum() for g in grads)
        scale = (max_norm / (squares.sqrt() + 1e-6)).clamp(max=1.0)
        for g in grads:
            g.mul_(scale.view(-1, *(1,) * (g.dim() - 1)) if per_seed else scale)

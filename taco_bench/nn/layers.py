"""Task-conditioned linear layers over task-grouped batches.

Every layer takes ``x`` of shape ``[C, c, in]``: ``C`` chunks of ``c`` samples, all
samples of a chunk belonging to task ``ctx.chunk_task[k]``. A batch whose task
counts follow P is a few chunks per task; acting on ``E`` envs is ``E`` chunks of
one sample. Task-specific weights are therefore formed once per chunk and applied
with one batched matmul: no Python loop over tasks or samples.

``detach=True`` runs the layer on detached parameters: the actor loss evaluates
the critics this way, so that its gradient reaches the actor only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn


@dataclass
class TaskContext:
    """Which task each chunk is, and (compositional nets) each chunk's w.

    ``cache`` (a dict, or None) keeps each compositional layer's composed weights for
    the life of the context: an update evaluates the actor twice and each critic
    twice on the same tasks, and composes each network's weights once.
    """

    chunk_task: torch.Tensor  # [C] long
    w: torch.Tensor | None = None  # [C, K]: the compositional vector of each chunk
    cache: dict | None = None
    # PCGrad: per shared parameter, a [T, *shape] tensor never read in the forward
    # pass, whose gradient is each task's gradient of that parameter (nn/probed.py)
    probes: dict | None = None


def _uniform_(tensor: torch.Tensor, fan_in: int) -> torch.Tensor:
    """torch.nn.Linear's default initialisation (kaiming-uniform, a=sqrt(5))."""
    bound = 1.0 / math.sqrt(fan_in)
    return nn.init.uniform_(tensor, -bound, bound)


INIT_SCHEMES = ("torch_default", "xavier_uniform_zero_bias")


def xavier_zero_bias_(module: nn.Module) -> None:
    """Xavier-uniform weights and zero biases for every layer under ``module``, as mtrl's
    ``weight_init`` starts nn.Linear and its mixture-of-experts layers (facebookresearch/mtrl
    mtrl/agent/utils.py:67-71,87-102): each task's head (and each of K sets) drawn as a
    matrix of its own, bound sqrt(6 / (fan_in + fan_out)). That bound is symmetric in the
    fans, so our ``[in, out]`` layout draws what nn.Linear's ``[out, in]`` does.

    A layer kind this does not know is refused rather than left at its default: a card
    that asks for this scheme gets it everywhere or not at all."""
    for layer in module.modules():
        if not any(True for _ in layer.parameters(recurse=False)):
            continue
        if hasattr(layer, "xavier_zero_bias_"):  # a layer kind of another module's
            layer.xavier_zero_bias_()
        elif isinstance(layer, (SharedLinear, OneHotInputLinear, nn.Linear)):
            nn.init.xavier_uniform_(layer.weight)
            nn.init.zeros_(layer.bias)
        elif isinstance(layer, MultiHeadLinear):
            for head in layer.weight.data:
                nn.init.xavier_uniform_(head)
            nn.init.zeros_(layer.bias)
        elif isinstance(layer, CompositionalLinear):
            # one draw for all K sets: the K copies start identical, as in the PaCo code
            layer.start_identical_(nn.init.xavier_uniform_(torch.empty_like(layer.phi_weight[0])))
        else:
            raise ValueError(f"init_scheme 'xavier_uniform_zero_bias' does not know the layer "
                             f"{type(layer).__name__}; teach nn.layers.xavier_zero_bias_ it")


def _affine(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """``x [C, c, in] @ weight [in, out] + bias``, one matmul over all C x c rows.

    Written as matmul then an in-place add, not ``addmm(...).view(C, c, out)``: the
    view's result is an autograd view, and the MLP's in-place ReLU on a view makes
    the backward copy the whole gradient through CopySlices (12% of an MT10 update at
    batch 1280, measured). matmul folds the rows itself and its result is no view.
    """
    return torch.matmul(x, weight).add_(bias)


class SharedLinear(nn.Module):
    """One weight for every task."""

    def __init__(self, in_features: int, out_features: int, num_tasks: int = 1):
        super().__init__()
        self.weight = nn.Parameter(_uniform_(torch.empty(in_features, out_features), in_features))
        self.bias = nn.Parameter(_uniform_(torch.empty(out_features), in_features))

    def forward(self, x: torch.Tensor, ctx: TaskContext, detach: bool = False) -> torch.Tensor:
        w, b = (self.weight.detach(), self.bias.detach()) if detach else (self.weight, self.bias)
        return _affine(x, w, b)


class OneHotInputLinear(nn.Module):
    """A first layer fed ``[x, one_hot(task)]``: the one-hot id appended to the input.

    The input is narrow (39 observation dims), so appending T columns costs less
    than adding a per-task bias row to the wide output afterwards.
    """

    def __init__(self, in_features: int, out_features: int, num_tasks: int):
        super().__init__()
        fan_in = in_features + num_tasks
        self.num_tasks = num_tasks
        self.weight = nn.Parameter(_uniform_(torch.empty(fan_in, out_features), fan_in))
        self.bias = nn.Parameter(_uniform_(torch.empty(out_features), fan_in))
        self.register_buffer("eye", torch.eye(num_tasks), persistent=False)

    def forward(self, x: torch.Tensor, ctx: TaskContext, detach: bool = False) -> torch.Tensor:
        w, b = (self.weight.detach(), self.bias.detach()) if detach else (self.weight, self.bias)
        chunks, size, _ = x.shape
        one_hot = self.eye[ctx.chunk_task].unsqueeze(1).expand(chunks, size, self.num_tasks)
        return _affine(torch.cat([x, one_hot], dim=-1), w, b)


class MultiHeadLinear(nn.Module):
    """An independent weight and bias per task (the output heads of multi-head SAC)."""

    def __init__(self, in_features: int, out_features: int, num_tasks: int):
        super().__init__()
        self.weight = nn.Parameter(
            _uniform_(torch.empty(num_tasks, in_features, out_features), in_features)
        )
        self.bias = nn.Parameter(_uniform_(torch.empty(num_tasks, out_features), in_features))

    def forward(self, x: torch.Tensor, ctx: TaskContext, detach: bool = False) -> torch.Tensor:
        w, b = (self.weight.detach(), self.bias.detach()) if detach else (self.weight, self.bias)
        return torch.baddbmm(b[ctx.chunk_task].unsqueeze(1), x, w[ctx.chunk_task])


class CompositionalLinear(nn.Module):
    """theta_tau = Phi w_tau for this layer's weight and bias (PaCo).

    ``phi_weight`` holds K parameter sets ``[K, in, out]``; a chunk's weight is
    ``sum_k w[k] phi_weight[k]``, composed once per chunk (C x K x in x out
    multiply-adds, small beside the batch's matmul) and applied with one bmm. As in
    the official PaCo code, the K copies start identical.
    """

    def __init__(self, in_features: int, out_features: int, num_sets: int):
        super().__init__()
        weight = _uniform_(torch.empty(in_features, out_features), in_features)
        bias = _uniform_(torch.empty(out_features), in_features)
        self.phi_weight = nn.Parameter(weight.expand(num_sets, -1, -1).clone())
        self.phi_bias = nn.Parameter(bias.expand(num_sets, -1).clone())

    def start_identical_(self, first: torch.Tensor) -> None:
        """Every one of the K sets a copy of ``first`` [in, out], every bias 0: how the
        PaCo code starts a layer under any initialiser (kernel_identical_init,
        bias_init_value 0)."""
        with torch.no_grad():
            self.phi_weight.copy_(first.expand_as(self.phi_weight))
            self.phi_bias.zero_()

    def compose(self, w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """([C, in, out], [C, 1, out]): sum_k w[c, k] Phi[k], as one matmul over K."""
        sets, fan_in, fan_out = self.phi_weight.shape
        weight = torch.mm(w, self.phi_weight.view(sets, -1)).view(-1, fan_in, fan_out)
        return weight, (w @ self.phi_bias).unsqueeze(1)

    cache_key: tuple[str, int] | None = None  # set by a named TaskMLP

    def forward(self, x: torch.Tensor, ctx: TaskContext, detach: bool = False) -> torch.Tensor:
        assert ctx.w is not None, "a compositional layer needs each chunk's w"
        if ctx.cache is None:
            weight, bias = self.compose(ctx.w)
        else:
            # Not id(self) where a name is given: torch.compile would guard on the id and
            # recompile the update for every new agent.
            key = id(self) if self.cache_key is None else self.cache_key
            if key not in ctx.cache:
                # Composed with autograd on even if the first use is a no-grad one (the
                # next-state actions): a later use in the same update needs the graph.
                with torch.enable_grad():
                    ctx.cache[key] = self.compose(ctx.w)
            weight, bias = ctx.cache[key]
        if detach:  # the same values, cut from Phi and w
            weight, bias = weight.detach(), bias.detach()
        return torch.baddbmm(bias, x, weight)

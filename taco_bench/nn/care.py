"""CARE (Sodhani et al. 2021): a mixture of k state encoders, weighted by attention
from the task's metadata, the encoding and the metadata concatenated into the MLP.

The parts, and how they are wired, are those of CARE's official code
(facebookresearch/mtrl at e282c3f5; its MT10 run: the ``moe`` encoder in ``attention``
mode, docs baseline.rst):

* :class:`TaskEncoder`: each task's fixed description embedding (computed once,
  offline: ``taco_bench/data/``) through a learned MLP, the task encoding. One for the
  whole agent (mtrl/agent/sac.py:114-123), trained by the critic loss only;
* :class:`Experts`: k state encoders, each ``Linear(obs, d), ReLU, Linear(d, d)``;
* :class:`Mixture`: attention over the experts from the task encoding alone (an MLP
  to k logits, softmax: the same weights for every sample of a task), and the
  experts' encodings averaged under it (mtrl's ``MixtureofExpertsEncoder``);
* :class:`CARECritic`: one Q head (an MLP of ``[encoding, task encoding, action]``).
  Both critics read one mixture (mtrl/agent/components/critic.py:274-306,403-437): each
  holds a Mixture of the same Parameters (:func:`tie_parameters`), and
  ``methods/care.py`` evaluates it once for the two heads;
* :class:`CAREActor`: its own attention, the critics' experts (tied:
  mtrl/agent/sac.py:136, encoder.py:350-355), and a trunk of ``[encoding, task
  encoding]``. Its encodings reach the trunk detached (sac.py:373, encoder.py:343-344)
  and only the trunk is stepped (sac.py:672): its attention keeps its initial weights,
  as in mtrl, where that network gets gradients no optimiser applies.

The task encoding enters per chunk (``EncodedContext``), so two tasks with the same
description get the same attention and the same outputs.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import torch
from torch import nn

from taco_bench.nn.conditioned import ConditionedNet, relu_mlp, stacked_bias, stacked_weight
from taco_bench.nn.layers import TaskContext


@dataclasses.dataclass
class EncodedContext(TaskContext):
    """A chunk context that carries each chunk's task encoding ``[C, context]``."""

    encoding: torch.Tensor | None = None

    def detached(self) -> EncodedContext:
        """The same context, its task encoding cut from the task encoder's graph."""
        assert self.encoding is not None
        return dataclasses.replace(self, encoding=self.encoding.detach())


class TaskEncoder(nn.Module):
    """``chunk_task [C]`` to ``[C, context]``: ReLU on the fixed embedding first, then the
    MLP of ``sizes`` (mtrl/agent/components/task_encoder.py:47-64,74-79)."""

    def __init__(self, metadata: torch.Tensor, sizes: Sequence[int]):
        """``metadata [T, D]``: each task's fixed description embedding."""
        super().__init__()
        self.register_buffer("metadata", metadata.clone(), persistent=False)
        self.mlp = nn.Sequential(nn.ReLU(), relu_mlp(metadata.shape[1], tuple(sizes),
                                                     activate_last=False))

    def forward(self, chunk_task: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.metadata[chunk_task])


class Experts(nn.Module):
    """k independent state encoders, evaluated as two batched matmuls."""

    def __init__(self, num_experts: int, obs_dim: int, encoder_dim: int):
        super().__init__()
        self.weight_in = stacked_weight(num_experts, obs_dim, encoder_dim)
        self.bias_in = stacked_bias(num_experts, obs_dim, encoder_dim)
        self.weight_out = stacked_weight(num_experts, encoder_dim, encoder_dim)
        self.bias_out = stacked_bias(num_experts, encoder_dim, encoder_dim)

    def xavier_zero_bias_(self) -> None:
        """init_scheme ``xavier_uniform_zero_bias``: each expert's weights drawn as a
        matrix of its own and zero biases (mtrl's weight_init of its moe Linear layers,
        mtrl/agent/utils.py:87-92)."""
        for weight in (self.weight_in, self.weight_out):
            for expert in weight.data:
                nn.init.xavier_uniform_(expert)
        nn.init.zeros_(self.bias_in)
        nn.init.zeros_(self.bias_out)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """``[..., k, d]``: every expert's encoding of ``obs [..., obs_dim]``."""
        hidden = torch.einsum("...i,kid->...kd", obs, self.weight_in) + self.bias_in
        hidden = torch.relu(hidden)
        return torch.einsum("...ki,kid->...kd", hidden, self.weight_out) + self.bias_out


def tie_parameters(source: nn.Module, target: nn.Module) -> None:
    """Make every parameter of ``target`` the very Parameter of ``source`` in the same
    place (two modules of one structure), as mtrl's ``tie_weights`` does.

    Tied Parameters, not one module at two paths: ``torch.func.functional_call`` (the
    stacked update and ConditionedNet's detach) swaps and restores a tensor once per
    registry it is in, and a module reached by two paths would get its swapped tensor
    back on restore."""
    for mine, theirs in zip(target.modules(), source.modules(), strict=True):
        for name in list(mine._parameters):
            setattr(mine, name, theirs._parameters[name])


class Mixture(ConditionedNet):
    """The experts' encodings of ``obs [C, c, obs_dim]`` under each chunk's attention."""

    def __init__(self, context_dim: int, attention_sizes: Sequence[int], experts: Experts):
        super().__init__()
        num_experts = experts.weight_in.shape[0]
        self.attention = relu_mlp(context_dim, (*attention_sizes, num_experts),
                                  activate_last=False)
        self.experts = experts

    def attention_weights(self, encoding: torch.Tensor) -> torch.Tensor:
        """``[C, k]``, each row summing to one, from the task encodings ``[C, context]``
        (read undetached: mtrl's flag for detaching them is misspelt in its config,
        ``should_detach_task-encoding``, metaworld_encoder.yaml:58, so the one the code
        reads, moe_layer.py:207-209, is unset)."""
        return torch.softmax(self.attention(encoding), dim=-1)

    def body(self, x: torch.Tensor, ctx: TaskContext) -> torch.Tensor:
        assert isinstance(ctx, EncodedContext) and ctx.encoding is not None
        weights = self.attention_weights(ctx.encoding)  # per chunk
        return torch.einsum("ck,cnkd->cnd", weights, self.experts(x))


class CAREHead(ConditionedNet):
    """The MLP after the mixture: ``[encoding, task encoding, extra]`` to the output."""

    def __init__(self, in_dim: int, sizes: Sequence[int], out_dim: int):
        super().__init__()
        widths = (in_dim, *sizes)
        self.trunk = nn.Sequential(relu_mlp(in_dim, tuple(sizes)), nn.Linear(widths[-1], out_dim))

    def body(self, x: torch.Tensor, ctx: TaskContext) -> torch.Tensor:
        return self.trunk(x)


def with_task_encoding(encoding: torch.Tensor, ctx: EncodedContext,
                       *extra: torch.Tensor) -> torch.Tensor:
    """``[C, c, d + context + extra]``: each sample's encoding, its chunk's task encoding
    and what follows (a critic's action)."""
    assert ctx.encoding is not None
    context = ctx.encoding.unsqueeze(1).expand(-1, encoding.shape[1], -1)
    return torch.cat([encoding, context, *extra], dim=-1)


class CARECritic(nn.Module):
    """One Q head over the ``encoder`` whose Parameters it shares with the other critic."""

    def __init__(self, encoder: Mixture, head: CAREHead, obs_dim: int):
        super().__init__()
        self.encoder, self.head, self.obs_dim = encoder, head, obs_dim

    def forward(self, x: torch.Tensor, ctx: TaskContext, detach: bool = False) -> torch.Tensor:
        """``x = [obs, action]``; ``detach``: cut from every parameter and from the task
        encoder (the critics as the actor loss sees them)."""
        assert isinstance(ctx, EncodedContext)
        if detach:
            ctx = ctx.detached()
        encoding = self.encoder(x[..., :self.obs_dim], ctx, detach)
        return self.head(with_task_encoding(encoding, ctx, x[..., self.obs_dim:]), ctx, detach)


class CAREActor(nn.Module):
    """The policy network: its own attention over the critics' experts, and a trunk that
    reads their encoding and the task encoding, both detached."""

    def __init__(self, mixture: Mixture, head: CAREHead):
        super().__init__()
        self.mixture, self.head = mixture, head
        # mtrl's actor optimiser holds its trunk alone (sac.py:92-94,672): frozen here
        self.mixture.attention.requires_grad_(False)

    def forward(self, obs: torch.Tensor, ctx: TaskContext, detach: bool = False
                ) -> torch.Tensor:
        assert isinstance(ctx, EncodedContext)
        ctx = ctx.detached()
        encoding = self.mixture(obs, ctx).detach()
        return self.head(with_task_encoding(encoding, ctx), ctx, detach)

"""``care``: CARE (Sodhani et al. 2021) on the SAC core: a mixture of state encoders
attended from the task's metadata (its description's sentence embedding).

Built as CARE's official code builds it (facebookresearch/mtrl; ``nn/care.py`` cites
each part): one task encoder for the agent, trained by the critic loss alone; one
mixture of experts under both critics, its target following at ``encoder_tau``; the
actor's experts tied to the critics' and detached in the actor loss. The embeddings
come from ``taco_bench/data/task-embeddings.json`` (``methods/care_metadata.py``).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from torch import nn

from taco_bench.cards.schema import CardError, param
from taco_bench.methods.base import TaskSpec
from taco_bench.methods.care_metadata import metadata_embeddings
from taco_bench.methods.sac import SACAgent, SACConfig, network
from taco_bench.nn.care import (
    CAREActor,
    CARECritic,
    CAREHead,
    EncodedContext,
    Experts,
    Mixture,
    TaskEncoder,
    tie_parameters,
    with_task_encoding,
)
from taco_bench.store.checkpoint import State


@dataclass(frozen=True, kw_only=True)
class CAREConfig(SACConfig):
    """SAC's hyper-parameters (``hidden_sizes``: the trunk) and CARE's encoder."""

    num_experts: int = param(4, help="k, the state encoders of the mixture")
    encoder_dim: int = param(50, help="width of each encoder (and of its output)")
    context_sizes: tuple[int, ...] = param(
        (100, 50, 50, 50, 50), help="layers of the task encoder of the metadata embedding")
    attention_sizes: tuple[int, ...] = param(
        (50, 50), help="hidden layers of the attention MLP (task encoding -> k logits)")
    encoder_tau: float = param(
        0.05, help="Polyak rate of the target critics' mixture (their Q heads: tau)")
    task_encoder_lr: float = param(3e-4, help="Adam learning rate of the task encoder")

    def validate(self, source: str) -> None:
        super().validate(source)
        for name in ("num_experts", "encoder_dim"):
            if getattr(self, name) < 1:
                raise CardError(source, name, "must be >= 1")
        if not self.context_sizes or min(self.context_sizes) < 1:
            raise CardError(source, "context_sizes", "needs at least one positive width")
        if any(width < 1 for width in self.attention_sizes):
            raise CardError(source, "attention_sizes", "widths must be positive")
        if not 0.0 < self.encoder_tau <= 1.0:
            raise CardError(source, "encoder_tau", "must be in (0, 1]")
        if not self.task_encoder_lr > 0:
            raise CardError(source, "task_encoder_lr", "must be positive")
        if self.max_grad_norm is not None:
            raise CardError(source, "max_grad_norm", "is not defined for CARE: its two "
                            "critics share one mixture, so a norm per critic counts it "
                            "twice (mtrl clips nothing); leave it out")


class CARE(SACAgent):
    """CARE: metadata-attended mixture of encoders, encoding and context into SAC."""

    name: ClassVar[str] = "care"
    Config: ClassVar[type] = CAREConfig
    protocol_kinds: ClassVar[frozenset[str]] = frozenset({"mtrl"})

    def __init__(self, config: CAREConfig, spec: TaskSpec, device: torch.device, seed: int):
        self.metadata = metadata_embeddings(spec)  # before the networks that read it
        super().__init__(config, spec, device, seed)

    task_encoder = network("task_encoder")

    def build_networks(self) -> None:
        cfg, spec = self.config, self.spec
        context_dim = cfg.context_sizes[-1]
        nets = self.nets = nn.Module()
        nets.task_encoder = TaskEncoder(self.metadata, cfg.context_sizes)
        def mixture() -> Mixture:
            return Mixture(context_dim, cfg.attention_sizes,
                           Experts(cfg.num_experts, spec.obs_dim, cfg.encoder_dim))

        # The critics first: a tensor two modules hold is named after its first holder,
        # and the experts must be named as the critics' (the stacked update pairs each
        # target tensor with the critics' tensor of the same name).
        critic_in = cfg.encoder_dim + context_dim + spec.action_dim
        nets.critics = nn.ModuleList(
            CARECritic(mixture(), CAREHead(critic_in, cfg.hidden_sizes, 1), spec.obs_dim)
            for _ in range(2))
        shared = nets.critics[0].encoder
        tie_parameters(shared, nets.critics[1].encoder)  # one mixture under both heads
        nets.targets = copy.deepcopy(nets.critics).requires_grad_(False)  # keeps the tie
        nets.actor = CAREActor(mixture(), CAREHead(cfg.encoder_dim + context_dim,
                                                   cfg.hidden_sizes, 2 * spec.action_dim))
        tie_parameters(shared.experts, nets.actor.mixture.experts)  # the critics' experts
        nets.log_alpha = nn.Parameter(
            torch.full((spec.num_tasks,), math.log(cfg.init_temperature), device=self.device))
        for module in (nets.task_encoder, nets.actor, nets.critics, nets.targets):
            module.to(self.device)

    def optimizer_parts(self) -> tuple[tuple[str, Any, float], ...]:
        """mtrl's four Adams: the actor's trunk alone (sac.py:92-94,672; the experts are
        the critics'), the critics with their mixture, the task encoder
        (sac.py:114-123), the temperatures."""
        cfg = self.config
        return (("actor", self.actor.head.parameters(), cfg.actor_lr),
                ("critic", self.critics.parameters(), cfg.critic_lr),
                ("task_encoder", self.task_encoder.parameters(), cfg.task_encoder_lr),
                ("alpha", [self.log_alpha], cfg.alpha_lr))

    def context(self, chunk_task: torch.Tensor, role: str = "actor") -> EncodedContext:
        """The task encoding of each chunk: with its graph for the critics, whose loss
        alone trains the task encoder (mtrl's losses_to_train, metaworld_multitask.yaml:21;
        sac.py:451-461); detached for the actor, and for the targets, which read the
        online task encoder as mtrl's do (sac.py:276-278)."""
        encoding = self.task_encoder(chunk_task)
        if role != "critic":
            encoding = encoding.detach()
        return EncodedContext(chunk_task=chunk_task, encoding=encoding)

    def q_values(self, critics: nn.ModuleList, obs, action, ctx, detach: bool = False):
        """Both Q heads over one evaluation of the mixture they share."""
        if detach:
            ctx = ctx.detached()
        encoding = critics[0].encoder(obs, ctx, detach)
        inputs = with_task_encoding(encoding, ctx, action)
        q1, q2 = (critic.head(inputs, ctx, detach).squeeze(-1) for critic in critics)
        return q1, q2

    def target_tau(self, name: str) -> float:
        """The target mixture follows at ``encoder_tau``, the Q heads at ``tau`` (mtrl's
        critic_tau and encoder_tau: state_sac.yaml:22,24; sac.py:600-609)."""
        return self.config.encoder_tau if name.split(".")[1] == "encoder" else self.config.tau

    def modules(self) -> dict[str, nn.Module]:
        return {**super().modules(), "task_encoder": self.task_encoder}

    def policy_state(self) -> State:
        """The actor (its trunk, attention and the experts it shares) and the task
        encoder: all a deterministic evaluation runs."""
        return {**super().policy_state(), "task_encoder": self.task_encoder.state_dict()}

    def load_policy_state(self, state: State) -> None:
        super().load_policy_state(state)
        self.task_encoder.load_state_dict(state["task_encoder"])

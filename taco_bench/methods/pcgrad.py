"""``pcgrad``: PCGrad (Yu et al. 2020, gradient surgery) on multi-task SAC.

The network is multi-task SAC's (one-hot task id in the input). Each update takes
every task's gradient of the actor loss and of the critic loss (one forward and one
backward pass: ``nn/probed.py``), and for each task projects its gradient onto the
normal plane of every other task's gradient it conflicts with (negative inner
product), the other tasks in a random order drawn per task and per update; the sum of
the projected gradients is the step's gradient. Actor and critics are projected
separately, each over all of its parameters flattened (both critics are one
vector); the temperatures are per task already and are left as they are. The card's
``update_order`` says when: ``critic_first`` (mtrl's PCGrad agent, mtrl/agent/pcgrad.py,
shown by tests/data/golden/mtrl-pcgrad.json) projects the critic loss's gradients and
steps the critics, then the actor loss's on the updated critics; ``joint`` projects
both parts' gradients of one pass.

Summed, not averaged: the per-task gradients are those of the core's own loss (the
mean over chunks) split by task, so they add up to multi-task SAC's gradient, and
without conflicts (or with one task) this is multi-task SAC exactly.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import ClassVar

import torch
from torch import nn

from taco_bench.methods.base import Batch, Diagnostics
from taco_bench.methods.sac import SACAgent
from taco_bench.methods.stacking import ACTOR_PHASE, CRITIC_PHASE
from taco_bench.nn.layers import TaskContext
from taco_bench.nn.mlp import Family
from taco_bench.nn.probed import PROBED_ONE_HOT
from taco_bench.store.checkpoint import State


def projection_coefficients(gram: torch.Tensor, order: torch.Tensor) -> torch.Tensor:
    """``A [T, T]`` with PCGrad's projected gradients ``= A @ grads``, from the Gram matrix
    ``gram = grads @ grads.T`` alone.

    Every projection subtracts a multiple of an original gradient, so each projected
    gradient stays a combination of the originals, and every inner product the
    procedure reads is one of ``A @ gram``: the whole procedure runs on T x T numbers.
    ``order [T, S]``: for task i, the tasks it is projected against, in turn (a task is
    never projected against itself, and a zero gradient conflicts with nothing). At
    each turn every task is handled at once: a tensor loop of S steps, no host sync.
    """
    tasks = gram.shape[0]
    own = torch.arange(tasks, device=gram.device)
    identity = torch.eye(tasks, dtype=gram.dtype, device=gram.device)
    coefficients = identity
    squared = gram.diagonal().clamp_min(1e-20)
    for turn in range(order.shape[1]):
        other = order[:, turn]
        dot = (coefficients * gram[:, other].T).sum(1)  # projected_i . grads[other_i]
        conflict = (dot < 0) & (other != own)
        scale = torch.where(conflict, dot / squared[other], torch.zeros_like(dot))
        coefficients = coefficients - scale.unsqueeze(1) * identity[other]
    return coefficients


def project_conflicts(grads: torch.Tensor, order: torch.Tensor) -> torch.Tensor:
    """PCGrad's projection of per-task gradients ``grads [T, P]`` (see
    :func:`projection_coefficients` for ``order``)."""
    return projection_coefficients(grads @ grads.T, order) @ grads


def random_orders(tasks: int, generator: torch.Generator, device: torch.device
                  ) -> torch.Tensor:
    """``[T, T]``: a uniformly random order of all tasks for each task (itself included:
    :func:`project_conflicts` skips it), from the agent's generator."""
    keys = torch.rand(tasks, tasks, generator=generator, device=device)
    return keys.argsort(dim=1)


class PCGrad(SACAgent):
    """Multi-task SAC with per-task gradients de-conflicted by projection (PCGrad)."""

    name: ClassVar[str] = "pcgrad"
    family: ClassVar[Family] = PROBED_ONE_HOT
    protocol_kinds: ClassVar[frozenset[str]] = frozenset({"mtrl"})
    # The update writes gradients by hand between backward and the optimisers, which
    # the stacked (vmapped) update has no place for.
    stackable: ClassVar[bool] = False
    # Its own loss_and_backward is the joint order's; the critic-first order it defines
    # itself (critic_first_steps): the critic loss's per-task gradients projected before
    # the critics' step, then the actor loss's on the updated critics, as mtrl's PCGrad
    # agent projects each loss it is given on its own (mtrl/agent/pcgrad.py:118-168,
    # called by sac.py:336-346 for the critic, 403-413 for the actor). Any other order
    # would run the core's passes without the projection: refused by the core.
    ORDERS_WITH_OWN_HOOKS: ClassVar[tuple[str, ...]] = ("critic_first",)

    def __init__(self, *args, **kwargs):
        self._probes: dict | None = None  # set for the length of one objective
        super().__init__(*args, **kwargs)
        # per part, the fraction of task pairs in conflict, summed since the last train line
        self.conflicts = torch.zeros(2, device=self.device)
        self.conflict_updates = 0

    def context(self, chunk_task: torch.Tensor, role: str = "actor") -> TaskContext:
        probes = self._probes if role in ("actor", "critic") else None
        return TaskContext(chunk_task=chunk_task, probes=probes)

    def projected_parts(self) -> dict[str, list[nn.Parameter]]:
        """The parameter groups projected on their own: the actor's, the critics'."""
        return {"actor": list(self.actor.parameters()),
                "critic": list(self.critics.parameters())}

    def projection_order(self, part: str) -> torch.Tensor:
        """``[T, S]``: the order in which each task is projected against the others, for
        ``part`` in this update (hook: the golden test feeds mtrl's draws)."""
        return random_orders(self.spec.num_tasks, self.generator, self.device)

    def probed_pass(self, batch: Batch, noise: torch.Tensor, parts: Sequence[str]
                    ) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """The losses among ``parts`` in one forward pass through the probes, one backward
        pass, and each projected part that the pass reached given its projected gradient
        (the other parts' probes get no gradient and are left alone)."""
        tasks = self.spec.num_tasks
        groups = self.projected_parts()
        # sinks for each task's gradient of each parameter (nn/probed.py); never read
        probes = {p: torch.empty((tasks, *p.shape), device=p.device, requires_grad=True)
                  for params in groups.values() for p in params}
        self._probes = probes
        try:
            loss, losses, weights = self.objective(batch, noise, parts)
        finally:
            self._probes = None
        if loss.requires_grad:
            loss.backward()  # per-task gradients in the probes; log_alpha's as usual
        pairs = max(tasks * (tasks - 1), 1)
        for index, (part, params) in enumerate(groups.items()):
            if any(probes[p].grad is None for p in params):
                continue  # this pass's losses do not reach this part
            # per task, the flattened gradients of this part: [T, P] without copying them
            # into one tensor; the projection needs only their Gram matrix, then one
            # combination per param. The inner products are float32 as the gradients
            # are, as in the official code and mtrl's; the T x T recursion on them runs
            # in float64 (it costs nothing). A float64 Gram cost a quarter of the update
            # on a CPU (the conversion copies every gradient, and float64 skinny matmuls
            # are slow), for signs that differ from float32's only at a near-zero dot.
            flat = [probes[p].grad.reshape(tasks, -1) for p in params]
            gram = sum(g @ g.T for g in flat).double()
            self.conflicts[index] += (gram < 0).sum() / pairs
            coefficients = projection_coefficients(gram, self.projection_order(part))
            combination = coefficients.sum(0).float()  # [T]
            for p, g in zip(params, flat):
                p.grad = (combination @ g).view_as(p)
        return losses, weights

    def loss_and_backward(self, batch: Batch, noise: torch.Tensor
                          ) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """The joint order: every loss in one pass, actor and critics each projected."""
        losses, weights = self.probed_pass(batch, noise, (*CRITIC_PHASE, *ACTOR_PHASE))
        self.conflict_updates += 1
        return losses, weights

    def phase_pass(self, batch: Batch, noise: torch.Tensor, parts: Sequence[str]
                   ) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """mtrl's critic-first order (sac.py:580-599) with a projection per phase (its
        pcgrad.py replaces each phase's backward): the critics' per-task gradients
        projected in the critic phase, the actor's in the actor and temperature phase
        (the temperatures are per task: nothing to project)."""
        return self.probed_pass(batch, noise, tuple(parts))

    def critic_first_steps(self, batch: Batch, noise: torch.Tensor
                           ) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        stepped = super().critic_first_steps(batch, noise)
        self.conflict_updates += 1
        return stepped

    def compile_update(self, mode: str) -> bool:
        return False  # the probes are fresh tensors keyed by parameter every update

    def diagnostics(self) -> Diagnostics:
        """The mean fraction of task pairs whose gradients conflicted, per part, over
        the updates since the last train line."""
        mean = (self.conflicts / max(self.conflict_updates, 1)).tolist()
        self.conflicts.zero_()
        self.conflict_updates = 0
        return {"conflicting_pairs": dict(zip(self.projected_parts(), mean))}

    def state_dict(self) -> State:
        return {**super().state_dict(), "conflicts": self.conflicts.cpu(),
                "conflict_updates": self.conflict_updates}

    def load_state_dict(self, state: State) -> None:
        super().load_state_dict(state)
        self.conflicts.copy_(state["conflicts"])
        self.conflict_updates = state["conflict_updates"]

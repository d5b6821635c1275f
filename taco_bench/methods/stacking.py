"""Seeds stacked in one update: S agents of one method train as one batched computation.

Every tensor of the S agents' ``nets`` (actor, critics, target critics, temperatures,
PaCo's W) is stacked along a new leading seed axis, and each agent's own tensors
become views of its slice, so that acting, evaluation, checkpoints and the methods'
hooks work on each agent exactly as before. One update then runs each seed's
``objective`` under ``torch.func.vmap`` over the stacked tensors (a seed is one more
batch axis of the layers' matmuls), sums the S objectives (no parameter is shared,
so each seed's gradient is its own), and steps one fused Adam per part over the
stacked parameters (Adam is elementwise: S independent Adams). A critic-first card
(``update_order``) does that twice, as a lone agent does: the critics' objective and
step, then the actor's and temperature's on the updated critics (an actor-first card:
the other way round; a temperature-first card: the temperatures' objective and step,
then the critics' and actor's on the updated temperatures). Each seed keeps its
own generator, hence its own noise, and its own after-update hook (PaCo's w-reset).

The optimiser state in a seed's checkpoint is its slice of the stacked state, in the
format of its own optimiser (:class:`OptimizerSlice`): a stacked seed's files are
those of a lone run of it, and either kind of run resumes from them.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import nn

from taco_bench.methods.base import Batch
from taco_bench.methods.clipping import clip_grad_norms
from taco_bench.methods.compiled import compile_step
from taco_bench.store.checkpoint import State

# The losses of the two phases of a critic-first update (SACConfig.update_order), the
# critics' and then the actor's and temperature's: defined here, beneath methods/sac.py,
# which imports them.
CRITIC_PHASE, ACTOR_PHASE = ("critic",), ("actor", "alpha")
# A temperature-first update's two: the temperature's, then the critics' and the actor's.
TEMPERATURE_PHASE, AFTER_TEMPERATURE_PHASE = ("alpha",), ("critic", "actor")

BATCH_FIELDS = ("obs", "action", "reward", "next_obs", "terminated", "chunk_task",
                "chunk_valid")


class _Objective(nn.Module):
    """An agent's ``nets`` with its objective as the forward, for functional_call."""

    def __init__(self, agent: Any):
        super().__init__()
        self.nets = agent.nets
        object.__setattr__(self, "agent", agent)  # not a submodule: its nets are

    def forward(self, fields: tuple[torch.Tensor, ...], noise: torch.Tensor,
                parts: tuple[str, ...] | None = None):
        # a joint update calls objective as a method that overrides it (Soft-Module)
        # defines it: without parts
        if parts is None:
            return self.agent.objective(Batch(*fields), noise)
        return self.agent.objective(Batch(*fields), noise, parts)

    def tensors(self) -> dict[str, torch.Tensor]:
        """Parameters and buffers by name (a tied parameter once, under its first name)."""
        return {**dict(self.named_parameters()), **dict(self.named_buffers())}


class OptimizerSlice:
    """One seed's view of a stacked optimiser: its ``state_dict`` is what the seed's own
    optimiser would hold, and loading one writes the seed's slice of the stacked state."""

    def __init__(self, stacked: torch.optim.Optimizer, seed: int):
        self.stacked, self.seed = stacked, seed

    def state_dict(self) -> State:
        full = self.stacked.state_dict()
        state = {index: {key: value.clone() if key == "step" else value[self.seed].clone()
                         for key, value in entry.items()}
                 for index, entry in full["state"].items()}
        return {"state": state, "param_groups": full["param_groups"]}

    def load_state_dict(self, state: State) -> None:
        params = self.stacked.param_groups[0]["params"]
        for index, entry in state["state"].items():
            param = params[int(index)]
            target = self.stacked.state[param]
            for key, value in entry.items():
                value = value.to(param.device)
                if key == "step":  # one count for all the seeds: they step together (a
                    # seed that finished early has the lower count; the live ones count)
                    if "step" not in target or bool(value > target["step"]):
                        target[key] = value.clone()
                    continue
                if key not in target:
                    target[key] = torch.zeros_like(param, memory_format=torch.preserve_format)
                target[key][self.seed].copy_(value)


def _holders(module: nn.Module) -> dict[int, list[tuple[dict, str]]]:
    """Every (registry, name) that holds each parameter or buffer, by the tensor's id: a
    tied parameter (PaCo's shared W) has two."""
    holders: dict[int, list[tuple[dict, str]]] = {}
    for owner in module.modules():
        for registry in (owner._parameters, owner._buffers):
            for name, tensor in registry.items():
                if tensor is not None:
                    holders.setdefault(id(tensor), []).append((registry, name))
    return holders


class StackedSAC:
    """S agents of one SAC-core method, updated as one (what ``SACAgent.stack`` returns)."""

    def __init__(self, agents: Sequence[Any]):
        if len(agents) < 2 or len({type(agent) for agent in agents}) != 1:
            raise ValueError("stacking takes two or more agents of one method")
        self.agents = list(agents)
        template = self.agents[0]
        # Each agent's objective module; the step runs a live one's (its Python state,
        # e.g. a transfer's exploration stage, is every live seed's: they are in step).
        self.objectives = [_Objective(agent) for agent in self.agents]
        tensors = self.objectives[0].tensors()
        self.names = list(tensors)
        # each optimiser's parameters by name, in its order, before the agents' tensors
        # become views (after that the optimisers would hold tensors no longer used)
        name_of = {id(tensor): name for name, tensor in tensors.items()}
        parts = {part: ([name_of[id(p)] for p in opt.param_groups[0]["params"]],
                        {k: v for k, v in opt.param_groups[0].items() if k != "params"})
                 for part, opt in template.optimizers.items()}
        self.stacked: dict[str, torch.Tensor] = {}
        for name, tensor in tensors.items():
            stacked = torch.stack([o.tensors()[name].detach() for o in self.objectives])
            self.stacked[name] = stacked.requires_grad_(tensor.requires_grad)
        for seed, objective in enumerate(self.objectives):
            self._alias(objective, seed)
        self.optimizers = {part: torch.optim.Adam([self.stacked[n] for n in names], **group)
                           for part, (names, group) in parts.items()}
        for seed, agent in enumerate(self.agents):
            agent.optimizers = {part: OptimizerSlice(opt, seed)
                                for part, opt in self.optimizers.items()}
        # each target tensor with its critic's, grouped by their Polyak rate
        self.polyak: dict[float, tuple[list[torch.Tensor], list[torch.Tensor]]] = {}
        for name in (n for n in self.names if n.startswith("nets.targets.")):
            tail = name.removeprefix("nets.targets.")
            targets, online = self.polyak.setdefault(template.target_tau(tail), ([], []))
            targets.append(self.stacked[name])
            online.append(self.stacked["nets.critics." + tail])
        self._compiled: Any = None
        self._compile_mode = ""

    def _alias(self, module: _Objective, seed: int) -> None:
        """Make every tensor of an agent's ``nets`` a view of its seed's stacked slice."""
        holders = _holders(module)
        for name, tensor in module.tensors().items():
            view = self.stacked[name].detach()[seed]
            alias = nn.Parameter(view, requires_grad=False) if isinstance(
                tensor, nn.Parameter) else view
            for registry, key in holders[id(tensor)]:
                registry[key] = alias

    # -- the update ---------------------------------------------------------------------
    def update(self, batches: Sequence[Batch], active: Sequence[bool] | None = None
               ) -> list[dict[str, torch.Tensor]]:
        """One gradient step of every seed on its own batch; ``active[s]`` False: seed
        s has finished (a transfer target that reached its threshold), its loss counts
        zero and its hook is not run (its files are written; what its tensors do from
        here on is never read)."""
        active = [True] * len(self.agents) if active is None else list(active)
        noise = torch.stack([agent.noise((2, *batch.action.shape))
                             for agent, batch in zip(self.agents, batches)])
        fields = tuple(torch.stack([getattr(b, f) for b in batches]) for f in BATCH_FIELDS)
        mask = torch.tensor(active, dtype=noise.dtype, device=noise.device)
        step = self.step if self._compiled is None else self._compiled
        if self._compile_mode == "reduce-overhead":
            torch.compiler.cudagraph_mark_step_begin()
        losses, weights = step(fields, noise, mask, active.index(True))
        stats = []
        for seed, (agent, batch) in enumerate(zip(self.agents, batches)):
            mine = {key: value[seed] for key, value in losses.items()}
            if active[seed]:
                agent.after_update(batch, mine, weights[seed])
            agent.updates += 1
            norm = weights[seed].sum().clamp_min(1.0)
            stats.append({key: (weights[seed] * value.detach()).sum() / norm
                          for key, value in mine.items()})
        return stats

    def step(self, fields: tuple[torch.Tensor, ...], noise: torch.Tensor, mask: torch.Tensor,
             live: int) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """Losses and backward of every seed at once, the stacked optimisers, Polyak;
        ``live`` is a seed still training, whose stage (hooks' state) all live share."""
        for optimizer in self.optimizers.values():
            optimizer.zero_grad(set_to_none=True)
        agent = self.agents[live]
        if agent.config.update_order == "critic_first":
            critic_part, actor_part = agent.phase_optimizers()
            losses, weights = self._phase(fields, noise, mask, live, CRITIC_PHASE,
                                          ("nets.critics.0.", "nets.critics.1."), critic_part)
            actor_losses, _ = self._phase(fields, noise, mask, live, ACTOR_PHASE,
                                          ("nets.actor.",), actor_part)
            losses = {**losses, **actor_losses}
        elif agent.config.update_order == "actor_first":
            critic_part, actor_part = agent.phase_optimizers()
            actor_losses, _ = self._phase(fields, noise, mask, live, ACTOR_PHASE,
                                          ("nets.actor.",), actor_part)
            agent.bound_temperature(self.stacked["nets.log_alpha"])  # before the targets
            losses, weights = self._phase(fields, noise, mask, live, CRITIC_PHASE,
                                          ("nets.critics.0.", "nets.critics.1."), critic_part)
            losses = {**losses, **actor_losses}
        elif agent.config.update_order == "temperature_first":
            alpha_part, rest = agent.phase_optimizers("alpha")
            losses, _ = self._phase(fields, noise, mask, live, TEMPERATURE_PHASE, (),
                                    alpha_part)
            agent.bound_temperature(self.stacked["nets.log_alpha"])  # before the losses
            rest_losses, weights = self._phase(
                fields, noise, mask, live, AFTER_TEMPERATURE_PHASE,
                ("nets.actor.", "nets.critics.0.", "nets.critics.1."), rest)
            losses = {**losses, **rest_losses}
        else:
            losses, weights = self._phase(
                fields, noise, mask, live, None,
                ("nets.actor.", "nets.critics.0.", "nets.critics.1."),
                agent.stepped_optimizers())
        self.agents[live].bound_temperature(self.stacked["nets.log_alpha"])  # every seed's
        with torch.no_grad():
            for tau, (targets, online) in self.polyak.items():
                torch._foreach_lerp_(targets, online, tau)
        return losses, weights

    def _phase(self, fields: tuple[torch.Tensor, ...], noise: torch.Tensor,
               mask: torch.Tensor, live: int, parts: tuple[str, ...] | None,
               clipped: tuple[str, ...], optimizers: Sequence[Any]
               ) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """Every seed's objective over ``parts`` (None: all, in one pass) at once, its
        backward, the gradients of the networks named by ``clipped`` prefixes clipped
        per seed (if the card clips), and the ``optimizers`` (the agent's slices) stepped
        over the stacked tensors."""
        params = {name: self.stacked[name] for name in self.names}
        objective = self.objectives[live]

        def seed_objective(tensors, seed_fields, seed_noise):
            return torch.func.functional_call(objective, tensors,
                                              (seed_fields, seed_noise, parts))

        loss, losses, weights = torch.func.vmap(seed_objective)(params, fields, noise)
        total = (loss * mask).sum()
        if total.requires_grad:  # a transfer's exploration stage trains no actor
            total.backward()
        max_norm = self.agents[live].config.max_grad_norm
        if max_norm is not None:  # each seed's networks, as a lone seed's
            groups = [[t for n, t in self.stacked.items() if n.startswith(prefix)]
                      for prefix in clipped]
            clip_grad_norms(groups, max_norm, per_seed=True)
        for optimizer in optimizers:
            optimizer.stacked.step()
        return losses, weights

    def compile_update(self, mode: str) -> bool:
        self._compile_mode = mode
        self._compiled = compile_step(self.step, mode)
        return True

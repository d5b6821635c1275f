"""The SAC core every reference method shares.

Twin Q with Polyak-averaged target critics, a tanh-squashed Gaussian policy with
bounded log-std (tanh-rescaled into its bounds, as mtrl does, or clamped to them, as
the PaCo, Soft-Module and MOORE codes do: ``log_std_transform``), a learned
temperature per task (target entropy -|A|; its log optionally bounded, as the PaCo
code bounds it), Adam, discount 0.99, optionally each network's gradient clipped by
its global norm (Soft-Module's code). Truncations are bootstrapped through: only
``terminated`` cuts the target, and Meta-World never terminates.

The losses are computed per chunk of a task-grouped batch, weighted per chunk
(``chunk_weights``: filler chunks and PaCo's loss maskout weigh 0) and averaged. The
card's ``update_order`` says when each network steps: ``joint`` computes the three
losses in one pass and sums them into one backward pass, the actor seeing the
critics as they were before this step; ``critic_first`` (mtrl's sac.py) steps the
critics on their loss, then the actor and temperature on the updated critics;
``actor_first`` (MushroomRL's SAC, MOORE's MTSAC) steps the actor and the temperature
first, then the critics on targets from the updated actor and temperature;
``temperature_first`` (Soft-Module's MTSAC) steps the temperatures first, then the
critics and the actor in one pass that reads the updated temperatures. Either
way the actor loss evaluates the critics on detached parameters, so each loss
reaches only its own network.

A method is this class with another network ``family`` (or its own networks, from
``make_network``) and, where it needs them, the hooks ``context`` (what a chunk's
task means to the network), ``chunk_weights`` and ``after_update``.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
import torch.nn.functional as F
from torch import nn

from taco_bench.cards.schema import CardError, param
from taco_bench.cards.seeding import sampling_seed
from taco_bench.methods.base import Batch, Method, TaskSpec
from taco_bench.methods.clipping import clip_grad_norms
from taco_bench.methods.compiled import compile_step
from taco_bench.methods.stacking import (
    ACTOR_PHASE,
    AFTER_TEMPERATURE_PHASE,
    CRITIC_PHASE,
    TEMPERATURE_PHASE,
    StackedSAC,
)
from taco_bench.nn.layers import INIT_SCHEMES, TaskContext, xavier_zero_bias_
from taco_bench.nn.mlp import PLAIN, Family, TaskMLP
from taco_bench.store.checkpoint import State

LOG_2 = math.log(2.0)
LOG_STD_TRANSFORMS = ("tanh", "clamp")
TEMPERATURE_LOSSES = ("log_alpha", "alpha")
UPDATE_ORDERS = ("joint", "critic_first", "actor_first", "temperature_first")
TANH_LOG_PROBS = ("exact", "clamped")
CLAMPED_TANH_EPS = 1e-6  # pytorch_sac's and mtrl's floor under 1 - tanh(u)^2 (actor.py:66)
LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


@dataclass(frozen=True, kw_only=True)
class SACConfig:
    """SAC hyper-parameters; defaults are the paper's tab:general_hyperparameter."""

    batch_size: int = param(1280, help="transitions per gradient step, over all tasks")
    hidden_sizes: tuple[int, ...] = param((400, 400, 400), help="MLP hidden layer widths")
    actor_lr: float = param(3e-4, help="policy learning rate (Adam)")
    critic_lr: float = param(3e-4, help="Q learning rate (Adam)")
    alpha_lr: float = param(3e-4, help="temperature learning rate (Adam)")
    discount: float = param(0.99, help="discount factor gamma")
    tau: float = param(0.005, help="Polyak factor of the target critics, every update")
    init_temperature: float = param(1.0, help="initial temperature alpha of every task")
    log_std_min: float = param(-5.0, help="lower bound of the policy's log-std")
    log_std_max: float = param(2.0, help="upper bound of the policy's log-std")
    log_std_transform: str = param(
        "tanh", help="how the actor's raw log-std meets its bounds: 'tanh' rescales it into "
        "them (mtrl, pytorch_sac; a zero output sits mid-way), 'clamp' clips it (the PaCo, "
        "Soft-Module and MOORE codes; a zero output is std 1)")
    log_alpha_min: float | None = param(
        None, help="floor of log alpha where it is read (the PaCo code's min_log_alpha); "
        "none: unbounded")
    log_alpha_max: float | None = param(
        None, help="ceiling of log alpha, the parameter clamped to it after every step (the "
        "PaCo code's max_log_alpha); none: unbounded")
    temperature_loss: str = param(
        "log_alpha", help="what the temperature loss differentiates: 'log_alpha', -log alpha "
        "(log pi + H) (SAC's paper, PaCo, Soft-Module, MOORE), or 'alpha', alpha (-log pi - H) "
        "with alpha = exp(log alpha) (mtrl): the same sign, a gradient alpha times larger")
    target_entropy: float | None = param(
        None, help="the entropy the temperature steers the policy's towards; none: -|A| "
        "(SAC's paper and mtrl; the PaCo code's ALF default is |A| log(0.2) for actions in "
        "[-1, 1])")
    max_grad_norm: float | None = param(
        None, help="each network's gradient (the actor's, each critic's) scaled to at most "
        "this global L2 norm before the step (Soft-Module's code: 1.0); none: unclipped")
    replay_capacity: int = param(1_000_000, help="replay buffer size, all tasks together")
    updates_per_vector_step: int = param(1, help="gradient steps per step of the vector env")
    # Added by issue 34 with the behaviour before as their unhashed default, so that the
    # cards that keep it keep their hash (and their records).
    init_scheme: str = param(
        "torch_default", unhashed_default=True,
        help="how every layer of the agent starts: 'torch_default', torch.nn.Linear's (weights "
        "and biases uniform within 1/sqrt(fan_in)), or 'xavier_uniform_zero_bias', Xavier-"
        "uniform weights (each task's head, each of K sets on its own) and zero biases "
        "(mtrl's weight_init, pytorch_sac's)")
    update_order: str = param(
        "joint", unhashed_default=True,
        help="when each network steps: 'joint', the three losses in one pass and one backward, "
        "the actor and temperature on the critics as they were before this step, or "
        "'critic_first', the critics stepped on their loss, then the actor and temperature "
        "on the updated critics (mtrl's sac.py, pytorch_sac), or 'actor_first', the actor "
        "and temperature stepped first, then the critics on targets from the updated actor "
        "and temperature (MushroomRL's SAC, MOORE's MTSAC), or 'temperature_first', the "
        "temperatures stepped first, then the critics and the actor in one pass that reads "
        "the updated temperatures (Soft-Module's MTSAC)")
    # the init_scheme values a method's config accepts: a method whose code starts its
    # networks otherwise adds its own (and overrides SACAgent.reinitialise_networks)
    init_schemes: ClassVar[tuple[str, ...]] = INIT_SCHEMES
    tanh_log_prob: str = param(
        "exact", unhashed_default=True,
        help="log pi's tanh correction: 'exact', 2 (log 2 - u - softplus(-2u)) of the pre-tanh "
        "u, finite for every u, or 'clamped', log(relu(1 - tanh(u)^2) + 1e-6) (pytorch_sac, "
        "mtrl), floored where the action saturates")

    def validate(self, source: str) -> None:
        # TOML (and so --set) reads nan and inf as numbers, and every comparison below
        # lets nan through: a learning rate or temperature of nan or inf would train
        # a run to NaN weights instead of being refused here.
        import dataclasses

        for item in dataclasses.fields(self):
            value = getattr(self, item.name)
            if isinstance(value, float) and not math.isfinite(value):
                optional = " (or left out)" if item.default is None else ""
                raise CardError(source, item.name,
                                f"must be a finite number{optional}, got {value}")
        positive = ("batch_size", "actor_lr", "critic_lr", "alpha_lr", "init_temperature",
                    "replay_capacity", "updates_per_vector_step")
        for name in positive:
            if getattr(self, name) <= 0:
                raise CardError(source, name, "must be positive")
        if not 0.0 <= self.discount < 1.0:
            raise CardError(source, "discount", "must be in [0, 1)")
        if not 0.0 < self.tau <= 1.0:
            raise CardError(source, "tau", "must be in (0, 1]")
        if self.log_std_min >= self.log_std_max:
            raise CardError(source, "log_std_min", "must be below log_std_max")
        if self.max_grad_norm is not None and not self.max_grad_norm > 0:
            raise CardError(source, "max_grad_norm", "must be positive (or left out)")
        if self.temperature_loss not in TEMPERATURE_LOSSES:
            raise CardError(source, "temperature_loss",
                            f"must be one of {', '.join(TEMPERATURE_LOSSES)}")
        choices = (("log_std_transform", LOG_STD_TRANSFORMS), ("init_scheme", self.init_schemes),
                   ("update_order", UPDATE_ORDERS), ("tanh_log_prob", TANH_LOG_PROBS))
        for name, allowed in choices:
            if getattr(self, name) not in allowed:
                raise CardError(source, name, f"must be one of {', '.join(allowed)}")
        bounds = (self.log_alpha_min, self.log_alpha_max)
        if None not in bounds and bounds[0] >= bounds[1]:
            raise CardError(source, "log_alpha_min", "must be below log_alpha_max")
        start = math.log(self.init_temperature)
        if (bounds[0] is not None and start < bounds[0]) or (
                bounds[1] is not None and start > bounds[1]):
            raise CardError(source, "init_temperature",
                            "its log must lie within log_alpha_min and log_alpha_max")
        if any(width <= 0 for width in self.hidden_sizes):
            raise CardError(source, "hidden_sizes", "widths must be positive")


def bounded_log_std(raw: torch.Tensor, config: SACConfig) -> torch.Tensor:
    """The actor's raw log-std output within [log_std_min, log_std_max], by the card's
    ``log_std_transform``: a tanh rescaling (smooth; a zero output is the middle of the
    range, std exp(-9) ~ 1e-4 for mtrl's [-20, 2]) or a clamp (a zero output is std 1;
    no gradient beyond the bounds)."""
    lo, hi = config.log_std_min, config.log_std_max
    if config.log_std_transform == "clamp":
        return raw.clamp(lo, hi)
    return lo + 0.5 * (hi - lo) * (torch.tanh(raw) + 1.0)


def network(name: str) -> property:
    """An agent attribute that reads ``agent.nets.<name>``: while the stacked update
    swaps the tensors of ``nets`` for batched ones, the agent's code sees those."""
    return property(lambda agent: getattr(agent.nets, name), doc=f"``nets.{name}``")


def make_adam(params, lr: float, device: torch.device) -> torch.optim.Adam:
    # The fused kernel is one call for all tensors (CPU and CUDA); the for-loop
    # default costs a launch per tensor per step.
    return torch.optim.Adam(list(params), lr=lr, fused=True)


class SACAgent(Method):
    """SAC over task-grouped batches; subclasses pick the network family and hooks."""

    name: ClassVar[str] = "sac-core"
    Config: ClassVar[type] = SACConfig
    family: ClassVar[Family] = PLAIN
    protocol_kinds: ClassVar[frozenset[str]] = frozenset()
    stackable: ClassVar[bool] = True

    @classmethod
    def stack(cls, agents: Sequence[SACAgent]) -> StackedSAC:
        """S seeds' agents as one update (see :mod:`taco_bench.methods.stacking`)."""
        return StackedSAC(agents)

    def __init__(self, config: SACConfig, spec: TaskSpec, device: torch.device, seed: int):
        super().__init__(config, spec, device, seed)
        self.refuse_unsupported_order()
        self.target_entropy = (-float(spec.action_dim) if config.target_entropy is None
                               else config.target_entropy)
        with torch.random.fork_rng(devices=[]):  # initialisation depends on the seed only
            torch.manual_seed(seed)
            self.build_networks()
            if config.init_scheme != "torch_default":
                self.reinitialise_networks()
        self.generator = torch.Generator(device=device).manual_seed(sampling_seed(seed))
        self.optimizers = self.make_optimizers()
        self.updates = 0
        self._compiled_step: Any = None  # set by compile_update
        self._compile_mode = ""

    # The hooks a critic-first (or actor-first) update cannot keep: it computes the losses
    # in two passes, the second after the first's step, where these see (or make) all
    # losses at once.
    JOINT_ONLY_HOOKS: ClassVar[tuple[str, ...]] = ("objective", "loss_and_backward",
                                                   "chunk_weights")
    # the orders other than 'joint' that a method's own hooks are written for
    ORDERS_WITH_OWN_HOOKS: ClassVar[tuple[str, ...]] = ()

    def refuse_unsupported_order(self) -> None:
        """A method whose own hooks need all losses from one pass (PaCo's maskout reads
        the actor's dQ/da to weigh the critic's loss; PCGrad projects their sum) refuses
        ``update_order = "critic_first"`` (or ``"actor_first"``) by name rather than training
        something else."""
        order = self.config.update_order
        if order == "joint" or order in self.ORDERS_WITH_OWN_HOOKS:
            return
        own = [name for name in self.JOINT_ONLY_HOOKS
               if getattr(type(self), name) is not getattr(SACAgent, name)]
        if own:
            raise CardError(f"method '{self.name}'", "update_order",
                            f"'{order}' is not defined for a method with its own "
                            f"{', '.join(own)} (they see every loss of one pass); use 'joint'")

    # -- construction (hooks) ---------------------------------------------------------
    def network_size(self) -> int:
        """The family's size argument: number of tasks (compositional nets: K)."""
        return self.spec.num_tasks

    def make_network(self, in_dim: int, out_dim: int, name: str) -> nn.Module:
        """One network of the agent (hook): a module taking ``(x [C, c, in_dim], ctx,
        detach)`` to ``[C, c, out_dim]``; by default the family's MLP."""
        return TaskMLP(self.family, in_dim, self.config.hidden_sizes, out_dim,
                       self.network_size(), name=name)

    def build_networks(self) -> None:
        cfg, spec = self.config, self.spec
        nets = self.nets = nn.Module()
        nets.actor = self.make_network(spec.obs_dim, 2 * spec.action_dim, "actor")
        nets.critics = nn.ModuleList(
            self.make_network(spec.obs_dim + spec.action_dim, 1, f"critic{i}")
            for i in range(2)
        )
        nets.targets = copy.deepcopy(nets.critics).requires_grad_(False)
        nets.log_alpha = nn.Parameter(
            torch.full((spec.num_tasks,), math.log(cfg.init_temperature), device=self.device)
        )
        for module in (nets.actor, nets.critics, nets.targets):
            module.to(self.device)  # built on the CPU: the same weights on every device

    def reinitialise_networks(self) -> None:
        """Every trained network (not the targets) by ``init_scheme`` instead of the
        layers' defaults, then the targets copied from the critics, as mtrl copies them
        (sac.py:133). Hook: a method whose config adds a scheme of its own code's
        (``init_schemes``) starts its networks by it here."""
        for name, module in self.nets.named_children():
            if name != "targets":
                xavier_zero_bias_(module)
        self.targets.load_state_dict(self.critics.state_dict())

    # Every tensor the agent trains or averages lives in ``nets``, one module, so that
    # the stacked update (methods/stacking.py) can swap them all for batched ones.
    actor = network("actor")
    critics = network("critics")
    targets = network("targets")
    log_alpha = network("log_alpha")  # [T] the log temperature of each task

    def optimizer_parts(self) -> tuple[tuple[str, Any, float], ...]:
        """(name, parameters, learning rate) of each optimiser (hook: CARE steps its
        actor's trunk alone and its task encoder on its own)."""
        cfg = self.config
        return (("actor", self.actor.parameters(), cfg.actor_lr),
                ("critic", self.critics.parameters(), cfg.critic_lr),
                ("alpha", [self.log_alpha], cfg.alpha_lr))

    def make_optimizers(self) -> dict[str, torch.optim.Optimizer]:
        """One Adam per part, over its trainable parameters (frozen ones get none)."""
        optimizers = {}
        for name, params, lr in self.optimizer_parts():
            trainable = [p for p in params if p.requires_grad]
            if trainable:
                optimizers[name] = make_adam(trainable, lr, self.device)
        return optimizers

    def context(self, chunk_task: torch.Tensor, role: str = "actor") -> TaskContext:
        """What chunk tasks mean to the ``role`` network ("actor", "critic", "target")."""
        return TaskContext(chunk_task=chunk_task)

    # -- policy -----------------------------------------------------------------------
    def policy(self, obs: torch.Tensor, ctx: TaskContext) -> tuple[torch.Tensor, torch.Tensor]:
        mean, raw_log_std = self.actor(obs, ctx).chunk(2, dim=-1)
        return mean, bounded_log_std(raw_log_std, self.config)

    def bounded_log_alpha(self) -> torch.Tensor:
        """[T] log alpha as the losses read it: floored at ``log_alpha_min`` if set (the
        PaCo code floors where it reads, and clamps the parameter only from above)."""
        floor = self.config.log_alpha_min
        return self.log_alpha if floor is None else self.log_alpha.clamp_min(floor)

    def bound_temperature(self, log_alpha: torch.Tensor) -> None:
        """After the optimiser step: the parameter clamped to ``log_alpha_max`` if set."""
        if self.config.log_alpha_max is not None:
            with torch.no_grad():
                log_alpha.clamp_(max=self.config.log_alpha_max)

    def noise(self, shape: torch.Size) -> torch.Tensor:
        return torch.randn(shape, generator=self.generator, device=self.device)

    @staticmethod
    def squashed_sample(mean: torch.Tensor, log_std: torch.Tensor, noise: torch.Tensor,
                        tanh_log_prob: str = "exact") -> tuple[torch.Tensor, torch.Tensor]:
        """tanh(mean + std * noise) and its log-density, its tanh correction by the card's
        ``tanh_log_prob``: the exact form of the pre-tanh u, or pytorch_sac's and mtrl's
        log(relu(1 - a^2) + 1e-6) of the action a (mtrl/agent/components/actor.py:62-66)."""
        pre_tanh = mean + log_std.exp() * noise
        gaussian = (-0.5 * noise.pow(2) - log_std - LOG_SQRT_2PI).sum(-1)
        action = torch.tanh(pre_tanh)
        if tanh_log_prob == "clamped":
            # mtrl's own float32 expression, so that its update is reproduced to the
            # rounding (tests/test_golden_updates.py). Ill-conditioned where |a| nears 1:
            # one rounding of a moves it by up to log(1 + 1.2e-7 / 1e-6) = 0.11 a
            # dimension, so kernels that round tanh otherwise (a compiled update's) give
            # other log pi there, as mtrl's own would. The same formula from u (no
            # cancellation) missed mtrl's 10th mtsac update by 2e-4 (measured).
            correction = torch.log(F.relu(1.0 - action.pow(2)) + CLAMPED_TANH_EPS).sum(-1)
        else:
            correction = (2.0 * (LOG_2 - pre_tanh - F.softplus(-2.0 * pre_tanh))).sum(-1)
        return action, gaussian - correction

    @torch.no_grad()
    def act(self, obs: torch.Tensor, task_ids: torch.Tensor, deterministic: bool) -> torch.Tensor:
        """Actions for ``obs [E, obs_dim]`` of tasks ``task_ids [E]`` (E chunks of one)."""
        mean, log_std = self.policy(obs.unsqueeze(1), self.context(task_ids, "actor"))
        if deterministic:
            return torch.tanh(mean).squeeze(1)
        # the sample of squashed_sample, without the log-density acting has no use for
        return torch.tanh(mean + log_std.exp() * self.noise(mean.shape)).squeeze(1)

    # -- learning ---------------------------------------------------------------------
    def q_values(self, critics: nn.ModuleList, obs, action, ctx, detach: bool = False):
        inputs = torch.cat([obs, action], dim=-1)
        q1, q2 = (critic(inputs, ctx, detach).squeeze(-1) for critic in critics)
        return q1, q2

    def losses(self, batch: Batch, noise: torch.Tensor,
               parts: Sequence[str] = (*CRITIC_PHASE, *ACTOR_PHASE)) -> dict[str, torch.Tensor]:
        """Per-chunk SAC losses ``[C]`` and diagnostics, from one forward pass.

        ``noise [2, C, c, A]`` is the policy's Gaussian noise for the next and the
        current observations, drawn outside so that this function is pure. ``parts``:
        which losses to compute, the critic's (with ``q``) and/or the actor's and the
        temperature's (with ``entropy`` and the action terms): a critic-first update
        computes them in two passes, around the critics' step.
        """
        cfg = self.config
        actor_ctx = self.context(batch.chunk_task, "actor")
        critic_ctx = self.context(batch.chunk_task, "critic")
        target_ctx = self.context(batch.chunk_task, "target")
        for ctx in (actor_ctx, critic_ctx, target_ctx):
            ctx.cache = {}  # each network's task weights are formed once in this pass
        alpha = self.bounded_log_alpha().exp()[batch.chunk_task].unsqueeze(1)  # [C, 1]
        out: dict[str, torch.Tensor] = {}
        if "critic" in parts:
            with torch.no_grad():
                next_mean, next_log_std = self.policy(batch.next_obs, actor_ctx)
                next_action, next_logp = self.squashed_sample(
                    next_mean, next_log_std, noise[0], cfg.tanh_log_prob)
                target_q = torch.min(*self.q_values(self.targets, batch.next_obs, next_action,
                                                    target_ctx))
                soft_next = target_q - alpha * next_logp
                target = batch.reward + cfg.discount * (1.0 - batch.terminated) * soft_next
            q1, q2 = self.q_values(self.critics, batch.obs, batch.action, critic_ctx)
            out["critic"] = ((q1 - target).pow(2) + (q2 - target).pow(2)).mean(1)
            out["q"] = q1.detach().mean(1)
        if "actor" in parts or "alpha" in parts:
            # the temperature's loss alone (a temperature-first update's first pass) reads
            # log pi detached: no graph through the actor for it
            with torch.set_grad_enabled(torch.is_grad_enabled() and "actor" in parts):
                mean, log_std = self.policy(batch.obs, actor_ctx)
                action, logp = self.squashed_sample(mean, log_std, noise[1],
                                                    cfg.tanh_log_prob)
        if "actor" in parts:
            q_pi = torch.min(*self.q_values(self.critics, batch.obs, action, critic_ctx,
                                            detach=True))
            out["actor"] = (alpha.detach() * logp - q_pi).mean(1)
            out.update(self.action_terms(batch, action.detach(), critic_ctx))
        if "alpha" in parts:
            log_alpha = self.bounded_log_alpha()[batch.chunk_task]
            if cfg.temperature_loss == "alpha":
                out["alpha"] = -(log_alpha.exp() * (logp.detach().mean(1) + self.target_entropy))
            else:
                out["alpha"] = -(log_alpha * (logp.detach().mean(1) + self.target_entropy))
            out["entropy"] = -logp.detach().mean(1)
        return out

    def action_terms(self, batch: Batch, action: torch.Tensor, critic_ctx: TaskContext
                     ) -> dict[str, torch.Tensor]:
        """Per-chunk ``[C]`` diagnostics of the policy's sampled (detached) actions that a
        method reads (hook: PaCo's maskout reads ||dQ/da||); none by default."""
        return {}

    def chunk_weights(self, batch: Batch, losses: dict[str, torch.Tensor]) -> torch.Tensor:
        """[C] weight of each chunk's losses (hook: PaCo masks exploding tasks)."""
        return batch.chunk_valid

    def after_update(self, batch: Batch, losses: dict[str, torch.Tensor],
                     weights: torch.Tensor) -> None:
        """Hook run after the optimiser step (PaCo resets the w of masked tasks)."""

    def target_tau(self, name: str) -> float:
        """The Polyak rate of the target tensor ``name`` (as named in ``targets``; hook:
        CARE's target mixture follows faster than its Q heads)."""
        return self.config.tau

    def soft_update_targets(self) -> None:
        by_tau: dict[float, tuple[list, list]] = {}
        for (name, target), online in zip(self.targets.named_parameters(),
                                          self.critics.parameters()):
            targets, onlines = by_tau.setdefault(self.target_tau(name), ([], []))
            targets.append(target.data)
            onlines.append(online.data)
        for tau, (targets, onlines) in by_tau.items():
            torch._foreach_lerp_(targets, onlines, tau)

    def trained_losses(self) -> tuple[str, ...]:
        """Which losses train this step (hook: a transfer's exploration stage trains
        only the critic)."""
        return ("critic", "actor", "alpha")

    def stepped_optimizers(self) -> list[torch.optim.Optimizer]:
        return list(self.optimizers.values())

    def objective(self, batch: Batch, noise: torch.Tensor,
                  parts: Sequence[str] = (*CRITIC_PHASE, *ACTOR_PHASE)
                  ) -> tuple[torch.Tensor, dict[str, torch.Tensor], torch.Tensor]:
        """(the scalar a step minimises, the per-chunk losses, the chunk weights): the
        trained losses among ``parts``, weighted per chunk and averaged over the chunks.
        Pure in its inputs and the agent's tensors, so the stacked update can vmap it over
        seeds."""
        # the joint update asks in losses(batch, noise), the hook's form before parts
        # existed, so that a method overriding it with two arguments still runs
        joint = tuple(parts) == (*CRITIC_PHASE, *ACTOR_PHASE)
        losses = self.losses(batch, noise) if joint else self.losses(batch, noise, parts)
        weights = self.chunk_weights(batch, losses)
        total = sum((losses[name] for name in self.trained_losses() if name in losses),
                    torch.zeros_like(weights))
        return (weights * total).sum() / weights.numel(), losses, weights

    def loss_and_backward(self, batch: Batch, noise: torch.Tensor
                          ) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """Losses, chunk weights and the backward pass of the weighted total."""
        loss, losses, weights = self.objective(batch, noise)
        loss.backward()
        return losses, weights

    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        """One gradient step; returns detached scalar diagnostics (no host sync)."""
        noise = self.noise((2, *batch.action.shape))
        if self._compiled_step is None:
            stats = self.step(batch, noise)
        else:
            if self._compile_mode == "reduce-overhead":
                torch.compiler.cudagraph_mark_step_begin()  # a new iteration of the graphs
            stats = self._compiled_step(batch, noise)
        self.updates += 1
        return stats

    def step(self, batch: Batch, noise: torch.Tensor) -> dict[str, torch.Tensor]:
        """The whole gradient step, given its noise: zero the gradients, losses and
        backward, the optimisers (by ``update_order``), Polyak, the after-update hook.
        What ``--compile`` compiles (and, on CUDA, replays as CUDA graphs)."""
        for optimizer in self.optimizers.values():
            optimizer.zero_grad(set_to_none=True)
        if self.config.update_order == "critic_first":
            losses, weights = self.critic_first_steps(batch, noise)
        elif self.config.update_order == "actor_first":
            losses, weights = self.actor_first_steps(batch, noise)
        elif self.config.update_order == "temperature_first":
            losses, weights = self.temperature_first_steps(batch, noise)
        else:
            losses, weights = self.loss_and_backward(batch, noise)
            self.clip_gradients(self.actor, *self.critics)
            for optimizer in self.stepped_optimizers():
                optimizer.step()
        self.bound_temperature(self.log_alpha)
        self.soft_update_targets()
        self.after_update(batch, losses, weights)
        norm = weights.sum().clamp_min(1.0)
        return {key: (weights * value.detach()).sum() / norm for key, value in losses.items()}

    def critic_first_steps(self, batch: Batch, noise: torch.Tensor
                           ) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """mtrl's order (sac.py:580-599): the critic loss, backward and the critics' step;
        then the actor and temperature losses on the updated critics, backward, and the
        other optimisers' steps (the temperature's loss reads log pi from the same pass,
        and alpha as it was before its own step, as mtrl's does: sac.py:373-437)."""
        critic_part, actor_part = self.phase_optimizers()
        losses, weights = self.phase_step(batch, noise, CRITIC_PHASE, critic_part, self.critics)
        actor_losses, _ = self.phase_step(batch, noise, ACTOR_PHASE, actor_part, [self.actor])
        return {**losses, **actor_losses}, weights

    def actor_first_steps(self, batch: Batch, noise: torch.Tensor
                          ) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """MushroomRL's order, as MOORE's MTSAC.fit has it (moore/algorithms/actor_critic/
        deep_actor_critic/mtsac.py:109-122): the actor and temperature losses on the
        step's starting networks (the actor's with alpha before its step), backward, their
        steps; then the critic loss, its targets' next actions drawn from the updated
        actor and weighed by the updated alpha, backward, the critics' step."""
        critic_part, actor_part = self.phase_optimizers()
        actor_losses, _ = self.phase_step(batch, noise, ACTOR_PHASE, actor_part, [self.actor])
        self.bound_temperature(self.log_alpha)  # before the targets read it
        losses, weights = self.phase_step(batch, noise, CRITIC_PHASE, critic_part, self.critics)
        return {**losses, **actor_losses}, weights

    def temperature_first_steps(self, batch: Batch, noise: torch.Tensor
                                ) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """Soft-Module's order (RchalYang/Soft-Module torchrl/algo/off_policy/mt_sac.py:
        99-228): the temperature loss from log pi of the step's starting actor, backward,
        the temperatures' step (unclipped); then the critic and actor losses in one pass
        that reads the updated temperatures (the targets' alpha, the actor's, a method's
        reweighting), the actor's next actions and the critics as the step started,
        backward, the gradients clipped, the other optimisers' steps."""
        first, rest = self.phase_optimizers("alpha")
        losses, _ = self.phase_step(batch, noise, TEMPERATURE_PHASE, first, [])
        self.bound_temperature(self.log_alpha)  # before the losses read it
        rest_losses, weights = self.phase_step(batch, noise, AFTER_TEMPERATURE_PHASE, rest,
                                               [self.actor, *self.critics])
        return {**losses, **rest_losses}, weights

    def phase_step(self, batch: Batch, noise: torch.Tensor, parts: Sequence[str],
                   optimizers: Sequence[Any], clipped: Sequence[nn.Module]
                   ) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """One phase of a two-phase update: its losses and backward (:meth:`phase_pass`),
        the gradients of ``clipped`` clipped, ``optimizers`` stepped; (losses, weights)."""
        losses, weights = self.phase_pass(batch, noise, parts)
        if clipped:
            self.clip_gradients(*clipped)
        for optimizer in optimizers:
            optimizer.step()
        return losses, weights

    def phase_pass(self, batch: Batch, noise: torch.Tensor, parts: Sequence[str]
                   ) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """The losses among ``parts`` and the backward of their weighted total, where it
        has a gradient (a transfer's exploration stage trains the critics alone, so its
        actor phase has none). PCGrad projects here."""
        loss, losses, weights = self.objective(batch, noise, parts)
        if loss.requires_grad:
            loss.backward()
        return losses, weights

    def phase_optimizers(self, part: str = "critic") -> tuple[list[Any], list[Any]]:
        """The stepped optimisers of a two-phase update: the critics' (the part named
        "critic"; a temperature-first update's: "alpha"), and every other, stepped after
        the actor's loss. CARE's task encoder is among the others: mtrl steps it last
        (sac.py:646-658, 507), so the actor's pass reads the encoding the critics' did."""
        first = [opt for name, opt in self.optimizers.items() if name == part]
        return first, [opt for opt in self.stepped_optimizers()
                       if all(opt is not other for other in first)]

    def clip_gradients(self, *networks: nn.Module) -> None:
        """Each network's gradient within ``max_grad_norm`` (if set), each on its own."""
        if self.config.max_grad_norm is not None:
            clip_grad_norms([list(net.parameters()) for net in networks],
                            self.config.max_grad_norm)

    def compile_update(self, mode: str) -> bool:
        """Compile :meth:`step` with ``torch.compile(mode=mode)``; it is compiled at the
        first update, and again where its Python state changes (a transfer's end of
        exploration, a new batch layout)."""
        self._compile_mode = mode
        self._compiled_step = compile_step(self.step, mode)
        return True

    # -- diagnostics and checkpoints ------------------------------------------------------
    def temperatures(self) -> list[float]:
        return self.bounded_log_alpha().detach().exp().cpu().tolist()

    def modules(self) -> dict[str, nn.Module]:
        return {"actor": self.actor, "critics": self.critics, "targets": self.targets}

    def state_dict(self) -> State:
        return {
            "modules": {name: m.state_dict() for name, m in self.modules().items()},
            "log_alpha": self.log_alpha.detach().cpu(),
            "optimizers": {name: opt.state_dict() for name, opt in self.optimizers.items()},
            "generator": self.generator.get_state(),
            "updates": self.updates,
        }

    def policy_state(self) -> State:
        """The actor: all a deterministic evaluation runs (PaCo adds its W)."""
        return {"actor": self.actor.state_dict()}

    def load_policy_state(self, state: State) -> None:
        self.actor.load_state_dict(state["actor"])

    def load_state_dict(self, state: State) -> None:
        for name, module in self.modules().items():
            module.load_state_dict(state["modules"][name])
        self.log_alpha.data.copy_(state["log_alpha"].to(self.device))
        for name, optimizer in self.optimizers.items():
            # A copy: torch's Optimizer.load_state_dict keeps the given moment tensors
            # where their dtype and device fit, so an agent loaded from another live
            # agent's state_dict would step the other's Adam moments too (a critic-first
            # update reads them between its two steps, where it shows).
            optimizer.load_state_dict(copy.deepcopy(state["optimizers"][name]))
        self.generator.set_state(state["generator"])
        self.updates = state["updates"]

"""``paco``: parameter-compositional SAC (theta_tau = Phi w_tau), loss maskout and w-reset.

Every weight and bias of the actor and of each critic is composed from K parameter
sets (Phi, separate per network) and the task's compositional vector w_tau. As in
the official PaCo code, one W is shared by actor, critics and target critics
(``share_w``; the paper leaves it open), all K copies of a layer start identical
and w ~ N(0, 1).

Loss maskout (Algorithm 1): a task whose total loss (critic + actor + temperature,
mean over its samples) exceeds ``loss_threshold`` has all its losses zeroed for the
step, and afterwards its w is replaced by a random convex combination of the w of
the tasks that did not explode. Only w is reset: not Phi, not Adam's state, not the
temperature. The decision and the reset are tensor operations: no host sync.

"Total loss" is the PaCo code's (``paco_mtsac.py``, ``_convert_loss_into_task_loss``,
on ALF's losses), per sample, which is not the sum of the losses we train on:

* critic: ALF's TD loss, the squared errors of both critics summed (no 0.5), counted
  at the first of ALF's two mini-batch time steps only (its second is zero-padded),
  so at half weight in the time mean: 0.5 (delta_1^2 + delta_2^2), half ours;
* actor: ALF's surrogate, whose value is 0.5 ||dQ_min/da||^2 at the policy's sampled
  action (its gradient is -Q's), plus alpha log pi. Ours is alpha log pi - Q, where -Q
  is hundreds on Meta-World and would move the threshold: the gradient we train on
  stays -Q's, and only the thresholded value takes the code's surrogate;
* temperature: log alpha (-log pi - H), as ours.

ALF averages over a window of 2 consecutive steps (``mini_batch_length=2``) where our
batch holds single transitions (s, a, r, s'): with ``actor_loss_states = "window"``
the actor and temperature terms are evaluated at s and s' and averaged, as ALF's
(tests/test_golden_paco.py replays the code's own update); with ``"current"`` at s
only, one state's in expectation.

Card values that select the PaCo code's update (issue 34; their defaults keep the
update before it, so cards that leave them out keep their hash):

* ``critic_loss_weight``: the critic loss's weight in the one objective, which W (one
  optimiser on the sum of all losses) sees; ALF's window mean counts the TD loss on its
  first step only, so 0.5 beside actor and temperature losses at full weight;
* ``actor_loss_states = "window"``: the actor and temperature losses averaged over each
  transition's current and next state, the next with the target's draw, as ALF's
  ``train_step`` over a window of two steps evaluates them (``"current"``: the current
  state only, one state's in expectation);
* ``w_reset = "alf"``: the reset as the code's ``after_update`` has it (mixing weights
  uniform draws L1-normalised over every task that did not explode, present in the
  batch or not; every exploding w set to 0 where all explode), decided on the losses
  the step was masked with (``"dirichlet_present"``: Dirichlet(1) over the
  non-exploding tasks present in the batch, no reset where none is, decided on losses
  recomputed after the temperature step);
* ``adam = "alf_tf"``: ALF's AdamTF (its epsilon 1e-7 added to the uncorrected
  sqrt(v)) for every optimiser, where torch's Adam adds 1e-8 to the bias-corrected one.

Transfer (Algorithm 2, ``from_source``): the new agent keeps only the source
policy's Phi (the critics start afresh), the new task's w starts as a random convex
combination of the trained tasks' w, and during the exploration stage it acts with
pi_explore (w = W beta, beta uniform on the simplex over the trained tasks, redrawn
per episode) while only the critic trains.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import torch
from torch import nn

from taco_bench.cards.schema import CardError, param
from taco_bench.methods.base import Batch, Diagnostics, TaskSpec, TransferSource
from taco_bench.methods.sac import SACAgent, SACConfig, make_adam, network
from taco_bench.methods.stacking import ACTOR_PHASE, CRITIC_PHASE, OptimizerSlice
from taco_bench.nn.alf_init import alf_actor_init_, alf_critic_init_
from taco_bench.nn.layers import INIT_SCHEMES, TaskContext
from taco_bench.nn.mlp import COMPOSITIONAL, Family
from taco_bench.store.checkpoint import State

ACTOR_LOSS_STATES = ("current", "window")
W_RESETS = ("dirichlet_present", "alf")
ADAMS = ("torch", "alf_tf")


@dataclass(frozen=True, kw_only=True)
class PaCoConfig(SACConfig):
    """PaCo hyper-parameters: SAC's plus tab:paco_hyperparameter."""

    num_param_sets: int = param(5, help="K, the size of the parameter set Phi")
    init_schemes: ClassVar[tuple[str, ...]] = (*INIT_SCHEMES, "alf")
    init_scheme: str = param(
        "torch_default", unhashed_default=True,
        help="how every layer of the agent starts: 'torch_default', torch.nn.Linear's (weights "
        "and biases uniform within 1/sqrt(fan_in)), 'xavier_uniform_zero_bias' (mtrl's), or "
        "'alf', the PaCo code's on ALF: zero biases, the actor's hidden layers Xavier-uniform, "
        "its output a truncated normal of std 0.3/sqrt(fan_in), the critics' hidden layers "
        "uniform within 1/sqrt(fan_in) and their output within 0.003 (nn/alf_init.py); the "
        "K sets of a layer start identical under every scheme")
    loss_threshold: float = param(3e3, help="epsilon: a task's loss above it is masked out")
    w_lr: float = param(3e-4, help="learning rate of the compositional vectors w (Adam)")
    share_w: bool = param(
        True, help="one W for actor, critics and targets (official PaCo code); false: the "
        "actor and the critics each have their own (the paper leaves this open)")

    # Added by issue 34 with the behaviour before as their unhashed default (the module
    # docstring), so that the cards that keep it keep their hash.
    critic_loss_weight: float = param(
        1.0, unhashed_default=True,
        help="the critic loss's weight in the objective, beside the actor's and the "
        "temperature's: what a shared W sees (the critics' own Adam normalises it away); "
        "0.5 the PaCo code's, whose mean over ALF's two-step window counts the TD loss "
        "on the first step only")
    actor_loss_states: str = param(
        "current", unhashed_default=True,
        help="where the actor and temperature losses are evaluated: 'current', each "
        "transition's current state, or 'window', the mean over its current and next "
        "state (the next with the target's draw), as ALF's train_step over a window of "
        "two steps has them")
    w_reset: str = param(
        "dirichlet_present", unhashed_default=True,
        help="the w-reset of exploding tasks: 'dirichlet_present', Dirichlet(1) weights "
        "over the non-exploding tasks present in the batch (none: no reset), decided on "
        "losses recomputed after the step, or 'alf', the PaCo code's: uniform draws "
        "L1-normalised over every non-exploding task (none: w set to 0), decided on the "
        "losses the step was masked with")
    adam: str = param(
        "torch", unhashed_default=True,
        help="the optimiser of every part: 'torch', torch's Adam (epsilon 1e-8 added to "
        "the bias-corrected sqrt(v)), or 'alf_tf', ALF's AdamTF (epsilon 1e-7 added to "
        "the uncorrected sqrt(v), TensorFlow's convention)")

    def validate(self, source: str) -> None:
        super().validate(source)
        choices = (("actor_loss_states", ACTOR_LOSS_STATES), ("w_reset", W_RESETS),
                   ("adam", ADAMS))
        for name, allowed in choices:
            if getattr(self, name) not in allowed:
                raise CardError(source, name, f"must be one of {', '.join(allowed)}")
        if not self.critic_loss_weight > 0:
            raise CardError(source, "critic_loss_weight", "must be positive")
        if self.num_param_sets < 1:
            raise CardError(source, "num_param_sets", "K must be >= 1")
        if self.loss_threshold <= 0 or self.w_lr <= 0:
            raise CardError(source, "loss_threshold", "threshold and w_lr must be positive")


def simplex_weights(valid: torch.Tensor, rows: int, generator: torch.Generator) -> torch.Tensor:
    """[rows, T] weights, each row uniform on the simplex over the ``valid`` tasks.

    Normalised exponentials are Dirichlet(1, ..., 1): uniform on the simplex.
    """
    draws = torch.empty(rows, valid.numel(), device=valid.device).exponential_(
        generator=generator)
    draws = draws * valid.to(draws.dtype)
    return draws / draws.sum(dim=1, keepdim=True).clamp_min(1e-30)


def alf_mix_weights(keep: torch.Tensor, draws: torch.Tensor) -> torch.Tensor:
    """[T, T] the PaCo code's reset mix (paco_mtsac.py:816-835): each row the draws
    ``[T, T]`` (uniform) over the ``keep`` tasks' columns, L1-normalised as
    torch.nn.functional.normalize(p=1) normalises (divided by max(sum, 1e-12)), so a row
    with no task to keep is all 0 (the code's empty [K, 0] @ [0, n] product)."""
    kept = draws * keep.to(draws.dtype)
    return kept / kept.sum(dim=1, keepdim=True).clamp_min(1e-12)


class AdamTF(torch.optim.Optimizer):
    """ALF's AdamTF (alf/optimizers/adam_tf.py:88-141), our implementation: Adam with
    TensorFlow's epsilon, added to sqrt(v) before the bias correction, which is folded
    into the step size lr sqrt(1 - beta2^t) / (1 - beta1^t). With torch's Adam that is
    epsilon / sqrt(1 - beta2^t) on the corrected sqrt(v): 3.2e-6 at the first step for
    1e-7, where torch's default is 1e-8. Tensor ops only (the step count a float64
    tensor), so a compiled update traces it; the state is torch Adam's (step, exp_avg,
    exp_avg_sq), so the stacked update slices it as it slices Adam's."""

    def __init__(self, params, lr: float = 1e-3, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-7):
        super().__init__(params, {"lr": lr, "betas": tuple(betas), "eps": eps})

    @torch.no_grad()
    def step(self, closure=None):
        for group in self.param_groups:
            params = [p for p in group["params"] if p.grad is not None]
            if not params:
                continue
            beta1, beta2 = group["betas"]
            for p in params:
                state = self.state[p]
                if not state:
                    state["step"] = torch.zeros((), dtype=torch.float64, device=p.device)
                    state["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                    state["exp_avg_sq"] = torch.zeros_like(p,
                                                           memory_format=torch.preserve_format)
            states = [self.state[p] for p in params]
            steps = [state["step"] for state in states]
            avgs = [state["exp_avg"] for state in states]
            squares = [state["exp_avg_sq"] for state in states]
            grads = [p.grad for p in params]
            torch._foreach_add_(steps, 1.0)
            torch._foreach_lerp_(avgs, grads, 1.0 - beta1)
            torch._foreach_mul_(squares, beta2)
            torch._foreach_addcmul_(squares, grads, grads, value=1.0 - beta2)
            denominators = torch._foreach_sqrt(squares)
            torch._foreach_add_(denominators, group["eps"])
            updates = torch._foreach_div(avgs, denominators)
            sizes = [-group["lr"] * torch.sqrt(1.0 - beta2 ** t) / (1.0 - beta1 ** t)
                     for t in steps]
            torch._foreach_mul_(updates, sizes)
            torch._foreach_add_(params, updates)
        return None


class PaCo(SACAgent):
    """PaCo: compositional actor and critics, loss maskout and w-reset, uniform P."""

    name: ClassVar[str] = "paco"
    Config: ClassVar[type] = PaCoConfig
    family: ClassVar[Family] = COMPOSITIONAL
    protocol_kinds: ClassVar[frozenset[str]] = frozenset({"mtrl", "transfer"})
    transfer_modes: ClassVar[frozenset[str]] = frozenset({"finetune", "fixed-phi"})
    needs_source: ClassVar[bool] = True

    def __init__(self, config: PaCoConfig, spec: TaskSpec, device: torch.device, seed: int):
        self.exploring = False  # the transfer exploration stage (set by from_source)
        self.fixed_phi = False
        self.explore_w: torch.Tensor | None = None  # [E, K] pi_explore's w per env
        self.explore_tasks = 0  # trained (source) tasks pi_explore mixes over
        super().__init__(config, spec, device, seed)
        self.maskouts = torch.zeros(spec.num_tasks, dtype=torch.long, device=device)
        self.resets = torch.zeros(spec.num_tasks, dtype=torch.long, device=device)

    @classmethod
    def stack(cls, agents):
        """The core's stacked update; with ``adam = "alf_tf"`` its optimisers (torch's
        Adam, built from the agents' groups) become AdamTF over the same stacked tensors,
        so that a stacked seed steps as a lone one."""
        stacked = super().stack(agents)
        if agents[0].config.adam == "alf_tf":
            stacked.optimizers = {
                part: AdamTF(opt.param_groups[0]["params"], lr=opt.param_groups[0]["lr"],
                             betas=opt.param_groups[0]["betas"], eps=opt.param_groups[0]["eps"])
                for part, opt in stacked.optimizers.items()}
            for seed, agent in enumerate(stacked.agents):
                agent.optimizers = {part: OptimizerSlice(opt, seed)
                                    for part, opt in stacked.optimizers.items()}
        return stacked

    # -- construction -------------------------------------------------------------------
    def network_size(self) -> int:
        return self.config.num_param_sets

    def build_networks(self) -> None:
        super().build_networks()
        shape = (self.spec.num_tasks, self.config.num_param_sets)
        self.nets.w = nn.Parameter(torch.randn(shape).to(self.device))
        self.nets.critic_w = self.w if self.config.share_w else nn.Parameter(
            torch.randn(shape).to(self.device))

    def reinitialise_networks(self) -> None:
        """``init_scheme = "alf"``: the actor and the critics as ALF starts them
        (:mod:`taco_bench.nn.alf_init`); W keeps its standard-normal draw, ALF's too. The
        targets are then copied from the critics, as ALF's TargetUpdater does when it is
        built (alf/utils/common.py:151-193, copy=True; paco_mtsac.py:374-378)."""
        if self.config.init_scheme != "alf":
            return super().reinitialise_networks()
        alf_actor_init_(self.actor)
        for critic in self.critics:
            alf_critic_init_(critic)
        self.targets.load_state_dict(self.critics.state_dict())

    w = network("w")  # [T, K] each task's compositional vector (actor; and critics if shared)
    critic_w = network("critic_w")  # the critics' (the same Parameter as w when shared)

    def w_parameters(self) -> list[nn.Parameter]:
        return [self.w] if self.config.share_w else [self.w, self.critic_w]

    def make_optimizers(self) -> dict[str, torch.optim.Optimizer]:
        """One optimiser per part (the core's) and W's, each torch's Adam or ALF's
        AdamTF by the card's ``adam``."""
        if self.config.adam == "torch":
            optimizers = super().make_optimizers()
            optimizers["w"] = make_adam(self.w_parameters(), self.config.w_lr, self.device)
            return optimizers
        optimizers = {}
        parts = (*self.optimizer_parts(), ("w", self.w_parameters(), self.config.w_lr))
        for name, params, lr in parts:
            trainable = [p for p in params if p.requires_grad]
            if trainable:
                optimizers[name] = AdamTF(trainable, lr=lr)
        return optimizers

    def context(self, chunk_task: torch.Tensor, role: str = "actor") -> TaskContext:
        w = self.w if role == "actor" else self.critic_w
        if role == "target":  # the target critics share the critics' W but never train it
            w = w.detach()
        return TaskContext(chunk_task=chunk_task, w=w[chunk_task])

    # -- losses ----------------------------------------------------------------------------
    def losses(self, batch: Batch, noise: torch.Tensor,
               parts: tuple[str, ...] = (*CRITIC_PHASE, *ACTOR_PHASE)) -> dict[str, torch.Tensor]:
        """The core's losses, the critic's at ``critic_loss_weight``, the actor's and the
        temperature's (and their diagnostics) over ALF's window where the card says so,
        and ``maskout``, each chunk's loss as the PaCo code thresholds it, from this pass
        (the temperature before its step)."""
        cfg = self.config
        out = super().losses(batch, noise, parts)
        if "critic" in out and cfg.critic_loss_weight != 1.0:
            out["critic"] = cfg.critic_loss_weight * out["critic"]
        if "actor" in out and cfg.actor_loss_states == "window":
            # the next states with the draw the target took there (noise[0]), in the
            # actor's place (noise[1]): ALF's one train_step at the window's second step
            ahead = dataclasses.replace(batch, obs=batch.next_obs)
            there = super().losses(ahead, noise.flip(0), ACTOR_PHASE)
            for key, value in there.items():
                out[key] = 0.5 * (out[key] + value)
        if "critic" in out and "actor" in out:
            out["maskout"] = self.maskout_losses(batch, out)
        return out

    # -- loss maskout and w-reset ---------------------------------------------------------
    def action_terms(self, batch: Batch, action: torch.Tensor, critic_ctx: TaskContext
                     ) -> dict[str, torch.Tensor]:
        """``dqda``: 0.5 ||dQ_min/da||^2 per chunk, the value of ALF's actor surrogate.
        torch.func.grad, not autograd.grad, so that it runs under the stacked update's
        vmap; under no_grad, since only its value is used."""

        def q_min(a: torch.Tensor) -> torch.Tensor:
            return torch.min(*self.q_values(self.critics, batch.obs, a, critic_ctx,
                                            detach=True)).sum()

        with torch.no_grad():
            dqda = torch.func.grad(q_min)(action)
        return {"dqda": 0.5 * dqda.pow(2).sum(-1).mean(1)}

    def maskout_losses(self, batch: Batch, losses: dict[str, torch.Tensor]) -> torch.Tensor:
        """[C] each chunk's total loss as the PaCo code thresholds it (module docstring):
        0.5 critic + 0.5 ||dQ/da||^2 + alpha log pi + the temperature loss."""
        alpha = self.bounded_log_alpha().exp()[batch.chunk_task]
        alpha_log_pi = -alpha * losses["entropy"]
        # the critic term at the window's half weight, whatever weight it trains at
        critic = (0.5 / self.config.critic_loss_weight) * losses["critic"]
        return (critic + losses["dqda"] + alpha_log_pi + losses["alpha"]).detach()

    def task_losses(self, batch: Batch, losses: dict[str, torch.Tensor],
                    total: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """([T] mean total loss per task over its valid chunks, [T] task present), from
        the chunks' ``total`` (by default recomputed from ``losses``)."""
        if total is None:
            total = self.maskout_losses(batch, losses)
        tasks = self.spec.num_tasks
        # Out of place (index_add, not index_add_): the stacked update runs this under
        # torch.func.vmap, which cannot write batched values into an unbatched zeros.
        sums = total.new_zeros(tasks).index_add(0, batch.chunk_task, total * batch.chunk_valid)
        counts = batch.chunk_valid.new_zeros(tasks).index_add(
            0, batch.chunk_task, batch.chunk_valid)
        present = counts > 0
        return sums / counts.clamp_min(1.0), present

    def exploding_tasks(self, batch: Batch, losses: dict[str, torch.Tensor],
                        recompute: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """([T] the tasks whose loss exceeds the threshold, [T] the tasks in the batch),
        from the pass's ``maskout`` or (``recompute``) from the losses with the
        temperature as it is now."""
        total = None if recompute or "maskout" not in losses else losses["maskout"]
        per_task, present = self.task_losses(batch, losses, total)
        return present & (per_task > self.config.loss_threshold), present

    def reset_draws(self, shape: tuple[int, ...]) -> torch.Tensor:
        """Uniform draws for the PaCo code's reset mix (a golden test feeds its own)."""
        return torch.rand(shape, generator=self.generator, device=self.device)

    def chunk_weights(self, batch: Batch, losses: dict[str, torch.Tensor]) -> torch.Tensor:
        exploding, _ = self.exploding_tasks(batch, losses)
        return batch.chunk_valid * (~exploding[batch.chunk_task]).to(batch.chunk_valid.dtype)

    def after_update(self, batch: Batch, losses: dict[str, torch.Tensor],
                     weights: torch.Tensor) -> None:
        # Decided again rather than kept from chunk_weights (that one may run inside
        # vmap, and must leave nothing behind): from the pass's losses (w_reset "alf",
        # as the code keeps its mask from calc_loss, paco_mtsac.py:984-994, 800-803), or
        # recomputed with the temperature after its step ("dirichlet_present").
        alf = self.config.w_reset == "alf"
        exploding, present = self.exploding_tasks(batch, losses, recompute=not alf)
        self.maskouts += exploding.long()
        if self.fixed_phi or self.exploring:
            return  # transfer stages: only w_new (or only the critic) trains; keep w
        tasks = self.spec.num_tasks
        if alf:  # every task that did not explode, in the batch or not (paco_mtsac.py:805)
            can_reset = exploding
            beta = alf_mix_weights(~exploding, self.reset_draws((tasks, tasks)))
        else:
            keep = present & ~exploding
            can_reset = exploding & keep.any()
            beta = simplex_weights(keep, tasks, self.generator)  # [T, T]
        self.resets += can_reset.long()
        with torch.no_grad():
            for w in self.w_parameters():
                w.copy_(torch.where(can_reset[:, None], beta @ w, w))

    def diagnostics(self) -> Diagnostics:
        names = self.spec.task_names
        return {"maskouts": dict(zip(names, self.maskouts.tolist())),
                "w_resets": dict(zip(names, self.resets.tolist()))}

    # -- transfer -------------------------------------------------------------------------
    @classmethod
    def from_source(cls, config: PaCoConfig, spec: TaskSpec, source: TransferSource,
                    device: torch.device, seed: int) -> PaCo:
        """The new task's agent: the source policy's Phi, a fresh critic, w_new convex."""
        agent = cls(config, spec, device, seed)
        trained = source.spec.num_tasks
        agent.actor.load_state_dict(source.state["modules"]["actor"])  # Phi of the policy only
        source_w = source.state["w"].to(device)
        beta = simplex_weights(torch.ones(trained, dtype=torch.bool, device=device), 1,
                               agent.generator)
        with torch.no_grad():
            agent.w[:trained] = source_w
            agent.w[trained] = (beta @ source_w)[0]
        agent.explore_tasks = trained
        agent.exploring = True
        if source.mode == "fixed-phi":
            agent.fixed_phi = True
            agent.actor.requires_grad_(False)
        agent.optimizers = agent.make_optimizers()  # a frozen Phi gets no optimiser
        return agent

    @property
    def trains_during_exploration(self) -> bool:
        """The transfer exploration stage trains the critic; MTRL's does not train."""
        return self.exploring

    def trained_losses(self) -> tuple[str, ...]:
        return ("critic",) if self.exploring else ("critic", "actor", "alpha")

    def stepped_optimizers(self) -> list[torch.optim.Optimizer]:
        if self.exploring:  # the policy (Phi, w and temperature) stays as transferred
            return [self.optimizers["critic"]]
        return list(self.optimizers.values())

    def end_exploration(self) -> None:
        self.exploring = False

    def new_episodes(self, done: np.ndarray) -> None:
        """pi_explore redraws its beta for every env that starts an episode."""
        if self.explore_w is not None:
            fresh = self._explore_w(int(done.sum()))
            self.explore_w[torch.as_tensor(done, device=self.device)] = fresh

    def _explore_w(self, rows: int) -> torch.Tensor:
        trained = torch.zeros(self.spec.num_tasks, dtype=torch.bool, device=self.device)
        trained[: self.explore_tasks] = True
        return simplex_weights(trained, rows, self.generator) @ self.w.detach()

    @torch.no_grad()
    def explore(self, obs: np.ndarray, task_ids: np.ndarray) -> np.ndarray | None:
        """pi_explore: the policy at theta = Phi W beta, sampled (transfer only; in MTRL
        the exploration stage is uniform random, so this returns None)."""
        if not self.exploring:
            return None
        if self.explore_w is None or self.explore_w.shape[0] != len(obs):
            self.explore_w = self._explore_w(len(obs))
        x = torch.as_tensor(obs, dtype=torch.float32, device=self.device).unsqueeze(1)
        ids = torch.as_tensor(task_ids, device=self.device)
        mean, log_std = self.policy(x, TaskContext(chunk_task=ids, w=self.explore_w))
        action, _ = self.squashed_sample(mean, log_std, self.noise(mean.shape))
        return action.squeeze(1).cpu().numpy()

    # -- checkpoints ------------------------------------------------------------------------
    def state_dict(self) -> State:
        state = super().state_dict()
        state.update(w=self.w.detach().cpu(), critic_w=self.critic_w.detach().cpu(),
                     maskouts=self.maskouts.cpu(), resets=self.resets.cpu(),
                     exploring=self.exploring, fixed_phi=self.fixed_phi,
                     explore_tasks=self.explore_tasks,
                     explore_w=None if self.explore_w is None else self.explore_w.cpu())
        return state

    @staticmethod
    def task_weights(state: State) -> np.ndarray:
        """Each task's compositional vector, W ``[tasks, K]``, from a saved
        :meth:`state_dict`: what ``python -m taco_bench.plot`` draws the PCA of, so that
        only the method knows where in its state w is."""
        return state["w"].numpy()

    def policy_state(self) -> State:
        return {**super().policy_state(), "w": self.w.detach().cpu()}

    def load_policy_state(self, state: State) -> None:
        super().load_policy_state(state)
        with torch.no_grad():
            self.w.copy_(state["w"])

    def load_state_dict(self, state: State) -> None:
        if state["fixed_phi"] != self.fixed_phi:
            raise ValueError("checkpoint and agent disagree on fixed-phi")
        super().load_state_dict(state)
        with torch.no_grad():
            self.w.copy_(state["w"])
            if not self.config.share_w:
                self.critic_w.copy_(state["critic_w"])
        self.maskouts.copy_(state["maskouts"])
        self.resets.copy_(state["resets"])
        self.exploring, self.explore_tasks = state["exploring"], state["explore_tasks"]
        saved = state["explore_w"]
        self.explore_w = None if saved is None else saved.to(self.device)

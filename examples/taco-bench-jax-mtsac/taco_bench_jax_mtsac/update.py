"""Multi-task SAC's state and its update, as pure JAX functions (jit-compiled once).

The update is mtrl's, on the one-hot network, as the reference ``mtsac`` computes it
(``baselines/mtsac.toml``: update_order = "critic_first", temperature_loss = "alpha"):

1. the critics step on the soft Bellman error, the target from the target critics and
   the next action sampled from the current policy;
2. the actor and the temperatures step on the *updated* critics: the actor on
   alpha log pi - min Q, each task's temperature on alpha (-log pi - H), H = -|A|;
3. the target critics follow the critics by Polyak averaging (tau).

Every loss is a mean over the transitions of each chunk (one task each), weighted by
the chunk's ``chunk_valid`` (a task with no data yet weighs 0) and averaged over the C
chunks, as the suite's SAC core weighs them.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import optax

from taco_bench_jax_mtsac.networks import MLP, policy, squashed_sample, twin_q


class TrainState(eqx.Module):
    """Everything an update reads and writes, one pytree (so one checkpoint entry)."""

    actor: MLP
    critics: tuple[MLP, MLP]
    targets: tuple[MLP, MLP]
    log_alpha: jax.Array  # [T] each task's log temperature
    actor_opt: Any  # optax states, one per part
    critic_opt: Any
    alpha_opt: Any
    update_key: jax.Array  # the update's noise
    act_key: jax.Array  # acting's noise


@dataclasses.dataclass(frozen=True)
class Hyper:
    """What the update needs of the config and the task spec (plain Python: constants
    of the compiled function)."""

    num_tasks: int
    discount: float
    tau: float
    log_std_min: float
    log_std_max: float
    target_entropy: float


@dataclasses.dataclass(frozen=True)
class Optimizers:
    actor: optax.GradientTransformation
    critic: optax.GradientTransformation
    alpha: optax.GradientTransformation

    @classmethod
    @functools.cache
    def adam(cls, actor_lr: float, critic_lr: float, alpha_lr: float) -> Optimizers:
        """One Adam per part (optax's defaults are torch's: betas 0.9, 0.999, eps 1e-8),
        made once per learning rates: the compiled update is cached by them."""
        return cls(optax.adam(actor_lr), optax.adam(critic_lr), optax.adam(alpha_lr))


def initial_state(obs_dim: int, action_dim: int, num_tasks: int, hidden: tuple[int, ...],
                  init_temperature: float, optimizers: Optimizers, seed: int) -> TrainState:
    """A fresh agent's state: every network from ``seed``, the targets copies of the
    critics (as mtrl copies them), every temperature ``init_temperature``."""
    actor_key, critic_key, update_key, act_key = jax.random.split(jax.random.PRNGKey(seed), 4)
    actor = MLP(obs_dim + num_tasks, hidden, 2 * action_dim, actor_key)
    critics = tuple(MLP(obs_dim + action_dim + num_tasks, hidden, 1, key)
                    for key in jax.random.split(critic_key, 2))
    log_alpha = jnp.full((num_tasks,), jnp.log(init_temperature), dtype=jnp.float32)
    return with_fresh_optimizers(TrainState(
        actor=actor, critics=critics, targets=critics, log_alpha=log_alpha,
        actor_opt=None, critic_opt=None, alpha_opt=None,
        update_key=update_key, act_key=act_key), optimizers)


def with_fresh_optimizers(state: TrainState, optimizers: Optimizers) -> TrainState:
    """``state`` with each optimiser's state new for its (possibly new) parameters."""
    return dataclasses.replace(
        state, actor_opt=optimizers.actor.init(state.actor),
        critic_opt=optimizers.critic.init(state.critics),
        alpha_opt=optimizers.alpha.init(state.log_alpha))


def _weighted(per_chunk: jax.Array, weights: jax.Array) -> jax.Array:
    return (weights * per_chunk).sum() / weights.shape[0]


# Cached by their (hashable) arguments: every agent of one shape shares one compiled
# function (a transfer's two source runs, its targets), and XLA compiles it once.
@functools.cache
def make_update(hp: Hyper, optimizers: Optimizers
                ) -> Callable[[TrainState, dict[str, jax.Array]],
                              tuple[TrainState, dict[str, jax.Array]]]:
    """The jit-compiled update: (state, batch of task-grouped arrays) -> (state, the
    per-chunk losses averaged over valid chunks, for the metrics)."""

    def update(state: TrainState, batch: dict[str, jax.Array]
               ) -> tuple[TrainState, dict[str, jax.Array]]:
        update_key, next_key, now_key = jax.random.split(state.update_key, 3)
        shape = batch["action"].shape
        weights = batch["chunk_valid"]
        tasks = batch["chunk_task"]
        one_hot = jnp.broadcast_to(jax.nn.one_hot(tasks, hp.num_tasks)[:, None, :],
                                   (*shape[:2], hp.num_tasks))
        alpha = jnp.exp(state.log_alpha)[tasks][:, None]  # [C, 1]

        # 1. the critics
        next_mean, next_log_std = policy(state.actor, batch["next_obs"], one_hot,
                                         hp.log_std_min, hp.log_std_max)
        next_action, next_logp = squashed_sample(
            next_mean, next_log_std, jax.random.normal(next_key, shape))
        target_q = jnp.minimum(*twin_q(state.targets, batch["next_obs"], next_action, one_hot))
        target = jax.lax.stop_gradient(batch["reward"] + hp.discount * (
            1.0 - batch["terminated"]) * (target_q - alpha * next_logp))

        def critic_loss(critics):
            q1, q2 = twin_q(critics, batch["obs"], batch["action"], one_hot)
            per_chunk = ((q1 - target) ** 2 + (q2 - target) ** 2).mean(1)
            return _weighted(per_chunk, weights), (per_chunk, q1.mean(1))

        grads, (critic_chunks, q_chunks) = jax.grad(critic_loss, has_aux=True)(state.critics)
        steps, critic_opt = optimizers.critic.update(grads, state.critic_opt, state.critics)
        critics = optax.apply_updates(state.critics, steps)

        # 2. the actor and the temperatures, on the updated critics
        noise = jax.random.normal(now_key, shape)

        def actor_loss(actor):
            mean, log_std = policy(actor, batch["obs"], one_hot, hp.log_std_min,
                                   hp.log_std_max)
            action, logp = squashed_sample(mean, log_std, noise)
            q_pi = jnp.minimum(*twin_q(jax.lax.stop_gradient(critics), batch["obs"], action,
                                       one_hot))
            per_chunk = (alpha * logp - q_pi).mean(1)
            return _weighted(per_chunk, weights), (per_chunk, logp)

        grads, (actor_chunks, logp) = jax.grad(actor_loss, has_aux=True)(state.actor)
        steps, actor_opt = optimizers.actor.update(grads, state.actor_opt, state.actor)
        actor = optax.apply_updates(state.actor, steps)
        mean_logp = jax.lax.stop_gradient(logp).mean(1)  # [C]

        def alpha_loss(log_alpha):
            per_chunk = -(jnp.exp(log_alpha[tasks]) * (mean_logp + hp.target_entropy))
            return _weighted(per_chunk, weights), per_chunk

        grads, alpha_chunks = jax.grad(alpha_loss, has_aux=True)(state.log_alpha)
        steps, alpha_opt = optimizers.alpha.update(grads, state.alpha_opt, state.log_alpha)
        log_alpha = optax.apply_updates(state.log_alpha, steps)

        # 3. the targets: target + tau (online - target)
        targets = jax.tree_util.tree_map(lambda t, o: t + hp.tau * (o - t), state.targets,
                                         critics)
        norm = jnp.maximum(weights.sum(), 1.0)
        stats = {name: (weights * chunks).sum() / norm for name, chunks in (
            ("critic", critic_chunks), ("q", q_chunks), ("actor", actor_chunks),
            ("alpha", alpha_chunks), ("entropy", -mean_logp))}
        return dataclasses.replace(
            state, actor=actor, critics=critics, targets=targets, log_alpha=log_alpha,
            actor_opt=actor_opt, critic_opt=critic_opt, alpha_opt=alpha_opt,
            update_key=update_key), stats

    return jax.jit(update)


@functools.cache
def make_act(hp: Hyper) -> tuple[Callable[..., jax.Array], Callable[..., tuple[jax.Array,
                                                                                 jax.Array]]]:
    """(deterministic actions, sampled actions and the next key), both jit-compiled:
    ``obs [E, obs_dim]``, ``task_ids [E]`` int32 -> ``[E, action_dim]`` in [-1, 1]."""

    def mean_action(actor: MLP, obs: jax.Array, task_ids: jax.Array) -> jax.Array:
        mean, _ = policy(actor, obs, jax.nn.one_hot(task_ids, hp.num_tasks),
                         hp.log_std_min, hp.log_std_max)
        return jnp.tanh(mean)

    def sampled_action(actor: MLP, key: jax.Array, obs: jax.Array, task_ids: jax.Array
                       ) -> tuple[jax.Array, jax.Array]:
        key, draw = jax.random.split(key)
        mean, log_std = policy(actor, obs, jax.nn.one_hot(task_ids, hp.num_tasks),
                               hp.log_std_min, hp.log_std_max)
        return jnp.tanh(mean + jnp.exp(log_std) * jax.random.normal(draw, mean.shape)), key

    return jax.jit(mean_action), jax.jit(sampled_action)

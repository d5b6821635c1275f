"""The 'finetune' transfer: a source agent of T tasks grown into a target agent of T + 1.

The suite's transfer agent knows the source's tasks and then the new one, in that
order (``TaskSpec.with_task``), so only the one-hot input grows: each network's first
layer gets one more input column. The source tasks' columns, every other weight and
the source tasks' temperatures are the trained agent's; the new task's column is the
mean of the source tasks' columns, so the new task starts as the source policy's
average task rather than as an untrained input, and its temperature starts at the
card's init_temperature.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax.numpy as jnp

from taco_bench.methods.base import TaskSpec
from taco_bench_jax_mtsac.networks import MLP
from taco_bench_jax_mtsac.update import TrainState


def _grown(trained: MLP, one_hot_from: int) -> MLP:
    """``trained`` with one more one-hot input (its columns start at ``one_hot_from``)."""
    weight = trained.layers[0].weight
    new_column = weight[:, one_hot_from:].mean(axis=1, keepdims=True)
    # eqx.tree_at, not dataclasses.replace: a Dense is built from sizes, not from weights
    return eqx.tree_at(lambda mlp: mlp.layers[0].weight, trained,
                       jnp.concatenate([weight, new_column], axis=1))


def grown_state(fresh: TrainState, trained: TrainState, source: TaskSpec,
                target: TaskSpec) -> TrainState:
    """``fresh`` (the target agent as built) with the trained networks and temperatures
    of ``trained``; its optimiser states are for the caller to renew."""
    if target.task_names[:-1] != source.task_names:
        raise ValueError(f"a transfer target's tasks are the source's and one more; got "
                         f"{target.task_names} from {source.task_names}")
    actor = _grown(trained.actor, target.obs_dim)
    critics = tuple(_grown(c, target.obs_dim + target.action_dim) for c in trained.critics)
    targets = tuple(_grown(c, target.obs_dim + target.action_dim) for c in trained.targets)
    log_alpha = fresh.log_alpha.at[:-1].set(trained.log_alpha)
    return dataclasses.replace(fresh, actor=actor, critics=critics, targets=targets,
                               log_alpha=log_alpha)

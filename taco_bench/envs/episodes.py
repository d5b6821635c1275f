"""Steering the episodes of a vector env of TaskSetEnvs: the one declared interface.

The evaluator forces each sub-env onto a given (task, goal), a checkpoint records
and restores every sub-env's episode and RNG, TaCo-online changes P, and the
sharded env settles the next episodes before it places them on its workers.
Gymnasium's vector API reaches a sub-env only by member name (``get_attr``,
``set_attr``, ``call``), across processes for async envs; this module is the only
place that names those members, so callers work with typed functions instead, and
``tests/test_envs.py`` checks that :class:`~taco_bench.envs.task_set_env.TaskSetEnv`
has every member named here.
"""

from __future__ import annotations

from collections.abc import Sequence

import gymnasium as gym
import numpy as np

from taco_bench.store.checkpoint import State

Episode = tuple[int, int]  # (slot of the task in the env's task list, goal index)

# The TaskSetEnv members behind the functions below.
FORCED_EPISODE = "forced_episode"  # attribute: the (slot, goal) its next reset starts
CURRENT_EPISODE = "current_episode"  # property: the (slot, goal) in progress
NEXT_EPISODE = "next_episode"  # method: settle (and return) the next reset's episode
SET_TASK_PROBS = "set_task_probs"  # method: change P from the next reset on
BUILD_TASK_ENVS = "build_task_envs"  # method: build every task's MuJoCo model now
RNG = "np_random"  # gymnasium's per-env generator: draws tasks and goals
MEMBERS = (FORCED_EPISODE, CURRENT_EPISODE, NEXT_EPISODE, SET_TASK_PROBS, BUILD_TASK_ENVS,
           RNG)


def force_episodes(envs: gym.vector.VectorEnv, upcoming: Sequence[Episode]) -> None:
    """Make sub-env i's next reset start ``upcoming[i]``; forcing draws nothing from
    its RNG, so the training stream is left as it was."""
    envs.set_attr(FORCED_EPISODE, [tuple(episode) for episode in upcoming])


def current_episodes(envs: gym.vector.VectorEnv) -> list[Episode]:
    return [tuple(episode) for episode in envs.get_attr(CURRENT_EPISODE)]


def settle_next_episodes(envs: gym.vector.VectorEnv) -> list[Episode]:
    """Draw now, from each sub-env's RNG, the episode its next reset would start."""
    return [tuple(episode) for episode in envs.call(NEXT_EPISODE)]


def set_task_probs(envs: gym.vector.VectorEnv, probs: Sequence[float]) -> None:
    envs.call(SET_TASK_PROBS, [float(p) for p in probs])


def build_task_envs(envs: gym.vector.VectorEnv) -> None:
    envs.call(BUILD_TASK_ENVS)


def rng_states(envs: gym.vector.VectorEnv) -> list[State]:
    """Each sub-env's RNG state (plain Python: it goes into checkpoints)."""
    return [generator.bit_generator.state for generator in envs.get_attr(RNG)]


def set_rng_states(envs: gym.vector.VectorEnv, states: Sequence[State]) -> None:
    generators = []
    for state in states:
        generator = np.random.Generator(np.random.PCG64())
        generator.bit_generator.state = state
        generators.append(generator)
    envs.set_attr(RNG, generators)

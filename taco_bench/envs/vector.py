"""Building the vector envs a run collects and evaluates with, from registered ids."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Literal

import gymnasium as gym

from taco_bench.envs.goals import task_goals
from taco_bench.envs.placement import step_cost
from taco_bench.envs.sharded import ShardedVectorEnv

VectorMode = Literal["sync", "async"]


def env_tasks(env_id: str) -> tuple[str, ...]:
    """The Meta-World tasks behind a registered TaCoBench id."""
    kwargs = gym.spec(env_id).kwargs
    return tuple(kwargs["tasks"]) if "tasks" in kwargs else (kwargs["task"],)


def make_vector_env(
    env_id: str,
    num_envs: int,
    *,
    mode: VectorMode,
    episode_length: int,
    goal_seed: int,
    task_probs: Sequence[float] | None = None,
    autoreset: gym.vector.AutoresetMode = gym.vector.AutoresetMode.SAME_STEP,
    workers: int | None = None,
    pin: bool | None = None,
    cores: Sequence[int] | None = None,
    balance: bool = True,
    **env_kwargs: Any,
) -> gym.vector.VectorEnv:
    """``num_envs`` copies of ``env_id``; each draws its task from P at every reset.

    ``async`` runs them in one worker process per core (:class:`ShardedVectorEnv`),
    dealing the episodes that start together out to the workers by cost unless
    ``balance`` is False (the numbers are the same either way); ``sync`` runs them
    in this process.
    """
    tasks = env_tasks(env_id)
    for task in tasks:  # fill the goal cache once here, not in every worker
        task_goals(task, goal_seed)
    if task_probs is not None:
        env_kwargs["task_probs"] = [float(p) for p in task_probs]
    # The passive checker re-validates spaces on the first step only; runs skip it
    # (check_env covers every id in the tests) to keep the wrapper stack thin.
    env_kwargs.update(goal_seed=goal_seed, max_episode_steps=episode_length,
                      disable_env_checker=True)
    if mode == "async":
        costs = [step_cost(task) for task in tasks] if balance and len(tasks) > 1 else None
        return ShardedVectorEnv(env_id, num_envs, workers=workers, pin=pin, cores=cores,
                                autoreset_mode=autoreset, slot_costs=costs, **env_kwargs)
    return gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="sync",
                        vector_kwargs={"autoreset_mode": autoreset}, **env_kwargs)

"""Evaluation: each task on distinct goals, deterministic actions, success = any step's.

Meta-World's own ``evaluation`` helper lets each sub-env draw goals with
replacement; here every task's episodes run on distinct goals, chosen once per run
(so successive evaluations of a run are comparable), and forced into the sub-envs
(:func:`~taco_bench.envs.episodes.force_episodes`) without touching the training
envs' streams.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from taco_bench.envs.episodes import force_episodes
from taco_bench.envs.goals import NUM_GOALS
from taco_bench.logs.lines import Evaluation

# (observations [E, obs_dim], task indices [E]) -> actions [E, action_dim]
Policy = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclass(frozen=True)
class EvalResult:
    """Outcome of one evaluation; arrays are [num_tasks, episodes_per_task]."""

    tasks: tuple[str, ...]
    success: np.ndarray  # bool: the episode succeeded at some step
    returns: np.ndarray  # float: undiscounted episode return
    goals: np.ndarray  # int: the goal index each episode ran on

    @property
    def success_rate(self) -> np.ndarray:
        """[num_tasks] fraction of successful episodes per task."""
        return self.success.mean(axis=1)

    @property
    def mean_success(self) -> float:
        """Success averaged over tasks (the paper's MTRL number)."""
        return float(self.success_rate.mean())

    def per_task(self) -> dict[str, float]:
        return {task: float(rate) for task, rate in zip(self.tasks, self.success_rate)}

    def at(self, env_steps: int, updates: int) -> Evaluation:
        """This outcome as the evaluation point of a stage at ``env_steps``."""
        returns = dict(zip(self.tasks, self.returns.mean(axis=1).tolist()))
        return Evaluation(env_steps=env_steps, updates=updates, success=self.per_task(),
                          mean_success=self.mean_success, returns=returns)


def goal_orders(num_tasks: int, seed: int) -> np.ndarray:
    """[num_tasks, NUM_GOALS]: each task's goals in the order ``seed`` draws them. A run
    evaluates on the first goals of each order; the rest are goals it never saw."""
    rng = np.random.default_rng(seed)
    return np.stack([rng.permutation(NUM_GOALS) for _ in range(num_tasks)])


def evaluation_goals(num_tasks: int, episodes_per_task: int, seed: int) -> np.ndarray:
    """[num_tasks, episodes_per_task] distinct goal indices per task, fixed by ``seed``."""
    if not 0 < episodes_per_task <= NUM_GOALS:
        raise ValueError(
            f"episodes_per_task must be in [1, {NUM_GOALS}] (each on a distinct goal), "
            f"got {episodes_per_task}"
        )
    return goal_orders(num_tasks, seed)[:, :episodes_per_task]


def unseen_goals(num_tasks: int, episodes_per_task: int, count: int, seed: int) -> np.ndarray:
    """[num_tasks, up to ``count``]: the goals that follow, in each task's order, the
    ``episodes_per_task`` a run with ``seed`` evaluates on (none of them evaluated)."""
    return goal_orders(num_tasks, seed)[:, episodes_per_task:episodes_per_task + count]


# Called after each reset and step of a wave with the sub-envs whose episode is live
# (a bool mask [num_envs]): what a recorder needs to take their frames.
StepHook = Callable[[np.ndarray], None]


def evaluate(
    policy: Policy,
    envs: gym.vector.VectorEnv,
    tasks: tuple[str, ...],
    goals: np.ndarray,
    before_wave: Callable[[], None] | None = None,
) -> EvalResult:
    """Run ``goals[t, i]`` of task ``tasks[t]`` once each with ``policy``.

    ``envs`` must be TaskSetEnvs over ``tasks`` (in that order), built with
    autoreset disabled: each wave of ``num_envs`` episodes is reset explicitly.
    ``before_wave`` is called before each wave (it may raise to stop the evaluation).
    """
    num_tasks, per_task = goals.shape
    if num_tasks != len(tasks):
        raise ValueError(f"goals has {num_tasks} rows for {len(tasks)} tasks")
    jobs = evaluation_jobs(goals)
    success = np.zeros(len(jobs), dtype=bool)
    returns = np.zeros(len(jobs))
    for start in range(0, len(jobs), envs.num_envs):
        if before_wave is not None:
            before_wave()
        wave = jobs[start : start + envs.num_envs]
        success[start : start + len(wave)], returns[start : start + len(wave)] = run_wave(
            policy, envs, wave)
    return EvalResult(
        tasks=tuple(tasks),
        success=success.reshape(num_tasks, per_task),
        returns=returns.reshape(num_tasks, per_task),
        goals=goals.copy(),
    )


def evaluation_jobs(goals: np.ndarray) -> list[tuple[int, int]]:
    """The (task slot, goal) of every evaluation episode, in the order the waves run
    them: task by task, ``goals[t, 0]`` first."""
    return [(slot, int(goal)) for slot in range(goals.shape[0]) for goal in goals[slot]]


def run_wave(policy: Policy, envs: gym.vector.VectorEnv, wave: list[tuple[int, int]],
             on_step: StepHook | None = None) -> tuple[np.ndarray, np.ndarray]:
    """One wave of at most ``num_envs`` episodes, one per sub-env: (success, return)
    of each. Idle sub-envs of a short wave replay its last job; their results are
    dropped. A wave's batches depend on its jobs alone, so a wave run again in other
    envs of the same width gives the policy the same inputs."""
    width = envs.num_envs
    force_episodes(envs, wave + [wave[-1]] * (width - len(wave)))
    obs, info = envs.reset()
    wave_success = np.zeros(width, dtype=bool)
    wave_return = np.zeros(width)
    done = np.zeros(width, dtype=bool)
    if on_step is not None:
        on_step(~done)
    while not done.all():
        actions = policy(obs, np.asarray(info["task_index"]))
        obs, reward, terminated, truncated, info = envs.step(actions)
        live = ~done
        wave_success |= live & (np.asarray(info["success"]) > 0)
        wave_return += np.where(live, reward, 0.0)
        if on_step is not None:
            on_step(live)
        done |= terminated | truncated
    return wave_success[: len(wave)], wave_return[: len(wave)]

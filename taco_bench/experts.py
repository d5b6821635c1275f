"""Meta-World's scripted experts as a policy of our evaluator: a ceiling for a task set.

Every Meta-World v3 task has a hand-written expert (``metaworld.policies``) that reads
the 39-dim observation. Run through our ids and our evaluator, the experts show that
the envs, goals and success flags are wired right: a wiring fault (a wrong goal, a
one-hot id left in the observation, a success flag read from the wrong step) makes
an expert fail where it succeeds on Meta-World's own env.

``python -m taco_bench.experts --task-set mt50 --goals 10`` prints the success of
each task's expert (the table in docs/EVIDENCE.md).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence

import gymnasium as gym
import numpy as np

from taco_bench.cards.tasksets import METAWORLD_SUFFIX, load_task_set
from taco_bench.envs.registration import task_set_id
from taco_bench.envs.task_set_env import OBS_DIM  # the experts read nothing past it
from taco_bench.envs.vector import make_vector_env
from taco_bench.loop.evaluation import EvalResult, Policy, evaluate, evaluation_goals


def expert_policy(tasks: Sequence[str]) -> Policy:
    """The evaluator's policy that hands each sub-env's observation to its task's expert."""
    from metaworld.policies import ENV_POLICY_MAP

    missing = [task for task in tasks if task + METAWORLD_SUFFIX not in ENV_POLICY_MAP]
    if missing:
        raise ValueError(f"Meta-World has no scripted expert for: {', '.join(missing)}")
    experts = [ENV_POLICY_MAP[task + METAWORLD_SUFFIX]() for task in tasks]

    def act(obs: np.ndarray, task_ids: np.ndarray) -> np.ndarray:
        return np.stack([experts[t].get_action(o[:OBS_DIM])
                         for o, t in zip(obs, task_ids)]).astype(np.float32)

    return act


def evaluate_experts(task_set: str, goals_per_task: int, episode_length: int = 500,
                     num_envs: int = 10, seed: int = 0, mode: str = "sync") -> EvalResult:
    """Every task's expert on ``goals_per_task`` distinct goals of the task set's id."""
    card = load_task_set(task_set)
    envs = make_vector_env(task_set_id(card), num_envs, mode=mode, episode_length=episode_length,
                           goal_seed=seed, autoreset=gym.vector.AutoresetMode.DISABLED)
    try:
        goals = evaluation_goals(len(card.tasks), goals_per_task, seed=seed)
        return evaluate(expert_policy(card.tasks), envs, card.tasks, goals)
    finally:
        envs.close()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m taco_bench.experts", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    from taco_bench.cli import add_version_flag

    add_version_flag(parser)
    parser.add_argument("--task-set", default="mt50")
    parser.add_argument("--goals", type=int, default=10, help="distinct goals per task (<= 50)")
    parser.add_argument("--episode-length", type=int, default=500)
    parser.add_argument("--num-envs", type=int, default=10)
    parser.add_argument("--mode", default="async", choices=["async", "sync"])
    args = parser.parse_args(argv)
    started = time.perf_counter()
    result = evaluate_experts(args.task_set, args.goals, args.episode_length, args.num_envs,
                              mode=args.mode)
    print(f"scripted experts on {args.task_set}: {args.goals} goals per task, "
          f"{args.episode_length}-step episodes, goal seed 0")
    print("| task | success |\n|---|---|")
    for task, rate in result.per_task().items():
        print(f"| {task} | {rate:.2f} |")
    print(f"mean over {len(result.tasks)} tasks: {result.mean_success:.3f} "
          f"({time.perf_counter() - started:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

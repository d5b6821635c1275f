"""The evaluator end to end: Meta-World's scripted experts through our ids and evaluator."""

from __future__ import annotations

import gymnasium as gym
import metaworld.policies as experts
import numpy as np
import pytest

from taco_bench.cards.tasksets import load_task_set
from taco_bench.envs.vector import make_vector_env
from taco_bench.experts import evaluate_experts
from taco_bench.loop.evaluation import evaluate, evaluation_goals, unseen_goals

EXPERTS = {
    "reach": experts.SawyerReachV3Policy,
    "drawer-close": experts.SawyerDrawerCloseV3Policy,
    "window-close": experts.SawyerWindowCloseV3Policy,
}


def test_evaluation_goals_are_distinct_per_task_and_seeded():
    goals = evaluation_goals(10, 5, seed=3)
    assert goals.shape == (10, 5)
    assert all(len(set(row)) == 5 for row in goals)
    np.testing.assert_array_equal(goals, evaluation_goals(10, 5, seed=3))
    assert sorted(evaluation_goals(1, 50, seed=0)[0]) == list(range(50))
    with pytest.raises(ValueError, match="distinct goal"):
        evaluation_goals(1, 51, seed=0)
    # the goals of the seed's order (fixed since the first records: the first 5 of
    # task 0 under seed 0 are these, or every record's evaluation would change)
    assert evaluation_goals(1, 5, seed=0)[0].tolist() == [
        int(goal) for goal in np.random.default_rng(0).permutation(50)[:5]]


def test_unseen_goals_follow_the_evaluation_goals_and_never_repeat_them():
    """--verify's recheck of a GPU run's snapshot: goals the run never evaluated on,
    as many as asked where the task has that many left."""
    shown, unseen = evaluation_goals(10, 5, seed=3), unseen_goals(10, 5, 20, seed=3)
    assert unseen.shape == (10, 20)
    assert all(not set(a) & set(b) for a, b in zip(shown, unseen))
    np.testing.assert_array_equal(np.concatenate([shown, unseen], axis=1),
                                  evaluation_goals(10, 25, seed=3))
    assert unseen_goals(1, 10, 40, seed=0).shape == (1, 40)  # a target's 10: 40 left
    assert unseen_goals(1, 30, 120, seed=0).shape == (1, 20)  # as many as are left
    assert unseen_goals(1, 50, 200, seed=0).shape == (1, 0)


@pytest.mark.slow
def test_scripted_experts_succeed_and_random_does_not():
    tasks = tuple(sorted(EXPERTS))
    envs = make_vector_env("TaCoBench/MT10-v0", 5, mode="sync", episode_length=150,
                           goal_seed=0, autoreset=gym.vector.AutoresetMode.DISABLED,
                           tasks=list(tasks))
    goals = evaluation_goals(len(tasks), 10, seed=0)
    policies = [EXPERTS[task]() for task in tasks]

    def expert_policy(obs, task_ids):
        return np.stack([policies[t].get_action(o) for o, t in zip(obs, task_ids)]).astype(
            np.float32)

    rng = np.random.default_rng(0)

    def random_policy(obs, task_ids):
        return rng.uniform(-1, 1, size=(len(obs), 4)).astype(np.float32)

    expert = evaluate(expert_policy, envs, tasks, goals)
    assert expert.success.shape == (3, 10)
    assert all(rate >= 0.8 for rate in expert.success_rate), expert.per_task()
    floor = evaluate(random_policy, envs, tasks, goals)
    # Random flailing sometimes shuts the drawer (drawer-close is the easiest MT10
    # task), so the floor is near 0 on average, not on every task.
    assert floor.mean_success <= 0.2 and floor.success_rate.max() <= 0.5, floor.per_task()
    envs.close()


def test_evaluation_runs_each_requested_goal_once():
    envs = make_vector_env("TaCoBench/ReachDoorDrawer-v0", 4, mode="sync", episode_length=5,
                           goal_seed=0, autoreset=gym.vector.AutoresetMode.DISABLED)
    goals = evaluation_goals(3, 3, seed=1)  # 9 episodes on 4 envs: the last wave is partial
    seen = []
    original = envs.reset

    def spy_reset(**kwargs):
        obs, info = original(**kwargs)
        seen.extend(zip(info["task_name"], info["goal_index"]))
        return obs, info

    envs.reset = spy_reset
    result = evaluate(lambda o, t: np.zeros((len(o), 4), np.float32), envs,
                      ("reach", "door-open", "drawer-open"), goals)
    expected = {(task, int(g)) for task, row in zip(result.tasks, goals) for g in row}
    assert expected <= set(seen) and len(seen) == 12
    assert result.success.shape == (3, 3)


@pytest.mark.slow
def test_scripted_experts_solve_mt50_through_our_ids():
    """All 50 tasks, each expert on one goal of 500 steps (``python -m taco_bench.experts``
    gives the table on 10 goals): a mean under 0.85 means our wiring is off somewhere."""
    result = evaluate_experts("mt50", goals_per_task=1, episode_length=500)
    assert result.tasks == load_task_set("mt50").tasks and result.success.shape == (50, 1)
    assert result.mean_success >= 0.85, result.per_task()

"""Meta-World 3.1.1's own evaluation (``metaworld.evaluation``) and ours score the same
policy alike under the ``mtrl-mt10-mwplus`` card (issue 18).

The comparison itself lives in ``scripts/crosscheck_metaworld_eval.py`` (it prints the
full MT10 x 50 goals x 500 steps table of docs/EVIDENCE.md); here it runs on all ten
tasks but the first 2 of each task's 50 card goals (two, so that the walk over
distinct goals shows; the random policy, whose every episode runs its 500 steps, on the
first goal alone), to stay within CI's time.
"""

from __future__ import annotations

import importlib.util
import pickle
import sys
from pathlib import Path

import metaworld
import numpy as np
import pytest

from taco_bench.envs.goals import task_goals

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "crosscheck_metaworld_eval.py"
GOALS_PER_TASK = 2
# These tasks' rewards are np.float32 at some steps, and from the first such step
# gymnasium's episode statistics sum in float32 (NumPy 2 promotion) while ours sum
# Python floats: their returns agree to float32 rounding, not bit for bit.
FLOAT32_REWARD_TASKS = {"drawer-close", "peg-insert-side"}


@pytest.fixture(scope="module")
def crosscheck():
    spec = importlib.util.spec_from_file_location("crosscheck_metaworld_eval", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their class's module up there
    spec.loader.exec_module(module)
    yield module
    sys.modules.pop(spec.name, None)


@pytest.fixture(scope="module")
def setting(crosscheck):
    return crosscheck.card_setting("mtrl-mt10-mwplus", seed=0, goals_per_task=GOALS_PER_TASK)


GOALS = {"expert": GOALS_PER_TASK, "random": 1}  # per policy: see the module's docstring


def test_the_subset_is_the_start_of_the_cards_evaluation(crosscheck, setting):
    full = crosscheck.card_setting("mtrl-mt10-mwplus", seed=0)
    assert full.episode_length == 500 and len(full.tasks) == 10
    # the card runs every goal once: each task's row is a permutation of all 50
    assert all(sorted(row) == list(range(50)) for row in full.goals)
    np.testing.assert_array_equal(setting.goals, full.goals[:, :GOALS_PER_TASK])
    assert setting.tasks == full.tasks and setting.goal_seed == full.goal_seed


@pytest.mark.slow
# Meta-World's experts warn of gains above 1 at every call; the envs clip the actions.
@pytest.mark.filterwarnings("ignore:Constant\\(s\\) may be too high")
@pytest.mark.parametrize("policy_name", ["expert", "random"])
def test_metaworld_and_our_evaluation_agree(crosscheck, setting, policy_name):
    goals = GOALS[policy_name]
    if goals != GOALS_PER_TASK:
        setting = crosscheck.card_setting("mtrl-mt10-mwplus", seed=0, goals_per_task=goals)
    tasks, length = setting.tasks, setting.episode_length
    policy = (crosscheck.ExpertPolicy(tasks) if policy_name == "expert"
              else crosscheck.RandomPolicy(len(tasks), length))
    ours = crosscheck.run_ours(policy, setting)
    theirs = crosscheck.run_metaworld(policy, setting)

    # the same goals ran on both sides (their first observations), and scored alike
    assert ours.starts == theirs.starts
    assert all(len(ours.starts[t]) == goals for t in tasks)
    assert ours.success_rate == theirs.success_rate
    # Failed episodes run all 500 steps on both sides: the same trajectories give the
    # same returns, bit for bit except where Meta-World's sum drops to float32.
    assert set(crosscheck.unequal_failed_returns(ours, theirs, tasks)) <= FLOAT32_REWARD_TASKS
    assert all(crosscheck.failed_returns_match(ours, theirs, t, rtol=1e-5) for t in tasks)

    lengths = np.concatenate([theirs.lengths[t] for t in tasks])
    assert len(lengths) == len(tasks) * goals
    if policy_name == "expert":
        assert np.mean(list(ours.success_rate.values())) >= 0.8, ours.success_rate
        # Where the two differ: Meta-World's evaluation ends an episode at its first
        # success (so its returns stop there); ours runs on to the time limit. Success
        # counts agree because ours counts any step's success.
        assert lengths.mean() < length / 2
    else:
        assert np.mean(list(ours.success_rate.values())) <= 0.2, ours.success_rate


@pytest.mark.slow
def test_metaworlds_mt10_benchmark_has_other_goals_than_ours():
    """Why the cross-check builds its Meta-World envs from MT1(task, seed) rather than
    ``gym.make_vec("Meta-World/MT10", seed=...)``: MT10 draws every task's goals from one
    seeded stream in turn, so only its first task (reach) gets the goals that
    MT1(task, seed), and so our goal_seed, gives."""
    mt10 = metaworld.MT10(seed=0)
    same = {}
    for name in mt10.train_classes:
        theirs = np.stack([pickle.loads(t.data)["rand_vec"] for t in mt10.train_tasks
                           if t.env_name == name])
        task = name.removesuffix("-v3")
        same[task] = np.array_equal(theirs, task_goals(task, 0).rand_vecs)
    assert same == {task: task == "reach" for task in same}

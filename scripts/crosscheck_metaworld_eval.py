"""Meta-World 3.1.1's own evaluation beside ours on the same policies, tasks and goals.

Issue 18 asks whether the ``mtrl-mt10-mwplus`` card scores a policy as Meta-World's
own ``metaworld.evaluation.evaluation`` would. Both evaluators run here on the card's
settings (its task set, 500-step episodes, every one of a task's 50 goals once) with
two policies that give both sides bit-identical actions:

* Meta-World's scripted experts (``metaworld.policies``): deterministic functions of
  the observation;
* a fixed random policy: the action of task t at episode step s is row (t, s) of one
  table of uniform actions drawn from a fixed seed, so it depends on neither the
  evaluator nor the order in which goals run.

Meta-World's side is its own env stack (``metaworld.make_mt_envs``: TimeLimit,
AutoTerminateOnSuccessWrapper, RecordEpisodeStatistics, the task-select wrapper) and
its own counting. Two things are set so that it runs the card's goals: each sub-env is
the single-task benchmark ``MT1(task, seed)``, whose 50 goals are ours by construction
(``taco_bench.envs.goals``; checked below), and its task list holds exactly the goals
our evaluator runs, walked by Meta-World's ``pseudorandom`` task select (each goal once,
in a shuffled order). A third column runs Meta-World's default instead
(``gym.make_vec("Meta-World/MT10", seed=...)``: its own goals, drawn with replacement)
to show what that default changes.

    python scripts/crosscheck_metaworld_eval.py [--protocol mtrl-mt10-mwplus] [--seed 0]
        [--tasks reach,push] [--goals N] [--no-default]

``tests/test_metaworld_crosscheck.py`` imports this file and runs a subset.
"""

from __future__ import annotations

import argparse
import functools
import pickle
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import gymnasium as gym
import metaworld
import numpy as np
from metaworld.env_dict import MT10_V3
from metaworld.evaluation import evaluation

from taco_bench.cards.protocols import load_protocol
from taco_bench.cards.seeding import derive_seeds
from taco_bench.cards.tasksets import METAWORLD_SUFFIX, load_task_set
from taco_bench.envs.goals import task_goals
from taco_bench.envs.vector import make_vector_env
from taco_bench.experts import expert_policy
from taco_bench.loop.evaluation import evaluate, evaluation_goals

RANDOM_POLICY_SEED = 1234


@dataclass(frozen=True)
class Setting:
    """What both evaluators run: goals[t] are the goal indices of tasks[t]."""

    tasks: tuple[str, ...]
    episode_length: int
    goal_seed: int
    goals: np.ndarray  # [num_tasks, episodes_per_task] int
    num_envs: int


def card_setting(protocol: str = "mtrl-mt10-mwplus", seed: int = 0,
                 tasks: Sequence[str] | None = None,
                 goals_per_task: int | None = None) -> Setting:
    """The full budget's evaluation of run seed ``seed`` as the runner makes it (same
    goal seed and goal indices); ``tasks`` / ``goals_per_task`` cut it down for tests."""
    card = load_protocol(protocol)
    stage = card.full.train
    seeds = derive_seeds(seed, stage.num_envs)
    all_tasks = load_task_set(card.task_set).tasks
    chosen = tuple(tasks) if tasks else all_tasks
    per_task = goals_per_task or stage.eval_episodes_per_task
    goals = evaluation_goals(len(all_tasks), per_task, seeds.eval_goals)
    goals = goals[[all_tasks.index(task) for task in chosen]]
    return Setting(chosen, stage.episode_length, seeds.goal_seed, goals, stage.num_envs)


# -- policies: (slot of each row's task, step within its episode, obs) -> actions --------
class ExpertPolicy:
    """taco_bench.experts' policy (float32 actions: the same array reaches MuJoCo
    whoever steps it), called as this script's policies are."""

    def __init__(self, tasks: Sequence[str]):
        self.act = expert_policy(tasks)

    def __call__(self, slots: np.ndarray, steps: np.ndarray, obs: np.ndarray) -> np.ndarray:
        return self.act(obs, slots)


class RandomPolicy:
    def __init__(self, num_tasks: int, episode_length: int, seed: int = RANDOM_POLICY_SEED):
        rng = np.random.default_rng(seed)
        self.table = rng.uniform(-1, 1, size=(num_tasks, episode_length, 4)).astype(np.float32)

    def __call__(self, slots: np.ndarray, steps: np.ndarray, obs: np.ndarray) -> np.ndarray:
        return self.table[slots, steps]


# -- our evaluator -------------------------------------------------------------------------
@dataclass
class OursOutcome:
    success_rate: dict[str, float]
    returns: dict[str, list[float]]  # per episode, in goal order
    success: dict[str, list[bool]]
    starts: dict[str, set[bytes]]  # each episode's first observation: which goals ran


def run_ours(policy, setting: Setting) -> OursOutcome:
    tasks, length = setting.tasks, setting.episode_length
    envs = make_vector_env("TaCoBench/MT10-v0", setting.num_envs, mode="sync",
                           episode_length=length, goal_seed=setting.goal_seed,
                           autoreset=gym.vector.AutoresetMode.DISABLED, tasks=list(tasks))
    starts = {task: set() for task in tasks}
    calls = 0

    def step_policy(obs, task_ids):
        # TaskSetEnv never terminates and evaluate() steps each wave of episodes in
        # lockstep from its reset to the time limit, so the episode step of every row
        # is the call count modulo the episode length.
        nonlocal calls
        step = calls % length
        calls += 1
        if step == 0:
            for o, t in zip(obs, task_ids):
                starts[tasks[t]].add(o.tobytes())
        return policy(np.asarray(task_ids), np.full(len(obs), step), obs)

    try:
        result = evaluate(step_policy, envs, tasks, setting.goals)
    finally:
        envs.close()
    if calls % length:
        raise AssertionError(f"{calls} policy calls is not a whole number of {length}-step "
                             "waves: the step counter above would be wrong")
    return OursOutcome(result.per_task(),
                       {t: result.returns[i].tolist() for i, t in enumerate(tasks)},
                       {t: result.success[i].tolist() for i, t in enumerate(tasks)},
                       starts)


# -- Meta-World's evaluator ----------------------------------------------------------------
@dataclass
class MetaWorldAgent:
    """``metaworld.evaluation.Agent``: it learns each sub-env's episode step from the
    ``reset(env_mask)`` calls the evaluation makes when episodes end."""

    policy: object
    num_envs: int
    slots: np.ndarray = field(init=False)
    steps: np.ndarray = field(init=False)
    lengths: list[list[int]] = field(init=False)  # each sub-env's finished episodes
    starts: list[list[bytes]] = field(init=False)

    def __post_init__(self):
        self.slots = np.arange(self.num_envs)
        self.steps = np.zeros(self.num_envs, dtype=np.int64)
        self.lengths = [[] for _ in range(self.num_envs)]
        self.starts = [[] for _ in range(self.num_envs)]

    def reset(self, env_mask: np.ndarray) -> None:
        for i in np.flatnonzero(env_mask):
            if self.steps[i]:
                self.lengths[i].append(int(self.steps[i]))
        self.steps[env_mask] = 0

    def eval_action(self, observations: np.ndarray) -> np.ndarray:
        for i in np.flatnonzero(self.steps == 0):
            self.starts[i].append(observations[i].tobytes())
        actions = self.policy(self.slots, self.steps, observations)
        self.steps += 1
        return actions


@dataclass
class MetaWorldOutcome:
    success_rate: dict[str, float]
    returns: dict[str, list[float]]  # per episode, in the order they ran
    lengths: dict[str, list[int]]  # the first episodes_per_task episodes' lengths
    starts: dict[str, set[bytes]]  # first observations of those episodes
    distinct_starts: dict[str, int]


def metaworld_envs_on(setting: Setting) -> gym.vector.SyncVectorEnv:
    """Meta-World's env stack, one sub-env per task, on the setting's goals."""
    envs = gym.vector.SyncVectorEnv([
        functools.partial(metaworld.make_mt_envs, task + METAWORLD_SUFFIX,
                          seed=setting.goal_seed, max_episode_steps=setting.episode_length,
                          task_select="pseudorandom")
        for task in setting.tasks
    ], autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)  # what evaluation() reads
    own = envs.get_attr("tasks")  # MT1(task, seed).train_tasks: Meta-World's Task objects
    for task, tasks in zip(setting.tasks, own):
        theirs = np.stack([pickle.loads(t.data)["rand_vec"] for t in tasks])
        if not np.array_equal(theirs, task_goals(task, setting.goal_seed).rand_vecs):
            raise AssertionError(f"MT1('{task}-v3', seed={setting.goal_seed}) has other "
                                 "goals than ours: the goal indices would not match")
    envs.set_attr("tasks", [[tasks[g] for g in row] for tasks, row in zip(own, setting.goals)])
    # pseudorandom select walks its list once (shuffled) before repeating; it samples only
    # when told to, so without this every episode would keep the first task set.
    envs.call("toggle_sample_tasks_on_reset", True)
    return envs


def metaworld_default_envs(setting: Setting) -> gym.vector.VectorEnv:
    """What a Meta-World+ user builds: MT10 seeded with the run's seed, goals drawn with
    replacement at each reset."""
    mt10 = tuple(name[: -len(METAWORLD_SUFFIX)] for name in MT10_V3)
    if setting.tasks != mt10:
        raise ValueError(f"Meta-World's MT10 env holds {mt10} in that order, not {setting.tasks}")
    return gym.make_vec("Meta-World/MT10", seed=setting.goal_seed, vector_strategy="sync",
                        max_episode_steps=setting.episode_length)


def run_metaworld(policy, setting: Setting, envs: gym.vector.VectorEnv | None = None
                  ) -> MetaWorldOutcome:
    envs = envs if envs is not None else metaworld_envs_on(setting)
    names = [name[: -len(METAWORLD_SUFFIX)] for name in metaworld.evaluation._get_task_names(envs)]
    if tuple(names) != setting.tasks:
        raise AssertionError(f"sub-envs hold {names}, expected {setting.tasks}")
    per_task = setting.goals.shape[1]
    agent = MetaWorldAgent(policy, envs.num_envs)
    try:
        _, _, rates, returns = evaluation(agent, envs, num_episodes=per_task)
    finally:
        envs.close()
    return MetaWorldOutcome(
        {task: float(rates[task + METAWORLD_SUFFIX]) for task in setting.tasks},
        {task: list(returns[task + METAWORLD_SUFFIX]) for task in setting.tasks},
        {task: agent.lengths[i][:per_task] for i, task in enumerate(setting.tasks)},
        {task: set(agent.starts[i][:per_task]) for i, task in enumerate(setting.tasks)},
        {task: len(set(agent.starts[i][:per_task])) for i, task in enumerate(setting.tasks)},
    )


# -- the table -----------------------------------------------------------------------------
def crosscheck(setting: Setting, with_default: bool = True) -> dict:
    policies = {"expert": ExpertPolicy(setting.tasks),
                "random": RandomPolicy(len(setting.tasks), setting.episode_length)}
    out = {}
    for name, policy in policies.items():
        start = time.perf_counter()
        ours = run_ours(policy, setting)
        mw = run_metaworld(policy, setting)
        default = run_metaworld(policy, setting, metaworld_default_envs(setting)) \
            if with_default else None
        out[name] = {"ours": ours, "metaworld": mw, "default": default,
                     "seconds": time.perf_counter() - start}
    return out


def failed_returns_match(ours: OursOutcome, mw: MetaWorldOutcome, task: str,
                         rtol: float = 0.0) -> bool:
    """Episodes that never succeed run the full length on both sides, so their returns
    must agree; Meta-World does not say which of its returns failed, so ours must be a
    sub-multiset of its returns. ``rtol=0`` asks for bit-identical sums: that holds
    where a task's reward is a Python float at every step. Some steps of drawer-close
    and peg-insert-side return a ``np.float32`` reward; gymnasium's
    RecordEpisodeStatistics adds it to its Python-float sum, which NumPy 2 then keeps
    as float32 from that step on, while ours sums in float64: equal to float32
    rounding only."""
    pool = list(mw.returns[task])
    for ret, ok in zip(ours.returns[task], ours.success[task]):
        if ok:
            continue
        close = [i for i, x in enumerate(pool) if abs(x - ret) <= rtol * abs(ret)]
        if not close:
            return False
        pool.pop(close[0])
    return True


def unequal_failed_returns(ours: OursOutcome, mw: MetaWorldOutcome,
                           tasks: Sequence[str]) -> list[str]:
    return [t for t in tasks if not failed_returns_match(ours, mw, t)]


def report(setting: Setting, results: dict) -> str:
    per_task = setting.goals.shape[1]
    head = (f"{len(setting.tasks)} tasks x {per_task} goals x {setting.episode_length}-step "
            f"episodes, goal seed {setting.goal_seed}")
    lines = [head, ""]
    cols = ["task"]
    for name in results:
        cols += [f"{name} ours", f"{name} MW"]
        if results[name]["default"] is not None:
            cols.append(f"{name} MW default")
    cols += ["expert MW mean len"]
    lines.append("| " + " | ".join(cols) + " |")
    lines.append("|" + "|".join("---" for _ in cols) + "|")
    rows = [*setting.tasks, "mean"]
    for task in rows:
        cells = [task]
        for r in results.values():
            pick = (lambda d: float(np.mean(list(d.values())))) if task == "mean" else \
                (lambda d, task=task: d[task])
            cells += [f"{pick(r['ours'].success_rate):.2f}",
                      f"{pick(r['metaworld'].success_rate):.2f}"]
            if r["default"] is not None:
                cells.append(f"{pick(r['default'].success_rate):.2f}")
        lengths = results["expert"]["metaworld"].lengths
        mean_len = np.mean([np.mean(v) for v in lengths.values()]) if task == "mean" else \
            np.mean(lengths[task])
        cells.append(f"{mean_len:.0f}")
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    for name, r in results.items():
        ours, mw = r["ours"], r["metaworld"]
        same = all(ours.success_rate[t] == mw.success_rate[t] for t in setting.tasks)
        goals = all(ours.starts[t] == mw.starts[t] for t in setting.tasks)
        close = all(failed_returns_match(ours, mw, t, 1e-5) for t in setting.tasks)
        inexact = unequal_failed_returns(ours, mw, setting.tasks)
        lines.append(f"{name}: per-task rates identical: {same}; same start states (goals): "
                     f"{goals}; failed episodes' returns equal to 1e-5: {close}, bit-identical "
                     f"except on: {', '.join(inexact) or 'none'} ({r['seconds']:.0f} s)")
        if r["default"] is not None:
            distinct = r["default"].distinct_starts
            lines.append(f"{name}: MW default ran {np.mean(list(distinct.values())):.1f} "
                         f"distinct goals per task on average over its {per_task} episodes")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--protocol", default="mtrl-mt10-mwplus")
    parser.add_argument("--seed", type=int, default=0, help="run seed (goal seed and goals)")
    parser.add_argument("--tasks", default="", help="comma-separated subset of the task set")
    parser.add_argument("--goals", type=int, default=None, help="goals per task (default: card)")
    parser.add_argument("--no-default", action="store_true",
                        help="skip Meta-World's default MT10 env (its goals, with replacement)")
    args = parser.parse_args(argv)
    tasks = [t for t in args.tasks.split(",") if t] or None
    setting = card_setting(args.protocol, args.seed, tasks, args.goals)
    with_default = not args.no_default and tasks is None
    print(report(setting, crosscheck(setting, with_default)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

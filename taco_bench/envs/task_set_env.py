"""The benchmark's gymnasium environment: real Meta-World v3 tasks behind one interface.

One :class:`TaskSetEnv` holds a set of Meta-World tasks. At every reset it draws a
task from the task distribution P and one of that task's 50 fixed goals, both from
its own ``np_random``, so that ``reset(seed=...)`` works although Meta-World's own
envs ignore it. With one task it is the single-task env ``TaCoBench/<task>-v0``;
with a task set it is the sub-env of ``gym.make_vec("TaCoBench/MT10-v0", ...)``,
where each slot switches task at reset. Episodes never terminate; the registered
time limit (150 steps, as the paper) truncates them.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from taco_bench.cards.tasksets import METAWORLD_SUFFIX
from taco_bench.envs.goals import NUM_GOALS, task_goals
from taco_bench.envs.pool import POOL

REWARD_VERSION = "v2"  # the paper used Meta-World v2 rewards; Meta-World 3 keeps both
OBS_DIM = 39  # every Meta-World v3 task's observation (without a one-hot id)
ACTION_DIM = 4  # every Meta-World v3 task's action: end-effector xyz and gripper
# Rendered frames (render_mode="rgb_array", e.g. evaluate --video): a 1024 shadow map
# and no multisampling instead of MuJoCo's 4096 and 4x, which cost a software OpenGL
# (Mesa's llvmpipe under MUJOCO_GL=egl, no GPU) 0.7 s a 480 x 480 frame; 0.15 s so
SHADOW_SIZE, OFFSCREEN_SAMPLES = 1024, 0


def check_task_probs(probs: Sequence[float], num_tasks: int) -> np.ndarray:
    p = np.asarray(probs, dtype=np.float64)
    if p.shape != (num_tasks,):
        raise ValueError(f"task_probs needs {num_tasks} entries (one per task), got {p.size}")
    if np.any(p < 0) or not np.isfinite(p).all() or p.sum() <= 0:
        raise ValueError("task_probs must be finite, >= 0 and not all 0, got "
                         + ", ".join(str(x) for x in probs))
    return p / p.sum()


class TaskSetEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 80}

    def __init__(
        self,
        tasks: Sequence[str],
        task_probs: Sequence[float] | None = None,
        goal_seed: int = 0,
        one_hot: bool = False,
        task_indices: Sequence[int] | None = None,
        num_tasks: int | None = None,
        info_keys: Sequence[str] | None = None,
        render_mode: str | None = None,
    ):
        """
        Args:
            tasks: Meta-World task names without '-v3'.
            task_probs: P over ``tasks`` used at each reset (uniform if None).
            goal_seed: selects the tasks' 50 fixed goals (Meta-World's benchmark seed).
            one_hot: append a one-hot task id of width ``num_tasks`` to the observation.
            task_indices: the index reported (and one-hot encoded) for each task;
                ``range(len(tasks))`` by default.
            num_tasks: width of the one-hot id (default: ``max(task_indices) + 1``).
            info_keys: keep only these ``info`` entries (default: all of Meta-World's
                and ours). A vector env batches every info key of every sub-env at
                every step; a runner that reads two keys need not pay for ten.
        """
        if not tasks:
            raise ValueError("TaskSetEnv needs at least one task")
        self.tasks = tuple(tasks)
        self.task_indices = tuple(task_indices) if task_indices is not None else tuple(
            range(len(self.tasks))
        )
        if len(self.task_indices) != len(self.tasks):
            raise ValueError("task_indices needs one index per task")
        self.num_tasks = num_tasks if num_tasks is not None else max(self.task_indices) + 1
        if not all(0 <= i < self.num_tasks for i in self.task_indices):
            raise ValueError(f"task_indices {', '.join(map(str, self.task_indices))} must lie "
                             f"in [0, {self.num_tasks})")
        self.goal_seed = int(goal_seed)
        self.one_hot = bool(one_hot)
        self.render_mode = render_mode
        self.info_keys = None if info_keys is None else frozenset(info_keys)
        self.task_probs = check_task_probs(
            task_probs if task_probs is not None else [1.0] * len(self.tasks), len(self.tasks)
        )
        self._goals = [task_goals(task, self.goal_seed) for task in self.tasks]
        # The Meta-World env of the episode in progress, borrowed from this process's
        # pool at its reset (envs/pool.py): a sub-env holds one MuJoCo model, not one
        # per task it ever ran.
        self._lent: Any = None
        self._lent_key: tuple | None = None
        self._in_pool = True
        POOL.join()
        self._current: int | None = None
        self._goal_index = -1
        # (slot, goal) of the next episode, set per sub-env through
        # ``VectorEnv.set_attr("forced_episode", [...])`` since vector resets pass one
        # ``options`` dict to every sub-env.
        self.forced_episode: tuple[int, int] | None = None

        low = np.min([g.obs_low for g in self._goals], axis=0)
        high = np.max([g.obs_high for g in self._goals], axis=0)
        if self.one_hot:
            low = np.concatenate([low, np.zeros(self.num_tasks)])
            high = np.concatenate([high, np.ones(self.num_tasks)])
        self.observation_space = gym.spaces.Box(low, high, dtype=np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(ACTION_DIM,), dtype=np.float32)
        self._one_hots = np.eye(self.num_tasks)[list(self.task_indices)]

    # -- Meta-World envs -------------------------------------------------------------
    def _key(self, slot: int) -> tuple:
        return (self.tasks[slot], self.goal_seed, self.render_mode)

    def _build(self, slot: int):
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS

        cls = ALL_V3_ENVIRONMENTS[self.tasks[slot] + METAWORLD_SUFFIX]
        env = cls(reward_function_version=REWARD_VERSION, render_mode=self.render_mode)
        if self.render_mode is not None:  # read when its renderer starts, at the first frame
            env.model.vis.quality.shadowsize = SHADOW_SIZE
            env.model.vis.quality.offsamples = OFFSCREEN_SAMPLES
        # Meta-World's own RNG is unused once a goal is set; seed it anyway so
        # nothing in it can depend on the process.
        env.seed(self.goal_seed)
        return env

    def _borrow(self, slot: int):
        """The Meta-World env for an episode of ``slot``, the last one's handed back."""
        key = self._key(slot)
        if self._lent is not None and self._lent_key == key:
            return self._lent  # the same task again: keep it
        self._give_back()
        build = functools.partial(self._build, slot)
        # A rendering env is this env's own (see _give_back); the others are the pool's
        self._lent = build() if self.render_mode is not None else POOL.borrow(key, build)
        self._lent_key = key
        return self._lent

    def _give_back(self) -> None:
        if self._lent is not None:
            if self.render_mode is not None:
                # Closed, not kept idle in the pool: its GL context goes with it (one
                # still open at exit fails in EGL's teardown, a traceback per env)
                self._lent.close()
            else:
                POOL.give_back(self._lent_key, self._lent)
            self._lent = self._lent_key = None

    def build_task_envs(self) -> None:
        """Have every task's Meta-World env built now (one in this process's pool)
        rather than at its first episode."""
        for slot in range(len(self.tasks)):
            POOL.stock(self._key(slot), functools.partial(self._build, slot))

    @property
    def current_episode(self) -> tuple[int, int]:
        """(slot, goal index) of the episode in progress: with the RNG state, all a
        checkpoint needs to restart this env exactly at an episode boundary."""
        if self._current is None:
            raise gym.error.ResetNeeded("no episode in progress")
        return self._current, self._goal_index

    def set_task_probs(self, task_probs: Sequence[float]) -> None:
        """Change P (taken at the next reset); e.g. TaCo-online's regrouping."""
        self.task_probs = check_task_probs(task_probs, len(self.tasks))

    def _observe(self, obs: np.ndarray) -> np.ndarray:
        if self.one_hot:
            return np.concatenate([obs, self._one_hots[self._current]])
        return obs

    # gymnasium's info dicts and reset options: open by its API
    def _info(self, info: dict[str, Any]) -> dict[str, Any]:
        info["task_index"] = self.task_indices[self._current]
        info["task_name"] = self.tasks[self._current]
        info["goal_index"] = self._goal_index
        if self.info_keys is not None:
            return {k: v for k, v in info.items() if k in self.info_keys}
        return info

    # -- gymnasium API ---------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: Mapping[str, Any] | None = None):
        """Start an episode on a task drawn from P and one of its 50 goals.

        ``options`` (or ``forced_episode``) may force the episode: ``{"task": name}``
        or ``{"slot": i}`` (the position in ``tasks``) and ``{"goal_index": j}``; forced
        choices draw nothing from the RNG, so evaluation can walk distinct goals
        deterministically without disturbing the training stream.
        """
        super().reset(seed=seed)
        options = dict(options or {})
        if self.forced_episode is not None:
            options["slot"], options["goal_index"] = self.forced_episode
            self.forced_episode = None
        if "task" in options:
            if options["task"] not in self.tasks:
                raise ValueError(f"task '{options['task']}' is not one of this env's tasks: "
                                 + ", ".join(self.tasks))
            slot = self.tasks.index(options["task"])
        elif "slot" in options:
            slot = int(options["slot"])
            if not 0 <= slot < len(self.tasks):
                raise ValueError(f"slot must be in [0, {len(self.tasks)}), got {slot}")
        else:
            slot = self._draw_slot()
        if "goal_index" in options:
            goal = int(options["goal_index"])
            if not 0 <= goal < NUM_GOALS:
                raise ValueError(f"goal_index must be in [0, {NUM_GOALS}), got {goal}")
        else:
            goal = self._draw_goal()
        self._current, self._goal_index = slot, goal
        env = self._borrow(slot)
        env.set_task(self._goals[slot].metaworld_task(goal))
        obs, info = env.reset()
        return self._observe(obs), self._info(info)

    def _draw_slot(self) -> int:
        return int(self.np_random.choice(len(self.tasks), p=self.task_probs))

    def _draw_goal(self) -> int:
        return int(self.np_random.integers(NUM_GOALS))

    def next_episode(self) -> tuple[int, int]:
        """Settle now the (slot, goal) that the next option-less reset will start:
        the forced one if set, else drawn from the RNG exactly as that reset would
        draw it. A vector env that wants to know its next episodes before placing
        them calls this."""
        if self.forced_episode is None:
            slot = self._draw_slot()
            self.forced_episode = (slot, self._draw_goal())
        return self.forced_episode

    def step(self, action):
        if self._current is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        action = np.asarray(action)
        # Checked here, not left to MuJoCo: a NaN or Inf action resets its physics
        # mid-episode and the step still returns a plausible observation and reward,
        # and Meta-World checks the shape with an assert (gone under python -O).
        if action.shape != (ACTION_DIM,):
            raise ValueError(f"an action is {ACTION_DIM} numbers (end-effector x, y, z and "
                             f"the gripper); got shape {action.shape} for task "
                             f"'{self.tasks[self._current]}'")
        if action.dtype.kind not in "fiu":  # bool, complex, object: not an action
            raise ValueError(f"an action is real numbers; got dtype {action.dtype} for task "
                             f"'{self.tasks[self._current]}'")
        if not np.isfinite(action).all():
            raise ValueError(f"an action must be finite; got {action.tolist()} for task "
                             f"'{self.tasks[self._current]}' (a NaN or Inf often means a "
                             "policy that diverged)")
        obs, reward, terminated, truncated, info = self._lent.step(action)
        return self._observe(obs), float(reward), bool(terminated), bool(truncated), self._info(
            info
        )

    def render(self):
        if self._current is None:
            raise gym.error.ResetNeeded("call reset() before render()")
        # Its own GL context first: gymnasium makes a viewer's current only where one env
        # has several, so of several envs rendering in a process (a sync vector env's)
        # each drew with the context made last, another model's meshes: garbled frames
        viewer = getattr(getattr(self._lent, "mujoco_renderer", None), "viewer", None)
        if viewer is not None:
            viewer.make_context_current()
        return self._lent.render()

    def close(self):
        self._give_back()
        if self._in_pool:  # once, however often close() is called
            self._in_pool = False
            POOL.leave()
        self._current = None


def make_single_task_env(
    task: str, task_index: int = 0, num_tasks: int = 1,
    task_indices: Sequence[int] | None = None, **kwargs: Any
) -> TaskSetEnv:
    """Entry point of ``TaCoBench/<task>-v0``: one task, reported (and one-hot
    encoded) as index ``task_index`` of ``num_tasks`` (``task_indices=[i]`` also works,
    as for task-set ids)."""
    if task_indices is not None:
        (task_index,) = task_indices
    return TaskSetEnv(tasks=(task,), task_indices=(task_index,), num_tasks=num_tasks, **kwargs)

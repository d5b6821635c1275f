"""A vector env that runs its sub-envs in a few worker processes, several per worker.

Gymnasium's ``AsyncVectorEnv`` starts one process per sub-env. With 10 MT10 envs
on a 2-core machine that means 10 processes contending for 2 cores, and it ran at
about 1.2-1.4x one env (two lone processes reach 1.9x on the same machine). Here
each worker process hosts a ``SyncVectorEnv`` over its shard of the sub-envs, with
one worker per core by default, so the cores stay busy with MuJoCo rather than
with context switches and pipes. Behaviour (seeding, autoreset modes, infos) is
that of ``SyncVectorEnv`` over all sub-envs: shards are merged in order.

A step's arrays travel through shared memory (:mod:`taco_bench.envs.shared_step`);
the workers' side is :mod:`taco_bench.envs.worker`, their cores
:mod:`taco_bench.envs.cores`, and the shards' infos are merged by
:mod:`taco_bench.envs.infos`.

Given each task's cost per step, the env also deals the episodes that start
together out to the workers by cost (see :mod:`taco_bench.envs.placement`): the
caller sees logical sub-envs, always in the same order and with the same numbers,
whichever process runs them.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import signal
from collections.abc import Sequence
from multiprocessing import resource_tracker
from typing import Any

import gymnasium as gym
import numpy as np

from taco_bench.envs import episodes
from taco_bench.envs.cores import default_workers, worker_cores
from taco_bench.envs.infos import merge_infos, permute_info
from taco_bench.envs.placement import balanced_placement
from taco_bench.envs.shared_step import StepBuffers
from taco_bench.envs.worker import serve_shard

ASYNC_CONTEXT = "forkserver"  # not fork: a forked torch parent can deadlock its children


HELD_SIGNALS = {signal.SIGINT, signal.SIGTERM}  # Ctrl-C, and a scheduler's stop


@contextlib.contextmanager
def signals_held():
    """While the workers start, SIGINT and SIGTERM are blocked in this thread, so that
    the processes it starts inherit them blocked (a mask survives fork and exec), as
    multiprocessing's resource tracker starts. A Ctrl-C reaches the whole process
    group: unblocked, the forkserver (seconds importing its preload, before it ignores
    SIGINT) and a worker not yet in serve_shard (which ignores both) die of it with a
    traceback of their own, and the parent's start fails with a second one. This
    process's handlers stay as they are: its other threads take the signal meanwhile,
    or it waits for the unblock, so the clean stop (loop/stopping.py) still hears it."""
    # The resource tracker first: starting it unblocks both signals in this thread
    # (multiprocessing blocks them around its start, then unblocks rather than
    # restores), which would start the forkserver after it unmasked.
    resource_tracker.ensure_running()
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, HELD_SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)


def shard_sizes(num_envs: int, workers: int) -> list[int]:
    base, extra = divmod(num_envs, workers)
    return [base + (1 if i < extra else 0) for i in range(workers)]


class ShardedVectorEnv(gym.vector.VectorEnv):
    """``num_envs`` copies of ``env_id`` spread over ``workers`` processes.

    ``workers`` defaults to one per usable core (at most one per env); ``pin``
    (default: when the workers fill every core) fixes worker i to core i. ``cores``
    instead names the core of each worker (a run's share of the machine,
    :func:`taco_bench.envs.cores.stack_cores`).
    ``slot_costs`` (cost per step of each task slot of a TaskSetEnv) turns on the
    placement of episodes by cost at resets that every sub-env takes together: an
    explicit ``reset()`` without seeds or options, and, in SAME_STEP mode, the step
    at which every sub-env reaches the time limit.
    """

    def __init__(
        self,
        env_id: str,
        num_envs: int,
        *,
        workers: int | None = None,
        pin: bool | None = None,
        cores: Sequence[int] | None = None,
        autoreset_mode: gym.vector.AutoresetMode = gym.vector.AutoresetMode.NEXT_STEP,
        slot_costs: Sequence[float] | None = None,
        **env_kwargs: Any,
    ):
        self.num_envs = num_envs
        if cores is not None:  # one worker per given core, pinned to it
            workers, pinned = min(len(cores), num_envs), list(cores)
        self.sizes = shard_sizes(num_envs, workers or default_workers(num_envs))
        self._offsets = np.concatenate([[0], np.cumsum(self.sizes)])
        # The spaces size the shared buffers, which a worker must get at its start;
        # one env built here tells them (a TaskSetEnv builds no MuJoCo model until
        # its first reset, so this is cheap).
        probe = gym.make(env_id, **env_kwargs)
        obs_space, action_space = probe.observation_space, probe.action_space
        metadata = dict(probe.metadata)
        probe.close()
        for name, space in (("observation", obs_space), ("action", action_space)):
            if not isinstance(space, gym.spaces.Box):
                raise TypeError(f"ShardedVectorEnv needs Box spaces; {env_id}'s {name} "
                                f"space is {space}: use mode='sync' for it")
        ctx = mp.get_context(ASYNC_CONTEXT)
        self._buffers = StepBuffers.allocate(ctx, num_envs, obs_space, action_space)
        (self._actions, self._observations, *self._ends) = self._buffers.views()
        # Workers fork from the forkserver; with the env modules preloaded there, a
        # worker starts in milliseconds instead of re-importing MuJoCo and Meta-World.
        ctx.set_forkserver_preload(["taco_bench.envs.task_set_env", "metaworld.env_dict"])
        self._conns, self._procs = [], []
        self._closed = False
        pins = pinned[: len(self.sizes)] if cores is not None else worker_cores(
            len(self.sizes), pin)
        with signals_held():  # the first start also starts the forkserver
            for i, size in enumerate(self.sizes):
                parent, child = ctx.Pipe()
                proc = ctx.Process(
                    target=serve_shard,
                    args=(child, env_id, env_kwargs, size,
                          gym.vector.AutoresetMode(autoreset_mode).value, pins[i],
                          self._buffers, int(self._offsets[i])),
                    daemon=True,
                )
                proc.start()
                child.close()
                self._conns.append(parent)
                self._procs.append(proc)
        self._gather()  # every worker built its envs
        self.single_observation_space = obs_space
        self.single_action_space = action_space
        self.observation_space = gym.vector.utils.batch_space(obs_space, num_envs)
        self.action_space = gym.vector.utils.batch_space(action_space, num_envs)
        self.metadata = dict(metadata)
        self.metadata["autoreset_mode"] = gym.vector.AutoresetMode(autoreset_mode)
        self.spec = gym.spec(env_id)
        self._waiting = False
        # Logical env i runs on physical env _place[i] (worker blocks are contiguous).
        self._place = np.arange(num_envs)
        self._slot_costs = None if slot_costs is None or len(self.sizes) < 2 else list(
            slot_costs)
        self._limit = env_kwargs.get("max_episode_steps", self.spec.max_episode_steps)
        self._elapsed = np.zeros(num_envs, dtype=int)  # steps into each logical episode
        self._ended_place: np.ndarray | None = None  # placement of the episodes now ending

    # -- plumbing -------------------------------------------------------------------
    def _gather(self) -> list[Any]:
        answers, error = [], None
        for conn in self._conns:
            try:
                status, payload = conn.recv()
            except EOFError:
                status, payload = "error", "worker process died"
            if status == "error" and error is None:
                error = payload
            answers.append(payload)
        if error is not None:
            self.close(terminate=True)
            raise RuntimeError(f"a ShardedVectorEnv worker failed:\n{error}")
        return answers

    @staticmethod
    def _scatter(values: Sequence[Any], place: np.ndarray) -> list[Any]:
        """Logical-order ``values`` in physical order under ``place``."""
        if isinstance(values, np.ndarray):
            array = np.empty_like(values)
            array[place] = values
            return array
        physical = [None] * len(place)
        for logical, where in enumerate(place):
            physical[where] = values[logical]
        return physical

    def _split(self, values: Sequence[Any]) -> list[Any]:
        """Logical-order ``values``, one physical-order slice per worker."""
        values = self._scatter(values, self._place)
        return [values[self._offsets[i] : self._offsets[i + 1]] for i in range(len(self.sizes))]

    def _merge_step(self, infos: list[dict], ended_place: np.ndarray):
        """The step's results, in logical order (indexing copies them out of the
        shared buffers, which the next step overwrites). What the step did (rewards,
        ends, ``final_*``) belongs to the episodes placed by ``ended_place``; the
        observations and infos, to those placed by ``_place`` (different when the step
        reset them)."""
        rewards, terminations, truncations = (end[ended_place] for end in self._ends)
        info = merge_infos(infos, self.sizes)
        return (self._observations[self._place], rewards, terminations, truncations,
                permute_info(info, self._place, ended_place))

    @property
    def _same_step(self) -> bool:
        return self.metadata["autoreset_mode"] == gym.vector.AutoresetMode.SAME_STEP

    @property
    def placement(self) -> np.ndarray:
        """The physical env each logical env runs on now."""
        return self._place.copy()

    def _balance_next_episodes(self) -> np.ndarray:
        """Settle every env's next episode and deal them out to the workers by cost:
        each logical env's episode and RNG stream move together to its new place.
        Returns the new placement, which the caller makes ``_place`` once it has sent
        anything that belongs to the old one."""
        upcoming = episodes.settle_next_episodes(self)
        costs = [self._slot_costs[slot] for slot, _ in upcoming]
        place = balanced_placement(costs, self.sizes)
        if not np.array_equal(place, self._place):
            streams = self.get_attr(episodes.RNG)
            self._set_attr_physical(episodes.FORCED_EPISODE, self._scatter(upcoming, place))
            self._set_attr_physical(episodes.RNG, self._scatter(streams, place))
        return place

    # -- VectorEnv API --------------------------------------------------------------
    def reset(self, *, seed: int | Sequence[int] | None = None, options: dict | None = None):
        if seed is None:
            seeds = [None] * self.num_envs
        elif isinstance(seed, int):
            seeds = [seed + i for i in range(self.num_envs)]  # SyncVectorEnv's convention
        else:
            if len(seed) != self.num_envs:
                raise ValueError(f"need {self.num_envs} seeds, got {len(seed)}")
            seeds = list(seed)
        if self._slot_costs is not None and seed is None and options is None:
            self._place = self._balance_next_episodes()
        for conn, part in zip(self._conns, self._split(seeds)):
            conn.send(("reset", (part, options)))
        parts = self._gather()
        self._elapsed[:] = 0
        obs = np.concatenate([p[0] for p in parts])[self._place]
        info = merge_infos([p[1] for p in parts], self.sizes)
        return obs, permute_info(info, self._place, self._place)

    def step_async(self, actions: np.ndarray) -> None:
        """Send ``actions``; the workers step while the caller does other work."""
        if self._waiting:
            raise RuntimeError("step_async called twice without step_wait")
        self._ended_place = self._place
        if (self._slot_costs is not None and self._same_step and self._limit is not None
                and (self._elapsed == self._limit - 1).all()):
            next_place = self._balance_next_episodes()  # the resets inside this step
        else:
            next_place = self._place
        actions = np.asarray(actions)
        if actions.shape != self._actions.shape:
            raise ValueError(f"need actions of shape {self._actions.shape} (one row per "
                             f"env), got {actions.shape}")
        if actions.dtype == self._actions.dtype:
            self._actions[self._place] = actions  # logical env i reads physical row place[i]
            parts = [None] * len(self._conns)
        else:  # sent as they are: a cast would change what the envs compute
            parts = self._split(actions)
        for conn, part in zip(self._conns, parts):
            conn.send(("step", part))
        self._place = next_place
        self._waiting = True

    def step_wait(self):
        if not self._waiting:
            raise RuntimeError("step_wait called without step_async")
        self._waiting = False
        result = self._merge_step(self._gather(), self._ended_place)
        if self._same_step:  # steps into an episode matter only where a step resets
            self._elapsed += 1
            self._elapsed[result[2] | result[3]] = 0
        return result

    def step(self, actions: np.ndarray):
        self.step_async(actions)
        return self.step_wait()

    def _logical(self, parts: list[Any]) -> tuple:
        physical = [value for part in parts for value in part]
        return tuple(physical[where] for where in self._place)

    def get_attr(self, name: str) -> tuple:
        for conn in self._conns:
            conn.send(("get_attr", name))
        return self._logical(self._gather())

    def _set_attr_physical(self, name: str, values: list[Any]) -> None:
        for i, conn in enumerate(self._conns):
            conn.send(("set_attr", (name, values[self._offsets[i] : self._offsets[i + 1]])))
        self._gather()

    def set_attr(self, name: str, values: Any) -> None:
        if isinstance(values, (list, tuple)):
            if len(values) != self.num_envs:
                raise ValueError(f"need {self.num_envs} values for {name!r}, got {len(values)}")
            self._set_attr_physical(name, self._scatter(list(values), self._place))
        else:
            self._set_attr_physical(name, [values] * self.num_envs)

    def call(self, name: str, *args: Any, **kwargs: Any) -> tuple:
        for conn in self._conns:
            conn.send(("call", (name, args, kwargs)))
        return self._logical(self._gather())

    def close_extras(self, terminate: bool = False, **kwargs: Any) -> None:
        if self._closed:
            return
        self._closed = True
        if not terminate:
            try:
                if self._waiting:
                    self._gather()
                for conn in self._conns:
                    conn.send(("close", None))
                self._gather()
            except (BrokenPipeError, EOFError, RuntimeError):
                terminate = True
        for proc in self._procs:
            if terminate and proc.is_alive():
                proc.terminate()
            proc.join(timeout=5)
        for conn in self._conns:
            conn.close()

    def close(self, **kwargs: Any) -> None:
        self.close_extras(**kwargs)
        self.closed = True

    def __del__(self):
        if not getattr(self, "_closed", True):
            self.close(terminate=True)

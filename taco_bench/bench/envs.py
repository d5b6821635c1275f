"""Env speed: our wrappers against raw Meta-World, the vector env against one env."""

from __future__ import annotations

import os
import statistics
import time
from collections.abc import Callable

import numpy as np

from taco_bench.cards.protocols import EPISODE_LENGTH
from taco_bench.cards.tasksets import METAWORLD_SUFFIX

EPISODE = EPISODE_LENGTH  # the paper's, as every protocol trains


def _median_rate(rounds: list[float]) -> float:
    return statistics.median(rounds)


def raw_metaworld_stepper(task: str, seed: int) -> Callable[[np.ndarray], None]:
    """A bare Meta-World env, reset by hand every episode (what our env adds is all else)."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    from taco_bench.envs.goals import task_goals

    goals = task_goals(task, seed)
    env = ALL_V3_ENVIRONMENTS[task + METAWORLD_SUFFIX](reward_function_version="v2")
    rng = np.random.default_rng(seed)
    state = {"t": 0}

    def reset():
        env.set_task(goals.metaworld_task(int(rng.integers(50))))
        env.reset()
        state["t"] = 0

    reset()

    def step(action):
        env.step(action)
        state["t"] += 1
        if state["t"] == EPISODE:
            reset()

    return step


def ours_stepper(task: str, seed: int) -> Callable[[np.ndarray], None]:
    import gymnasium as gym

    import taco_bench  # noqa: F401

    env = gym.make(f"TaCoBench/{task}-v0", goal_seed=seed)
    env.reset(seed=seed)

    def step(action):
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()

    return step


def time_steps(step: Callable[[np.ndarray], None], actions: np.ndarray) -> float:
    """Steps per second of this process's CPU time: both steppers run in one
    process, so CPU time leaves out what other processes take from it."""
    start = time.process_time()
    for action in actions:
        step(action)
    return len(actions) / (time.process_time() - start)


def bench_single_env(task: str, steps: int, rounds: int) -> dict:
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, 4)).astype(np.float32)
    raw, ours = raw_metaworld_stepper(task, 0), ours_stepper(task, 0)
    time_steps(raw, actions[:300])  # warm caches
    time_steps(ours, actions[:300])
    raw_rates, our_rates = [], []
    for _ in range(rounds):
        raw_rates.append(time_steps(raw, actions))
        our_rates.append(time_steps(ours, actions))
    ratios = [o / r for o, r in zip(our_rates, raw_rates)]
    return {
        "task": task,
        "raw_steps_per_s": _median_rate(raw_rates),
        "ours_steps_per_s": _median_rate(our_rates),
        "ours_over_raw": statistics.median(ratios),
        "wrapper_cost_pct": 100 * (1 - statistics.median(ratios)),
    }


def _free_running_shard(conn, core: int | None, count: int, keys: tuple[str, ...],
                        prebuild: bool = True) -> None:
    """One worker's share of a round without the lockstep: given its episodes and
    actions, it steps them to the end on its own and reports when asked to go."""
    import gymnasium as gym

    import taco_bench  # noqa: F401
    from taco_bench.envs.episodes import build_task_envs, force_episodes
    from taco_bench.envs.vector import make_vector_env

    if core is not None:
        os.sched_setaffinity(0, {core})
    envs = make_vector_env("TaCoBench/MT10-v0", count, mode="sync", episode_length=EPISODE,
                           goal_seed=0, autoreset=gym.vector.AutoresetMode.DISABLED,
                           info_keys=keys)
    if prebuild:
        build_task_envs(envs)
    conn.send("built")
    while (message := conn.recv()) is not None:
        upcoming, actions = message
        conn.send("ready")
        conn.recv()  # go
        force_episodes(envs, upcoming)
        envs.reset()  # timed, as the vector env's resets and the single env's are
        for action in actions:
            envs.step(action)
        conn.send("done")
    envs.close()


class FreeRunningShards:
    """The machine's own ceiling for a vector round: each worker's episodes stepped
    in a process of its own (pinned as the vector env pins its workers), with no
    exchange between steps. One env's time over this round's wall time is the
    speed-up a lockstep vector env with the same placement could reach at best."""

    def __init__(self, sizes: list[int], keys: tuple[str, ...], prebuild: bool = True):
        import multiprocessing as mp

        from taco_bench.envs.cores import worker_cores
        from taco_bench.envs.sharded import ASYNC_CONTEXT

        ctx = mp.get_context(ASYNC_CONTEXT)
        self.sizes, self.conns, self.procs = sizes, [], []
        for size, core in zip(sizes, worker_cores(len(sizes))):
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_free_running_shard, daemon=True,
                               args=(child, core, size, keys, prebuild))
            proc.start()
            self.conns.append(parent)
            self.procs.append(proc)
        for conn in self.conns:
            conn.recv()

    def round(self, episodes: list[tuple[int, int]], place: np.ndarray,
              actions: np.ndarray) -> float:
        """Steps/s of running ``episodes`` (logical order; logical env i on physical
        env ``place[i]``) with ``actions`` ([steps, envs, 4], logical order)."""
        by_physical = np.argsort(place)  # the logical env on each physical env
        start = 0
        for conn, size in zip(self.conns, self.sizes):
            mine = by_physical[start : start + size]
            conn.send(([episodes[i] for i in mine], actions[:, mine]))
            start += size
        for conn in self.conns:
            conn.recv()
        began = time.perf_counter()
        for conn in self.conns:
            conn.send("go")
        for conn in self.conns:
            conn.recv()
        return len(episodes) * len(actions) / (time.perf_counter() - began)

    def close(self) -> None:
        for conn in self.conns:
            conn.send(None)
        for proc in self.procs:
            proc.join(timeout=10)


def bench_vector_env(num_envs: int, rounds: int, prebuild: bool = True,
                     **vector_kwargs) -> dict:
    """MT10 with ``num_envs`` async envs against one env doing the same episodes.

    The vector env runs as the runner runs it: each sub-env draws its task and goal
    from its own stream, and every sub-env resets inside the step that ends its
    150-step episode. Two such envs with the same seeds, one placing the episodes
    that start together by cost and one not, draw the same episodes (placement does
    not change the numbers); each round is one episode per sub-env for both, and the
    single env then replays those ``num_envs`` episodes one after another, so all
    three do the same MuJoCo work, resets included. Rounds interleave the three, and
    a fourth: the placed env's episodes, each worker's share run on its own with no
    exchange between steps (:class:`FreeRunningShards`), the ceiling the lockstep
    design and this machine's cores leave for that placement.
    """
    import gymnasium as gym

    import taco_bench  # noqa: F401
    from taco_bench.envs.episodes import build_task_envs, force_episodes
    from taco_bench.envs.vector import make_vector_env

    keys = ("success", "task_index", "goal_index")
    single = make_vector_env("TaCoBench/MT10-v0", 1, mode="sync", episode_length=EPISODE,
                             goal_seed=0, autoreset=gym.vector.AutoresetMode.DISABLED,
                             info_keys=keys)
    vectors = {
        name: make_vector_env("TaCoBench/MT10-v0", num_envs, mode="async",
                              episode_length=EPISODE, goal_seed=0, info_keys=keys,
                              autoreset=gym.vector.AutoresetMode.SAME_STEP, balance=balance,
                              **vector_kwargs)
        for name, balance in (("balanced", True), ("unbalanced", False))
    }
    actions = np.random.default_rng(1).uniform(-1, 1, (EPISODE, num_envs, 4)).astype(np.float32)
    episodes = {}  # the (task slot, goal) each vector env's sub-envs run next
    for name, envs in vectors.items():
        if prebuild:
            build_task_envs(envs)  # every sub-env builds all ten task envs up front
        _, info = envs.reset(seed=list(range(num_envs)))
        episodes[name] = list(zip(info["task_index"].tolist(), info["goal_index"].tolist()))
    if prebuild:
        build_task_envs(single)
    ceiling = FreeRunningShards(vectors["balanced"].sizes, keys, prebuild)

    def vector_round(name: str) -> float:
        envs = vectors[name]
        start = time.perf_counter()
        for action in actions:
            *_, info = envs.step(action)  # the last step resets every sub-env
        rate = num_envs * EPISODE / (time.perf_counter() - start)
        episodes[name] = list(zip(info["task_index"].tolist(), info["goal_index"].tolist()))
        return rate

    def single_round(ran: list[tuple[int, int]]) -> float:
        start = time.perf_counter()
        for episode in ran:
            force_episodes(single, [episode])
            single.reset()
            for action in actions[:, :1]:
                single.step(action)
        return num_envs * EPISODE / (time.perf_counter() - start)

    vector_round("balanced"), vector_round("unbalanced")  # warm up
    one, free, rates = [], [], {name: [] for name in vectors}
    for _ in range(rounds):
        ran, place = episodes["balanced"], vectors["balanced"].placement
        if ran != episodes["unbalanced"]:
            raise AssertionError("placing episodes changed what the sub-envs drew")
        for name in vectors:
            rates[name].append(vector_round(name))
        one.append(single_round(ran))
        free.append(ceiling.round(ran, place, actions))
    single.close()
    ceiling.close()
    for envs in vectors.values():
        envs.close()

    def speedup(name: str) -> float:
        return statistics.median(m / o for m, o in zip(rates[name], one))

    return {
        "num_envs": num_envs,
        **{k: str(v) for k, v in vector_kwargs.items()},
        "cores": os.cpu_count(),
        "rounds": rounds,
        "one_env_steps_per_s": _median_rate(one),
        "vector_steps_per_s": _median_rate(rates["balanced"]),
        "unbalanced_vector_steps_per_s": _median_rate(rates["unbalanced"]),
        "speedup": speedup("balanced"),
        "speedup_unbalanced": speedup("unbalanced"),
        # the same placement with no lockstep: what this machine allows such a round
        "free_running_speedup": statistics.median(f / o for f, o in zip(free, one)),
        "speedup_over_free_running": statistics.median(
            b / f for b, f in zip(rates["balanced"], free)),
        "balanced_over_unbalanced": statistics.median(
            b / u for b, u in zip(rates["balanced"], rates["unbalanced"])),
    }


"""The runner's collection against the raw vector env; a whole loop against its parts."""

from __future__ import annotations

import time

import numpy as np

from taco_bench.bench.envs import EPISODE
from taco_bench.bench.sizes import FULL, BenchSize
from taco_bench.bench.update import bench_update


def _mt10_agent(method: str, card, seed: int):
    """``method``'s agent for MT10 on the CPU (its own card unless ``card`` is given)."""
    import torch

    from taco_bench.cards.tasksets import load_task_set
    from taco_bench.methods.registry import get_method
    from taco_bench.runner.agents import build_agent, task_spec

    card = get_method(method).card() if card is None else card
    return build_agent(card, task_spec(load_task_set("mt10").tasks), torch.device("cpu"), seed)


def _loop_run(method: str, vector_steps: int, updates: bool, out: str,
              size: BenchSize = FULL) -> dict:
    """Run the real training loop on MT10 (10 envs) and return its timers."""
    import tempfile
    from pathlib import Path

    import torch

    from taco_bench.cards.plan import bench_plan
    from taco_bench.cards.protocols import Stage
    from taco_bench.cards.tasksets import load_task_set
    from taco_bench.envs.registration import task_set_id
    from taco_bench.logs.lines import OpenHeader
    from taco_bench.loop.drive import train_stage
    from taco_bench.loop.stage_loop import BenchOptions, StageRun
    from taco_bench.methods.registry import get_method

    task_set = load_task_set("mt10")
    tasks = task_set.tasks
    card = get_method(method).card()
    shapes = {} if size == FULL else {"batch_size": size.batch_size,
                                      "hidden_sizes": (size.width,) * len(
                                          card.config.hidden_sizes)}
    card = card.with_config({"replay_capacity": 200_000, **shapes}, "bench")
    total = vector_steps * 10
    stage = Stage(total_env_steps=total, num_envs=10, episode_length=EPISODE,
                  exploration_env_steps=0, eval_interval=total, eval_episodes_per_task=1,
                  checkpoint_interval=1500 * 1000)
    plan = bench_plan(stage, card, 0, task_set_id(task_set), tuple(tasks))
    device = torch.device("cpu")
    agent = _mt10_agent(method, card, plan.seeds.method)
    run_dir = Path(tempfile.mkdtemp(dir=out))
    run = StageRun(plan=plan, agent=agent, run_dir=run_dir, device=device,
                   vector_mode="async", header=OpenHeader({"bench": "loop"}),
                   label=f"{method} loop")
    options = BenchOptions(prebuild_envs=size.prebuild,  # as the raw env it is held against
                           collect_only=not updates)
    outcome = train_stage(run, options=options)
    timers = dict(outcome.seconds)
    timers["loop"] = sum(v for k, v in timers.items() if k not in ("eval", "checkpoint"))
    return {"env_steps": total, "updates": outcome.updates, **timers}


def _raw_rate(vector_steps: int, prebuild: bool = True) -> float:
    """Env steps/s of the bare MT10 vector env (10 async envs, uniform random actions)."""
    import gymnasium as gym

    import taco_bench  # noqa: F401
    from taco_bench.envs.episodes import build_task_envs
    from taco_bench.envs.vector import make_vector_env
    from taco_bench.loop.stage_loop import INFO_KEYS

    envs = make_vector_env("TaCoBench/MT10-v0", 10, mode="async", episode_length=EPISODE,
                           goal_seed=0, autoreset=gym.vector.AutoresetMode.SAME_STEP,
                           info_keys=INFO_KEYS)
    if prebuild:
        build_task_envs(envs)
    envs.reset(seed=list(range(10)))
    actions = np.random.default_rng(0).uniform(-1, 1, (vector_steps, 10, 4)).astype(np.float32)
    start = time.perf_counter()
    for action in actions:
        envs.step(action)
    rate = vector_steps * 10 / (time.perf_counter() - start)
    envs.close()
    return rate


def act_call_ms(method: str, calls: int = 300) -> dict:
    """Median wall time of one act call (10 MT10 observations, the runner's policy on
    one thread) warm, after a pause as long as an MT10 vector step, and after the
    caches were evicted (a 64 MB buffer written first), which is what the loop's act
    finds when it comes back from the env workers."""
    import torch

    from taco_bench.envs.task_set_env import OBS_DIM
    from taco_bench.loop.policy import agent_policy

    agent = _mt10_agent(method, None, 0)
    policy = agent_policy(agent, torch.device("cpu"), deterministic=False)
    num_envs = agent.spec.num_tasks  # one env per MT10 task, as the loop runs them
    obs = np.random.default_rng(0).uniform(-1, 1, (num_envs, OBS_DIM))
    task_ids = np.arange(num_envs)
    evictor = np.zeros(64 * 2**20 // 8)

    def median_ms(before) -> float:
        times = []
        for _ in range(calls):
            before()
            start = time.perf_counter()
            policy(obs, task_ids)
            times.append(time.perf_counter() - start)
        return float(np.median(times) * 1e3)

    median_ms(lambda: None)  # warm up
    return {"warm": median_ms(lambda: None),
            "after_pause": median_ms(lambda: time.sleep(0.0025)),
            "after_eviction": median_ms(lambda: np.add(evictor, 1.0, out=evictor))}


def bench_collection(method: str, collect_steps: int, loop_steps: int, out: str,
                     rounds: int = 3, size: BenchSize = FULL) -> dict:
    """The runner's collection (act + env + replay, no updates) against the raw vector
    env over ``collect_steps`` vector steps, interleaved for ``rounds`` rounds (a shared
    machine's speed drifts; the median of paired ratios does not), and a whole loop
    with updates over ``loop_steps`` against the sum of its parts; and what one act
    call costs warm and cold (:func:`act_call_ms`), the part of collection the envs do
    not do."""
    raw_rates, collect_rates, collects = [], [], []
    for _ in range(rounds):
        raw_rates.append(_raw_rate(collect_steps, size.prebuild))
        collect = _loop_run(method, collect_steps, updates=False, out=out, size=size)
        collects.append(collect)
        collect_rates.append(collect["env_steps"] / collect["loop"])
    ratios = [c / r for c, r in zip(collect_rates, raw_rates)]
    collect = collects[int(np.argsort(ratios)[len(ratios) // 2])]
    whole = _loop_run(method, loop_steps, updates=True, out=out, size=size)
    update = bench_update(method, size.batch_size, size.width, 10, rounds=rounds,
                          peak_matmul_size=size.peak_matmul_size)
    parts = collect["loop"] / collect["env_steps"] * whole["env_steps"] + (
        whole["updates"] * update["update_ms"] / 1e3)
    return {
        "method": method, "collect_vector_steps": collect_steps, "loop_vector_steps": loop_steps,
        "rounds": rounds,
        "raw_vector_env_steps_per_s": raw_rates,
        "runner_collection_steps_per_s": collect_rates,
        "collection_over_raw": ratios,
        "collection_over_raw_median": float(np.median(ratios)),
        "collection_seconds_median_round": {k: v for k, v in collect.items()
                                            if k != "env_steps"},
        "end_to_end_steps_per_s": whole["env_steps"] / whole["loop"],
        "end_to_end_seconds": {k: v for k, v in whole.items() if k != "env_steps"},
        "sum_of_parts_seconds": parts,
        "end_to_end_over_sum_of_parts": whole["loop"] / parts,
        "act_call_ms": act_call_ms(method, calls=size.act_calls),
    }

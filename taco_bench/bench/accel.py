"""``bench accel``: what a full protocol costs on this device, from parts measured here.

In one process, on one device: the update of each method (MT10, batch 1280, width
400) eager, compiled and graph-replayed, for one seed and for S stacked; torch's
matmul rate at each update's own shapes; one vector step of S x 10 envs as a stacked
run builds them; one act and one replay store. From those, the wall clock of
``mtrl-mt10`` at its full budget (20M env steps a seed) for one seed and for S
stacked; then a short real run of the runner beside its projection.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from taco_bench.bench.sizes import FULL, BenchSize

# A bench's figures as the JSON it prints and writes (--json): open, each bench its own.
Figures = dict[str, Any]

MODES = {"eager": None, "compiled": "default", "graph": "reduce-overhead"}
SPEED_FILE = "speed.json"  # in taco-bench's cache: the last real run's env steps/s


def _speed_path():
    from taco_bench.envs.goals import cache_dir

    return cache_dir().parent / SPEED_FILE


def last_speed() -> float | None:
    """The env steps/s the last ``bench accel`` real run measured here, or None."""
    import json

    try:
        return float(json.loads(_speed_path().read_text())["env_steps_per_s"])
    except (OSError, ValueError, KeyError):
        return None


def _sync(device) -> None:
    import torch

    if device.type == "cuda":
        torch.cuda.synchronize()


def _timed(fn: Callable[[], Any], device, n: int) -> float:
    """Seconds per call of ``fn`` over ``n`` calls, the device drained before and after."""
    _sync(device)
    start = time.perf_counter()
    for _ in range(n):
        fn()
    _sync(device)
    return (time.perf_counter() - start) / n


def _learners(method: str, stack: int, device, size: BenchSize = FULL):
    """``stack`` agents of ``method`` at the MT10 shapes (one: a lone agent), a batch for
    each, and the update to time: the lone update, or the stacked one."""
    from taco_bench.bench.update import _agent_and_batch

    shapes = {} if size.hidden_sizes is None else {"hidden_sizes": size.hidden_sizes}
    pairs = [_agent_and_batch(method, size.batch_size, size.width, 10, device, seed=seed,
                              **shapes) for seed in range(stack)]
    agents, batches = [a for a, _ in pairs], [b for _, b in pairs]
    if stack == 1:
        return agents, agents[0], lambda: agents[0].update(batches[0])
    learner = type(agents[0]).stack(agents)
    active = [True] * stack
    return agents, learner, lambda: learner.update(batches, active)


def bench_updates(method: str, stack: int, modes: list[str], device,
                  size: BenchSize = FULL) -> Figures:
    """Update ms of ``stack`` seeds of ``method`` in each mode, and the eager update's
    share of torch's matmul rate at the same shapes."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from taco_bench.bench.update import WARMUP_UPDATES, capture_matmuls, replay_matmuls

    rounds, updates = size.rounds, size.update_calls
    out: Figures = {"method": method, "stack": stack}
    for mode in modes:
        if mode == "graph" and device.type != "cuda":
            out[f"{mode}_ms"] = None  # CUDA graphs need CUDA
            continue
        _, learner, update = _learners(method, stack, device, size)
        if MODES[mode] is not None:
            learner.compile_update(MODES[mode])
        start = time.perf_counter()
        update()  # compiles, when compiled
        _sync(device)
        out[f"{mode}_first_update_s"] = time.perf_counter() - start
        _timed(update, device, WARMUP_UPDATES)
        out[f"{mode}_ms"] = 1e3 * statistics.median(
            _timed(update, device, updates) for _ in range(rounds))
        if mode == "eager":
            counter = FlopCounterMode(display=False)
            with counter:
                update()
            out["gflop_per_update"] = counter.get_total_flops() / 1e9
            matmuls = replay_matmuls(capture_matmuls(update), device)
            _timed(matmuls, device, WARMUP_UPDATES)
            out["matmul_ms_same_shapes"] = 1e3 * statistics.median(
                _timed(matmuls, device, updates) for _ in range(rounds))
        del learner, update
        if device.type == "cuda":
            torch.cuda.empty_cache()
    for mode in modes:
        if out.get(f"{mode}_ms"):
            out[f"{mode}_fraction_of_matmul_rate"] = out["matmul_ms_same_shapes"] / out[
                f"{mode}_ms"]
    return out


def bench_vector_step(stack: int, steps: int = 300, prebuild: bool = True) -> Figures:
    """ms per lockstep step of ``stack`` MT10 vector envs of 10 (each seed's own, on its
    share of the cores, as a stacked run builds them), every worker stepping at once."""
    import gymnasium as gym

    import taco_bench  # noqa: F401
    from taco_bench.envs.cores import stack_cores
    from taco_bench.envs.episodes import build_task_envs
    from taco_bench.envs.vector import make_vector_env
    from taco_bench.loop.stage_loop import INFO_KEYS

    envs = [make_vector_env("TaCoBench/MT10-v0", 10, mode="async", episode_length=150,
                            goal_seed=seed, autoreset=gym.vector.AutoresetMode.SAME_STEP,
                            info_keys=INFO_KEYS, cores=stack_cores(stack, seed))
            for seed in range(stack)]
    try:
        for seed, env in enumerate(envs):
            if prebuild:
                build_task_envs(env)
            env.reset(seed=list(range(10 * seed, 10 * seed + 10)))
        actions = np.random.default_rng(0).uniform(-1, 1, (steps, 10, 4)).astype(np.float32)
        start = time.perf_counter()
        for action in actions:
            for env in envs:
                env.step_async(action)
            for env in envs:
                env.step_wait()
        seconds = (time.perf_counter() - start) / steps
    finally:
        for env in envs:
            env.close()
    return {"stack": stack, "vector_step_ms": 1e3 * seconds,
            "env_steps_per_s": 10 * stack / seconds,
            "workers": sum(len(stack_cores(stack, s) or [0]) for s in range(stack))}


def bench_act_and_store(method: str, device, size: BenchSize = FULL) -> dict[str, float]:
    """ms of one act (10 observations, the runner's policy) and one replay store of 10
    transitions, on ``device``."""
    import torch

    from taco_bench.bench.update import _agent_and_batch
    from taco_bench.envs.task_set_env import ACTION_DIM, OBS_DIM
    from taco_bench.loop.policy import agent_policy
    from taco_bench.loop.replay import ReplayBuffer

    agent, _ = _agent_and_batch(method, size.batch_size, size.width, 10, device)
    policy = agent_policy(agent, device, deterministic=False)
    rng = np.random.default_rng(0)
    obs, tasks = rng.normal(size=(10, OBS_DIM)), np.arange(10)
    replay = ReplayBuffer(100_000, OBS_DIM, ACTION_DIM, 10, device, 0)
    step = (obs, rng.uniform(-1, 1, (10, ACTION_DIM)), rng.normal(size=10), obs,
            np.zeros(10), tasks)
    calls = size.act_calls
    _timed(lambda: policy(obs, tasks), device, 20)
    act = _timed(lambda: policy(obs, tasks), device, calls)
    store = _timed(lambda: replay.add(*step), device, calls)
    del agent
    if device.type == "cuda":
        torch.cuda.empty_cache()
    return {"act_ms": 1e3 * act, "store_ms": 1e3 * store}


def project_mtrl(update_ms: float, vector_step_ms: float, act_ms: float, store_ms: float,
                 stack: int, total_env_steps: int | None = None) -> dict[str, float]:
    """Hours of ``mtrl-mt10`` at its full budget (or ``total_env_steps`` a seed) for a
    stack of ``stack`` seeds (1: one seed), from per-step parts.

    A training vector step is every seed's act and store, then the update while the
    envs step (the loop overlaps them); exploration steps take no update; an
    evaluation is its waves of episodes, acted and stepped. Checkpoints are not
    counted (seconds per 600K env steps).
    """
    from taco_bench.cards.protocols import load_protocol

    stage = load_protocol("mtrl-mt10").full.train
    total = stage.total_env_steps if total_env_steps is None else total_env_steps
    vector_steps = total // stage.num_envs
    explore = stage.exploration_env_steps // stage.num_envs
    per_seed = stack * (act_ms + store_ms)
    train_s = 1e-3 * (explore * (per_seed + vector_step_ms)
                      + (vector_steps - explore) * (per_seed + max(update_ms, vector_step_ms)))
    episodes = 10 * stage.eval_episodes_per_task  # MT10: ten tasks
    waves = -(-episodes // stage.num_envs)
    evals = total // stage.eval_interval + 1
    eval_s = 1e-3 * evals * waves * stage.episode_length * (stack * act_ms + vector_step_ms)
    seconds = train_s + eval_s
    return {"hours": seconds / 3600, "train_hours": train_s / 3600, "eval_hours": eval_s / 3600,
            "env_steps_per_s": stack * total / seconds, "env_steps_per_seed": total}


def real_run(method: str, stack: int, env_steps: int, device_name: str, out: str,
             compile_mode: str | None, settings: tuple[str, ...] = ()) -> Figures:
    """``mtrl-mt10``'s full stage cut to ``env_steps`` a seed (its exploration, batch and
    evaluation kept), ``stack`` seeds stacked, through the real runner; the steady env
    steps/s from its last train lines (past exploration) and its wall time."""
    from pathlib import Path

    from taco_bench.cards.protocols import load_protocol
    from taco_bench.logs.lines import TrainLine
    from taco_bench.logs.metrics_file import read_lines
    from taco_bench.methods.registry import get_method
    from taco_bench.runner.protocol import RunRequest, run_dir_for, run_protocols
    from taco_bench.store.run_files import METRICS

    interval = env_steps  # one evaluation at the end, as the full budget's 200K have
    requests = [RunRequest(method=get_method(method), protocol=load_protocol("mtrl-mt10"),
                           budget="full", seed=seed, out=Path(out), device=device_name,
                           overrides=(f"total_env_steps={env_steps}",
                                      f"eval_interval={interval}",
                                      f"checkpoint_interval={interval}", *settings),
                           compile=compile_mode, stack=tuple(range(stack)) if stack > 1 else ())
                for seed in range(stack)]
    start = time.perf_counter()
    run_protocols(requests)
    wall = time.perf_counter() - start
    lines = read_lines(run_dir_for(requests[0]) / METRICS, TrainLine)
    steady = [line.env_steps_per_s for line in lines[1:]] or [lines[-1].env_steps_per_s]
    return {"method": method, "stack": stack, "env_steps_per_seed": env_steps,
            "wall_s": wall, "steady_env_steps_per_s": stack * statistics.median(steady),
            "compile": compile_mode}


def bench_accel(device_name: str, methods: list[str], stacks: list[int], modes: list[str],
                real_steps: int, real_stack: int, out: str,
                json_path: str | None = None, size: BenchSize = FULL) -> Figures:
    """Everything above, in one run, with the projections; prints one table. With
    ``json_path``, the figures so far are written there after every part (a run cut
    short by a time limit keeps what it measured). Only a ``FULL`` run's real speed is
    kept for the sweep's estimates."""
    import json

    import torch

    def save() -> None:
        if json_path:
            with open(json_path, "w") as handle:
                json.dump(figures, handle, indent=2)

    device = torch.device(device_name)
    figures: Figures = {"device": device_name, "torch": torch.__version__,
                               "gpu": torch.cuda.get_device_name() if device.type == "cuda"
                               else None, "updates": [], "vector_steps": [], "projections": []}
    # the cheap parts first: a run cut short by its time limit still projects its rows
    figures["act_and_store"] = bench_act_and_store("mtsac", device, size)
    parts = figures["act_and_store"]
    for stack in stacks:
        figures["vector_steps"].append(bench_vector_step(stack, size.vector_steps, size.prebuild))
        save()
    steps = {step["stack"]: step["vector_step_ms"] for step in figures["vector_steps"]}
    for method in methods:
        for stack in stacks:
            row = bench_updates(method, stack, modes, device, size)
            mode = fastest(row, modes)
            figures["updates"].append(row)
            figures["projections"].append({
                "method": method, "stack": stack, "mode": mode,
                **project_mtrl(row[f"{mode}_ms"], steps[stack], parts["act_ms"],
                               parts["store_ms"], stack)})
            print(_update_row(row, modes), flush=True)
            save()
    if real_steps:
        row = next(r for r in figures["updates"] if r["method"] == "mtsac"
                   and r["stack"] == real_stack)
        mode = fastest(row, modes)
        real = real_run("mtsac", real_stack, real_steps, device_name, out, MODES[mode],
                        size.settings)
        real["projected_env_steps_per_s"] = project_mtrl(
            row[f"{mode}_ms"], steps[real_stack], parts["act_ms"], parts["store_ms"],
            real_stack, real_steps)["env_steps_per_s"]
        figures["real_run"] = real
        if size == FULL:
            from taco_bench.store.atomic import atomic_write_text

            atomic_write_text(_speed_path(), json.dumps({
                "env_steps_per_s": real["steady_env_steps_per_s"], "device": device_name,
                "stack": real_stack, "method": "mtsac"}) + "\n")
    save()
    print(table(figures, modes), flush=True)
    return figures


def fastest(row: Figures, modes: list[str]) -> str:
    """The mode whose update was fastest in ``row`` (what a user would run)."""
    return min((m for m in modes if row.get(f"{m}_ms")), key=lambda m: row[f"{m}_ms"])


def _update_row(row: Figures, modes: list[str]) -> str:
    cells = [f"{m} {row[m + '_ms']:.2f} ms" if row.get(m + "_ms") else f"{m} n/a"
             for m in modes]
    return f"{row['method']} S={row['stack']}: " + ", ".join(cells)


def table(figures: Figures, modes: list[str]) -> str:
    """The figures as one markdown table, then the projections and the real run."""
    head = ["method", "S", *(f"{m} ms" for m in modes), "matmul ms",
            *(f"{m} / matmul rate" for m in modes)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in figures["updates"]:
        cells = [row["method"], str(row["stack"])]
        cells += [f"{row[m + '_ms']:.2f}" if row.get(m + "_ms") else "n/a" for m in modes]
        cells.append(f"{row['matmul_ms_same_shapes']:.2f}")
        cells += [f"{row[m + '_fraction_of_matmul_rate']:.2f}"
                  if row.get(m + "_fraction_of_matmul_rate") else "n/a" for m in modes]
        lines.append("| " + " | ".join(cells) + " |")
    parts = figures["act_and_store"]
    lines.append(f"\nact {parts['act_ms']:.3f} ms, replay store {parts['store_ms']:.3f} ms "
                 "(10 envs)")
    for step in figures["vector_steps"]:
        lines.append(f"vector step of {step['stack']} x 10 envs on {step['workers']} workers: "
                     f"{step['vector_step_ms']:.2f} ms ({step['env_steps_per_s']:.0f} env "
                     "steps/s)")
    for p in figures["projections"]:
        lines.append(f"projected mtrl-mt10 full ({p['env_steps_per_seed'] / 1e6:.0f}M env steps"
                     f" a seed), {p['method']} S={p['stack']} {p['mode']}: {p['hours']:.2f} h "
                     f"({p['env_steps_per_s']:.0f} env steps/s)")
    if "real_run" in figures:
        r = figures["real_run"]
        lines.append(f"real run: mtsac S={r['stack']}, {r['env_steps_per_seed']} env steps a "
                     f"seed: {r['steady_env_steps_per_s']:.0f} env steps/s steady "
                     f"(projected {r['projected_env_steps_per_s']:.0f}), {r['wall_s']:.0f} s "
                     "wall")
    return "\n".join(lines)


def bench_ratios(methods: list[str], device_name: str, rounds: int = 8,
                 size: BenchSize = FULL) -> Figures:
    """Per method, interleaved round by round on one device (a shared machine's speed
    drifts; medians of per-round ratios do not): the compiled update's time over the
    eager one's, and the throughput of 2 stacked seeds over two lone updates."""
    import torch

    device = torch.device(device_name)
    figures: Figures = {}
    for method in methods:
        _, _, eager = _learners(method, 1, device, size)
        _, compiled_agent, compiled = _learners(method, 1, device, size)
        compiled_agent.compile_update("reduce-overhead" if device.type == "cuda" else "default")
        _, _, stacked = _learners(method, 2, device, size)
        start = time.perf_counter()
        compiled()
        first = time.perf_counter() - start
        for update in (eager, compiled, stacked):
            _timed(update, device, 10)
        times: dict[str, list[float]] = {"eager": [], "compiled": [], "stacked": []}
        for _ in range(rounds):
            for name, update in (("eager", eager), ("compiled", compiled),
                                 ("stacked", stacked)):
                times[name].append(_timed(update, device, 5))
        figures[method] = {
            "eager_ms": 1e3 * statistics.median(times["eager"]),
            "compiled_ms": 1e3 * statistics.median(times["compiled"]),
            "stacked2_ms": 1e3 * statistics.median(times["stacked"]),
            "compiled_over_eager": statistics.median(
                c / e for c, e in zip(times["compiled"], times["eager"])),
            "stacked2_over_two_lone_throughput": statistics.median(
                2 * e / s for e, s in zip(times["eager"], times["stacked"])),
            "first_compiled_update_s": first, "rounds": rounds}
        print(method, figures[method], flush=True)
    return figures

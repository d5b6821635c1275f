"""An update's FLOP/s against torch's own matmul rate at the very same shapes."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import numpy as np

MATMULS = ("mm.default", "addmm.default", "bmm.default", "baddbmm.default")
WARMUP_UPDATES = 10


def capture_matmuls(fn: Callable[[], None]) -> list[tuple]:
    """Every matmul ``fn`` runs: (op, input shapes and strides, kwargs), in order."""
    import torch
    from torch.utils._python_dispatch import TorchDispatchMode

    calls: list[tuple] = []

    class Capture(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            if str(func).split("aten.")[-1] in MATMULS:
                spec = [(tuple(a.shape), tuple(a.stride()), a.dtype) if isinstance(
                    a, torch.Tensor) else a for a in args]
                calls.append((func, spec, dict(kwargs or {})))
            return func(*args, **(kwargs or {}))

    with Capture():
        fn()
    return calls


def replay_matmuls(calls: list[tuple], device) -> Callable[[], None]:
    """The same matmuls on fresh tensors of the same shapes and layouts."""
    import torch

    prepared = []
    for func, spec, kwargs in calls:
        args = [torch.empty_strided(s[0], s[1], dtype=s[2], device=device).normal_()
                if isinstance(s, tuple) and len(s) == 3 and isinstance(s[0], tuple) else s
                for s in spec]
        prepared.append((func, args, kwargs))

    def run() -> None:
        for func, args, kwargs in prepared:
            func(*args, **kwargs)

    return run


def bench_spec(num_tasks: int):
    """MT10's tasks (all 50 of Meta-World beyond 10), with their descriptions (CARE
    reads them), or numbered tasks where Meta-World has too few."""
    from taco_bench.cards.tasksets import load_task_set, metaworld_task_names
    from taco_bench.envs.task_set_env import ACTION_DIM, OBS_DIM
    from taco_bench.methods.base import TaskSpec
    from taco_bench.runner.agents import task_spec

    mt10 = load_task_set("mt10").tasks
    others = [t for t in metaworld_task_names() if t not in mt10]
    tasks = (*mt10, *others)[:num_tasks]
    if len(tasks) < num_tasks:
        return TaskSpec(OBS_DIM, ACTION_DIM, tuple(f"task{i}" for i in range(num_tasks)))
    return task_spec(tasks)


def _agent_and_batch(method: str, batch_size: int, width: int, num_tasks: int,
                     device, seed: int = 0, **config: object):
    """``method``'s agent at the given shapes, and one MT-style batch for it."""
    from taco_bench.envs.task_set_env import ACTION_DIM, OBS_DIM
    from taco_bench.loop.allocator import keep_freed_memory
    from taco_bench.loop.batch_layout import make_layout
    from taco_bench.loop.replay import ReplayBuffer
    from taco_bench.methods.registry import get_method
    from taco_bench.runner.agents import build_agent

    keep_freed_memory()  # as the runner does
    card = get_method(method).card()
    depth = len(card.config.hidden_sizes)  # the card's own depth (Soft-Module's base: 2)
    card = card.with_config(
        {"batch_size": batch_size, "hidden_sizes": (width,) * depth, **config}, "bench")
    spec = bench_spec(num_tasks)
    agent = build_agent(card, spec, device, seed)
    replay = ReplayBuffer(20_000, OBS_DIM, ACTION_DIM, num_tasks, device, seed)
    rng = np.random.default_rng(seed)
    for _ in range(200):
        replay.add(rng.normal(size=(100, OBS_DIM)), rng.uniform(-1, 1, (100, ACTION_DIM)),
                   rng.normal(size=100), rng.normal(size=(100, OBS_DIM)), np.zeros(100),
                   rng.integers(0, num_tasks, 100))
    return agent, replay.sample(make_layout(np.ones(num_tasks), batch_size))


def update_flops(method: str, batch_size: int, width: int, num_tasks: int) -> int:
    """FLOPs of one gradient step of ``method`` (torch's FlopCounterMode: matmuls, convs
    and attention; elementwise work is not counted)."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    agent, batch = _agent_and_batch(method, batch_size, width, num_tasks, torch.device("cpu"))
    counter = FlopCounterMode(display=False)
    with counter:
        agent.update(batch)
    return counter.get_total_flops()


def cost_over_reference(method: str, reference: str, rounds: int, batch_size: int,
                        width: int, num_tasks: int = 10) -> dict:
    """``method``'s update against ``reference``'s: its FLOPs over the reference's, its
    time over the reference's (interleaved, :func:`bench_update_ratio`), and the
    efficiency, FLOP ratio / time ratio: 1.0 turns the extra arithmetic into time at the
    reference's rate, below 1 the method spends time the FLOPs do not explain."""
    flop_ratio = (update_flops(method, batch_size, width, num_tasks)
                  / update_flops(reference, batch_size, width, num_tasks))
    time_ratio = bench_update_ratio(method, reference, rounds, batch_size, width,
                                    num_tasks)["ratio"]
    return {"method": method, "reference": reference, "flop_ratio": flop_ratio,
            "time_ratio": time_ratio, "efficiency": flop_ratio / time_ratio}


def matmul_peak_gflops(device, size: int, rounds: int) -> float:
    """This machine's float32 matmul rate, GFLOP/s: a ``size`` x ``size`` product on
    torch's threads as they are set (the update's), the median of ``rounds`` timed
    rounds. The physical ceiling that an update's achieved rate is a fraction of."""
    import torch

    a, b = (torch.randn(size, size, device=device) for _ in range(2))
    rounds_s = []
    for _ in range(rounds + 1):  # the first round warms the allocator and the threads
        if device.type == "cuda":
            torch.cuda.synchronize()
        start = time.perf_counter()
        for _ in range(3):
            a @ b
        if device.type == "cuda":
            torch.cuda.synchronize()
        rounds_s.append((time.perf_counter() - start) / 3)
    return 2 * size**3 / statistics.median(rounds_s[1:]) / 1e9


def bench_update(method: str, batch_size: int, width: int, num_tasks: int, rounds: int,
                 device_name: str = "cpu", peak_matmul_size: int = 2048,
                 **config: object) -> dict:
    """One gradient step of ``method`` against torch's matmul rate at the same shapes,
    and against this machine's float32 matmul peak (:func:`matmul_peak_gflops`)."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    device = torch.device(device_name)
    agent, batch = _agent_and_batch(method, batch_size, width, num_tasks, device, **config)

    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize()

    def update() -> None:
        agent.update(batch)

    counter = FlopCounterMode(display=False)
    with counter:
        update()
    flops = counter.get_total_flops()
    replay_fn = replay_matmuls(capture_matmuls(update), device)

    def timed(fn, n: int) -> float:
        fn()
        sync()
        start = time.perf_counter()
        for _ in range(n):
            fn()
        sync()
        return (time.perf_counter() - start) / n

    # Steady state: the first updates of a process still grow its heap (page faults
    # on thousands of fresh pages in each of the first few, measured), which made
    # whichever method a run measured first look 0.06-0.08 slower against its matmuls.
    timed(update, WARMUP_UPDATES)
    timed(replay_fn, WARMUP_UPDATES)
    update_s, matmul_s = [], []
    for _ in range(rounds):
        update_s.append(timed(update, 5))
        matmul_s.append(timed(replay_fn, 5))
    ratios = [m / u for m, u in zip(matmul_s, update_s)]
    peak = matmul_peak_gflops(device, peak_matmul_size, rounds)
    achieved = flops / statistics.median(update_s) / 1e9
    return {
        "method": method, "batch_size": batch_size, "width": width, "num_tasks": num_tasks,
        "device": device_name, "threads": torch.get_num_threads(),
        "update_ms": 1e3 * statistics.median(update_s),
        "gflop_per_update": flops / 1e9,
        "update_gflops": achieved,
        "matmul_gflops_same_shapes": flops / statistics.median(matmul_s) / 1e9,
        "fraction_of_matmul_rate": statistics.median(ratios),
        "peak_matmul_gflops": peak,
        "peak_matmul_size": peak_matmul_size,
        "fraction_of_peak": achieved / peak,
    }


def bench_update_ratio(method: str, reference: str, rounds: int, batch_size: int = 1280,
                       width: int = 400, num_tasks: int = 10) -> dict:
    """Time of one ``method`` update over one ``reference`` update, interleaved round by
    round on the same batch (this machine is noisy; medians of per-round ratios)."""
    import torch

    agents = {}
    for name in (method, reference):
        agents[name], batch = _agent_and_batch(name, batch_size, width, num_tasks,
                                               torch.device("cpu"))

    def timed(agent, n: int = 3) -> float:
        start = time.perf_counter()
        for _ in range(n):
            agent.update(batch)
        return (time.perf_counter() - start) / n

    for agent in agents.values():
        timed(agent, 2)
    times: dict[str, list[float]] = {name: [] for name in agents}
    for _ in range(rounds):
        for name, agent in agents.items():
            times[name].append(timed(agent))
    ratios = [a / b for a, b in zip(times[method], times[reference])]
    return {"method": method, "reference": reference,
            **{f"{name}_update_ms": 1e3 * statistics.median(t) for name, t in times.items()},
            "ratio": statistics.median(ratios), "ratios": ratios}

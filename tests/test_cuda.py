"""The CUDA path (``pytest -m cuda``; skipped on a machine without a GPU): the compiled
and the graph-replayed update give the eager losses, an update never waits for the
host, and a stacked run on the GPU resumes. scripts/device_check.sh runs these."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from taco_bench.logs.metrics_file import read_metrics
from taco_bench.loop.batch_layout import make_layout
from taco_bench.loop.replay import ReplayBuffer
from taco_bench.methods.registry import get_method
from taco_bench.runner.agents import build_agent, task_spec
from taco_bench.store.checkpoint import load_checkpoint

pytestmark = [pytest.mark.cuda, pytest.mark.skipif(not torch.cuda.is_available(),
                                                   reason="needs a CUDA device")]
MT10 = ("reach", "push", "pick-place", "door-open", "drawer-open", "drawer-close",
        "button-press-topdown", "peg-insert-side", "window-open", "window-close")
# TF32 is off by default for matmuls; compiled kernels reorder float32 sums: 1e-4
# relative after a few updates leaves room for that and catches any real error.
RTOL, ATOL = 1e-4, 1e-5


def agents_and_replays(method: str, seeds, device):
    card = get_method(method).card().with_config(
        {"batch_size": 1280, "hidden_sizes": [400, 400, 400]}, "cuda test")
    spec = task_spec(MT10)
    agents = [build_agent(card, spec, device, seed) for seed in seeds]
    replays = []
    for seed in seeds:
        replay = ReplayBuffer(20_000, 39, 4, 10, device, seed)
        rng = np.random.default_rng(seed)
        for _ in range(20):
            replay.add(rng.normal(size=(100, 39)), rng.uniform(-1, 1, (100, 4)),
                       rng.normal(size=100), rng.normal(size=(100, 39)), np.zeros(100),
                       rng.integers(0, 10, 100))
        replays.append(replay)
    return card, agents, replays, make_layout(np.ones(10), card.config.batch_size)


@pytest.mark.parametrize("method", ["mtsac", "mhsac", "paco", "taco-online"])
@pytest.mark.parametrize("mode", ["default", "reduce-overhead"])
def test_compiled_and_graph_updates_give_the_eager_losses_on_the_gpu(method, mode):
    device = torch.device("cuda")
    _, (eager, compiled), replays, layout = agents_and_replays(method, (0, 0), device)
    assert compiled.compile_update(mode)
    for _ in range(6):
        batch = replays[0].sample(layout)
        a, b = eager.update(batch), compiled.update(batch)
        for key in a:
            torch.testing.assert_close(b[key].clone(), a[key], rtol=RTOL, atol=ATOL)


@pytest.mark.parametrize("mode", [None, "reduce-overhead"])
def test_a_stacked_update_gives_the_lone_losses_on_the_gpu(mode):
    device = torch.device("cuda")
    _, lone, replays, layout = agents_and_replays("mtsac", (0, 1), device)
    _, stacked, _, _ = agents_and_replays("mtsac", (0, 1), device)
    learner = type(stacked[0]).stack(stacked)
    if mode is not None:
        learner.compile_update(mode)
    for _ in range(4):
        batches = [replay.sample(layout) for replay in replays]
        expected = [agent.update(batch) for agent, batch in zip(lone, batches)]
        got = learner.update(batches, [True, True])
        for mine, theirs in zip(got, expected):
            for key in theirs:
                torch.testing.assert_close(mine[key].clone(), theirs[key], rtol=RTOL,
                                           atol=ATOL)


@pytest.mark.parametrize("method", ["mtsac", "mhsac", "paco"])
def test_an_update_never_waits_for_the_host(method):
    """Sampling and the whole update under CUDA's sync debug mode: any copy to the host
    or data-dependent shape would raise."""
    device = torch.device("cuda")
    _, (agent,), (replay,), layout = agents_and_replays(method, (0,), device)
    agent.update(replay.sample(layout))  # optimiser state and caches are created here
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        for _ in range(3):
            agent.update(replay.sample(layout))
    finally:
        torch.cuda.set_sync_debug_mode("default")


def test_a_stacked_cuda_run_resumes(tmp_path):
    common = ["--method", "mtsac", "--protocol", "mtrl", "--budget", "smoke", "--seeds",
              "0-1", "--stack", "--device", "cuda", "--set", "total_env_steps=1200",
              "--set", "checkpoint_interval=80", "--set", "eval_interval=400"]
    cli = [sys.executable, "-m", "taco_bench.evaluate", *common]
    victim = subprocess.Popen([*cli, "--out", str(tmp_path)], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, start_new_session=True)
    seed_dirs = [tmp_path / "mtrl-mt10" / "mtsac" / "smoke" / f"seed-{s}" for s in (0, 1)]
    deadline = time.time() + 240
    while time.time() < deadline:
        checkpoint = seed_dirs[1] / "checkpoint.pt"
        if checkpoint.exists() and load_checkpoint(checkpoint)["vstep"] >= 80:
            break
        time.sleep(0.2)
    os.killpg(victim.pid, signal.SIGKILL)
    victim.wait()
    resumed = subprocess.run([sys.executable, "-m", "taco_bench.evaluate", "--resume",
                              str(seed_dirs[0])], capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    for folder in seed_dirs:
        evals = [line["env_steps"] for line in read_metrics(folder / "metrics.jsonl", "eval")]
        assert evals == [0, 400, 800, 1200]
        assert load_checkpoint(folder / "checkpoint.pt")["finished"]

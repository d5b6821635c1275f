"""pytest-benchmark timings of the hot paths. Benchmarks, not tests: nothing here
asserts a speed. Skipped in the test suite (--benchmark-skip); ``nox -s bench`` runs
them with ``--benchmark-only``, next to the ratio figures of ``python -m taco_bench.bench``.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from taco_bench.loop.batch_layout import make_layout
from taco_bench.loop.replay import ReplayBuffer
from taco_bench.methods.base import TaskSpec
from taco_bench.methods.registry import get_method

pytestmark = pytest.mark.benchmark
SPEC = TaskSpec(39, 4, tuple(f"task{i}" for i in range(10)))


@pytest.fixture(scope="module")
def replay():
    buffer = ReplayBuffer(100_000, 39, 4, 10, torch.device("cpu"), seed=0)
    rng = np.random.default_rng(0)
    for _ in range(100):
        buffer.add(rng.normal(size=(500, 39)), rng.uniform(-1, 1, (500, 4)),
                   rng.normal(size=500), rng.normal(size=(500, 39)), np.zeros(500),
                   rng.integers(0, 10, 500))
    return buffer


def test_env_step(benchmark):
    env = gym.make("TaCoBench/reach-v0")
    env.reset(seed=0)
    action = np.zeros(4, dtype=np.float32)

    def step():
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()

    benchmark(step)


def test_replay_sample_mt10_batch(benchmark, replay):
    layout = make_layout(np.ones(10), 1280)
    benchmark(replay.sample, layout)


@pytest.mark.parametrize("method", ["mtsac", "mhsac", "paco"])
def test_update_at_the_papers_shapes(benchmark, replay, method):
    entry = get_method(method)
    agent = entry.load()(entry.card().config, SPEC, torch.device("cpu"), 0)
    batch = replay.sample(make_layout(np.ones(10), 1280))
    benchmark.pedantic(agent.update, args=(batch,), rounds=5, warmup_rounds=1)


def test_act_ten_envs(benchmark):
    entry = get_method("paco")
    agent = entry.load()(entry.card().config, SPEC, torch.device("cpu"), 0)
    obs, tasks = torch.randn(10, 39), torch.arange(10)
    benchmark(agent.act, obs, tasks, False)

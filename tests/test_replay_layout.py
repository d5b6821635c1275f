"""Replay buffer (FIFO over tasks, per-task sampling) and task-grouped batch layouts."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from taco_bench.loop.batch_layout import make_layout
from taco_bench.loop.replay import FIELDS, ReplayBuffer
from taco_bench.store.checkpoint import load_checkpoint, save_checkpoint


def fill(buffer, tasks, start=0):
    """Add transitions whose observation encodes (serial number, task)."""
    n = len(tasks)
    serial = np.arange(start, start + n, dtype=np.float64)
    obs = np.stack([serial, np.asarray(tasks, dtype=np.float64)], axis=1)
    buffer.add(obs, np.zeros((n, 1)), serial, obs, np.zeros(n), np.asarray(tasks))
    return start + n


@settings(max_examples=40, deadline=None)
@given(capacity=st.integers(1, 30), tasks=st.lists(st.integers(0, 2), min_size=1, max_size=90),
       chunk=st.integers(1, 5))
def test_fifo_eviction_keeps_per_task_queues_exact(capacity, tasks, chunk):
    buffer = ReplayBuffer(capacity, 2, 1, 3, torch.device("cpu"), seed=0)
    serial = 0
    for i in range(0, len(tasks), chunk):
        serial = fill(buffer, tasks[i:i + chunk], serial)
    kept = list(range(max(0, len(tasks) - capacity), len(tasks)))  # the newest transitions
    assert len(buffer) == len(kept)
    for task in range(3):
        expected = [s for s in kept if tasks[s] == task]
        assert buffer.count[task] == len(expected)
        queue = [buffer.queue[task, (buffer.head[task] + k) % capacity]
                 for k in range(buffer.count[task])]
        assert [int(buffer.obs[q, 0]) for q in queue] == expected  # oldest first


def test_torch_write_path_stores_what_the_numpy_one_does():
    """CPU buffers write through numpy views; other devices through torch indexing.
    Both must store the same values, across the ring's wrap-around too."""
    rng = np.random.default_rng(0)
    buffers = [ReplayBuffer(7, 3, 2, 3, torch.device("cpu"), seed=0) for _ in range(2)]
    buffers[1]._host_views = None  # the path a CUDA buffer takes
    for _ in range(5):  # 5 x 3 transitions into 7 slots: wraps twice
        batch = (rng.normal(size=(3, 3)), rng.uniform(-1, 1, (3, 2)), rng.normal(size=3),
                 rng.normal(size=(3, 3)), rng.integers(0, 2, 3).astype(bool),
                 rng.integers(0, 3, 3))
        for buffer in buffers:
            buffer.add(*batch)
    for name in FIELDS:
        assert torch.equal(getattr(buffers[0], name), getattr(buffers[1], name)), name
    assert np.array_equal(buffers[0].queue, buffers[1].queue)


def test_samples_come_from_the_requested_task_uniformly():
    buffer = ReplayBuffer(1000, 2, 1, 3, torch.device("cpu"), seed=1)
    rng = np.random.default_rng(0)
    fill(buffer, rng.integers(0, 3, 1500))
    layout = make_layout([0.5, 0.25, 0.25], 400)
    batch = buffer.sample(layout)
    assert batch.obs.shape == (layout.num_chunks, layout.chunk_size, 2)
    for k, task in enumerate(layout.chunk_task):
        assert torch.all(batch.obs[k, :, 1] == task)
        assert batch.chunk_task[k] == task
    serials = batch.obs[..., 0].flatten()
    assert serials.min() >= 500  # only what the buffer still holds


def test_a_task_without_data_gives_filler_chunks():
    buffer = ReplayBuffer(100, 2, 1, 3, torch.device("cpu"), seed=0)
    fill(buffer, [0, 0, 1])
    batch = buffer.sample(make_layout([1, 1, 1], 30))
    assert batch.chunk_valid.tolist() == [1.0, 1.0, 0.0]


def test_replay_state_round_trip():
    buffer = ReplayBuffer(50, 2, 1, 3, torch.device("cpu"), seed=3)
    fill(buffer, np.random.default_rng(1).integers(0, 3, 80))
    copy = ReplayBuffer(50, 2, 1, 3, torch.device("cpu"), seed=99)
    copy.load_state_dict(buffer.state_dict())
    layout = make_layout([1, 1, 1], 12)
    a, b = buffer.sample(layout), copy.sample(layout)
    assert torch.equal(a.obs, b.obs) and torch.equal(a.reward, b.reward)


def test_a_checkpoint_holds_only_the_replays_filled_rows(tmp_path):
    """A checkpoint early in a run must not carry the whole empty buffer: the replay's
    state holds views of its filled rows, and torch.save writes a view's whole storage
    unless the checkpoint writer compacts it."""
    buffer = ReplayBuffer(10_000, 2, 1, 3, torch.device("cpu"), seed=0)
    fill(buffer, [0, 1, 2, 0, 1])
    save_checkpoint(tmp_path / "ckpt", {"replay": buffer.state_dict()})
    state = load_checkpoint(tmp_path / "ckpt")["replay"]
    for name, width in (("obs", 2), ("next_obs", 2), ("action", 1), ("reward", 1)):
        assert state[name].untyped_storage().nbytes() == 5 * width * 4, name
    assert torch.equal(state["obs"], buffer.obs[:5])
    state["obs"][:] = -1.0  # a copy: the buffer itself is untouched
    assert buffer.obs[0, 0].item() == 0.0


def test_uniform_layout_is_one_chunk_per_task():
    layout = make_layout([1.0] * 10, 1280)
    assert layout.chunk_task == tuple(range(10)) and layout.chunk_size == 128
    assert layout.task_counts(10).tolist() == [128] * 10


def test_tacos_distribution_is_exact_with_13_chunks():
    weights = np.array([1, 1, 2, 1, 2, 1, 1, 2, 1, 1], dtype=float)  # 2/13 for three tasks
    layout = make_layout(weights, 1280)
    assert layout.num_chunks == 13
    np.testing.assert_allclose(layout.task_counts(10) / layout.batch_size, weights / 13)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(0.01, 1.0), min_size=1, max_size=12), st.integers(64, 2048))
def test_layouts_follow_any_distribution(weights, batch_size):
    p = np.asarray(weights) / np.sum(weights)
    layout = make_layout(p, batch_size)
    counts = layout.task_counts(len(p))
    chunks = layout.num_chunks
    assert layout.batch_size <= batch_size and layout.batch_size > batch_size - chunks
    assert np.all(counts > 0)  # every task with p > 0 gets at least a chunk
    # within a chunk of P, plus a chunk for each task too rare to deserve one
    rare = int((p < 1.0 / chunks).sum())
    assert np.abs(counts / counts.sum() - p).max() <= (1 + rare) / chunks + 1e-9


def test_layout_refuses_bad_input():
    with pytest.raises(ValueError, match="non-negative"):
        make_layout([1.0, -1.0], 100)
    with pytest.raises(ValueError, match="smaller than"):
        make_layout([1.0] * 10, 5)


@settings(max_examples=25, deadline=None)
@given(capacity=st.integers(1, 30), tasks=st.lists(st.integers(0, 2), min_size=1, max_size=90),
       chunk=st.integers(1, 5))
def test_the_device_sampler_draws_only_what_each_task_holds(capacity, tasks, chunk):
    """The sampler an accelerator uses (run here on CPU tensors): its mirrored queues
    follow the host's through FIFO eviction, and every sampled row is one the buffer
    still holds, of the chunk's task; tasks with no data give filler chunks."""
    buffer = ReplayBuffer(capacity, 2, 1, 3, torch.device("cpu"), seed=0, sampler="device")
    serial = 0
    for i in range(0, len(tasks), chunk):
        serial = fill(buffer, tasks[i:i + chunk], serial)
    assert np.array_equal(buffer._queue_dev.numpy(), buffer.queue)
    kept = set(range(max(0, len(tasks) - capacity), len(tasks)))
    layout = make_layout([1, 1, 1], 30)
    batch = buffer.sample(layout)
    for k, task in enumerate(layout.chunk_task):
        held = buffer.count[task] > 0
        assert batch.chunk_valid[k].item() == float(held)
        if held:
            assert torch.all(batch.obs[k, :, 1] == task)
            assert set(batch.obs[k, :, 0].long().tolist()) <= kept


def test_the_device_sampler_resumes_its_stream_from_a_checkpoint(tmp_path):
    make = lambda: ReplayBuffer(50, 2, 1, 3, torch.device("cpu"), seed=3, sampler="device")  # noqa: E731
    buffer = make()
    fill(buffer, np.random.default_rng(0).integers(0, 3, 80))
    layout = make_layout([1, 1, 1], 12)
    buffer.sample(layout)
    save_checkpoint(tmp_path / "r.pt", {"replay": buffer.state_dict()})
    resumed = make()
    resumed.load_state_dict(load_checkpoint(tmp_path / "r.pt")["replay"])
    assert torch.equal(buffer.sample(layout).obs, resumed.sample(layout).obs)

"""A preallocated FIFO replay buffer that samples task-grouped batches.

One buffer for all tasks (capacity 1e6 in the paper: the oldest transition goes
first, whatever its task), plus a FIFO of positions per task so that a batch can
take a fixed number of samples from each task, uniformly within the task. Because
eviction is FIFO overall, the oldest position of the evicted transition's task is
always the one evicted, and the per-task queues stay in step with the buffer.

Sampling runs where the buffer lives. On the CPU (``sampler="host"``) numpy draws
each chunk's offsets, as it always has (the CPU numbers of every run rest on it). On
an accelerator (``sampler="device"``, the default there) the per-task queues are
mirrored on the device and a device generator draws all offsets in one kernel, so
that an update never waits for the host: no index array crosses to the device.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch

from taco_bench.loop.batch_layout import BatchLayout
from taco_bench.methods.base import Batch
from taco_bench.store.checkpoint import State

# The per-transition stores, in the order ``ReplayBuffer.add`` takes them.
FIELDS = ("obs", "action", "reward", "next_obs", "terminated")


Sampler = Literal["host", "device"]


class ReplayBuffer:
    def __init__(self, capacity: int, obs_dim: int, action_dim: int, num_tasks: int,
                 device: torch.device, seed: int, sampler: Sampler | None = None):
        if capacity <= 0:
            raise ValueError(f"replay capacity must be positive, got {capacity}")
        self.capacity, self.num_tasks, self.device = capacity, num_tasks, device
        f32 = {"dtype": torch.float32, "device": device}
        self.obs = torch.zeros(capacity, obs_dim, **f32)
        self.next_obs = torch.zeros(capacity, obs_dim, **f32)
        self.action = torch.zeros(capacity, action_dim, **f32)
        self.reward = torch.zeros(capacity, **f32)
        self.terminated = torch.zeros(capacity, **f32)
        # On the CPU the stores are written through numpy views of the same memory: a
        # numpy slice assignment (dtype conversion included) costs 0.5 us where the
        # torch one costs 5 us, five times a vector step.
        self._host_views = ([t.numpy() for t in self._stores()] if device.type == "cpu"
                            else None)
        self.task_of = np.full(capacity, -1, dtype=np.int64)
        self.queue = np.zeros((num_tasks, capacity), dtype=np.int32)  # positions per task
        self.head = np.zeros(num_tasks, dtype=np.int64)
        self.count = np.zeros(num_tasks, dtype=np.int64)
        self.pos = 0
        self.size = 0
        self.rng = np.random.default_rng(seed)
        self.sampler: Sampler = sampler or ("host" if device.type == "cpu" else "device")
        if self.sampler == "device":
            long = {"dtype": torch.long, "device": device}
            # int32 as on the host: num_tasks x capacity entries (MT50, 1e6: 200 MB)
            self._queue_dev = torch.zeros(num_tasks, capacity, dtype=torch.int32, device=device)
            self._head_dev = torch.zeros(num_tasks, **long)
            self._count_dev = torch.zeros(num_tasks, **long)
            self.generator = torch.Generator(device=device).manual_seed(seed)
        self._chunk_tasks: dict[tuple[int, ...], torch.Tensor] = {}  # layout -> [C] on device

    def __len__(self) -> int:
        return self.size

    def _stores(self) -> list[torch.Tensor]:
        return [getattr(self, name) for name in FIELDS]

    def add(self, obs: np.ndarray, action: np.ndarray, reward: np.ndarray,
            next_obs: np.ndarray, terminated: np.ndarray, task: np.ndarray) -> None:
        """Append one transition per env; ``next_obs`` is the real next observation
        (the final one for an episode that just ended, not the reset)."""
        task = np.asarray(task, dtype=np.int64)
        fields = (obs, action, reward, next_obs, terminated)
        # A batch larger than the buffer (tiny test buffers only) goes in as slices
        # that each fit, so that the positions of one slice are distinct.
        for begin in range(0, len(task), self.capacity):
            end = begin + self.capacity
            self._add_distinct(task[begin:end], [np.asarray(f)[begin:end] for f in fields])

    def _add_distinct(self, task: np.ndarray, fields: list[np.ndarray]) -> None:
        """``add`` for at most ``capacity`` transitions, with array ops only: the loop
        stores every vector step, on the parent's core, while the env workers step."""
        n = len(task)
        positions = (self.pos + np.arange(n)) % self.capacity
        # Full: each overwritten transition is its task's oldest (FIFO overall). An
        # eviction moves its task's head and count, never its tail (head + count), so
        # evictions and appends commute within a batch of distinct positions.
        old = self.task_of[positions]
        old = old[old >= 0]
        np.add.at(self.head, old, 1)
        self.head %= self.capacity
        np.subtract.at(self.count, old, 1)
        # Appends: the k-th transition of task t in this batch goes k places past t's tail.
        order = np.argsort(task, kind="stable")
        ranks = np.empty(n, dtype=np.int64)
        ranks[order] = np.arange(n) - np.searchsorted(task[order], task[order], side="left")
        slots = (self.head[task] + self.count[task] + ranks) % self.capacity
        self.queue[task, slots] = positions
        np.add.at(self.count, task, 1)
        if self.sampler == "device":
            self._mirror_queues(task, slots, positions)
        self.task_of[positions] = task
        rows = slice(self.pos, self.pos + n) if self.pos + n <= self.capacity else positions
        if self._host_views is not None:
            for array, values in zip(self._host_views, fields):
                array[rows] = values
        else:
            index = rows if isinstance(rows, slice) else torch.as_tensor(rows, device=self.device)
            for store, values in zip(self._stores(), fields):
                store[index] = torch.as_tensor(values, dtype=torch.float32).to(
                    self.device, non_blocking=True)
        self.pos = int((self.pos + n) % self.capacity)
        self.size = min(self.size + n, self.capacity)

    def _mirror_queues(self, task: np.ndarray, slots: np.ndarray, positions: np.ndarray
                       ) -> None:
        """Copy this add's queue entries, heads and counts to the device sampler's
        mirror (a few small host-to-device copies, on the loop's store, not in an update)."""
        dev = self.device
        self._queue_dev[torch.as_tensor(task, device=dev), torch.as_tensor(slots, device=dev)] = (
            torch.as_tensor(positions, dtype=torch.int32, device=dev))
        self._head_dev.copy_(torch.from_numpy(self.head))
        self._count_dev.copy_(torch.from_numpy(self.count))

    def _device_chunk_task(self, layout: BatchLayout) -> torch.Tensor:
        cached = self._chunk_tasks.get(layout.chunk_task)
        if cached is None:
            cached = torch.as_tensor(layout.chunk_task, dtype=torch.long, device=self.device)
            self._chunk_tasks[layout.chunk_task] = cached
        return cached

    def sample(self, layout: BatchLayout) -> Batch:
        """``layout.num_chunks`` chunks of ``layout.chunk_size`` transitions, chunk k
        drawn uniformly from task ``layout.chunk_task[k]`` (with replacement); a task
        with no data yet gives a filler chunk (``chunk_valid`` 0)."""
        if self.sampler == "device":
            return self._sample_on_device(layout)
        c = layout.chunk_size
        chunk_task = np.asarray(layout.chunk_task, dtype=np.int64)
        indices = np.zeros((layout.num_chunks, c), dtype=np.int64)
        valid = np.ones(layout.num_chunks, dtype=np.float32)
        for k, t in enumerate(chunk_task):
            if self.count[t] == 0:
                valid[k] = 0.0  # rows stay at position 0; their losses are zeroed
                continue
            offsets = self.rng.integers(0, self.count[t], size=c)
            indices[k] = self.queue[t, (self.head[t] + offsets) % self.capacity]
        index = torch.as_tensor(indices.reshape(-1), device=self.device)
        return self._gather(index, layout, torch.as_tensor(chunk_task, device=self.device),
                            torch.as_tensor(valid, device=self.device))

    def _sample_on_device(self, layout: BatchLayout) -> Batch:
        chunk_task = self._device_chunk_task(layout)
        counts = self._count_dev[chunk_task]  # [C]
        # floor(U * n) for U in [0, 1): uniform over a task's n transitions (0 when n = 0)
        draws = torch.rand((layout.num_chunks, layout.chunk_size), generator=self.generator,
                           device=self.device)
        offsets = (draws * counts.unsqueeze(1)).long()
        # float32 rounding must never give n itself (it cannot below 2^24 rows; be sure)
        offsets = torch.minimum(offsets, (counts - 1).clamp_min(0).unsqueeze(1))
        slots = (self._head_dev[chunk_task].unsqueeze(1) + offsets) % self.capacity
        index = self._queue_dev[chunk_task.unsqueeze(1), slots].reshape(-1).long()
        return self._gather(index, layout, chunk_task, (counts > 0).float())

    def _gather(self, index: torch.Tensor, layout: BatchLayout, chunk_task: torch.Tensor,
                valid: torch.Tensor) -> Batch:
        shape = (layout.num_chunks, layout.chunk_size)
        return Batch(
            obs=self.obs[index].view(*shape, -1),
            action=self.action[index].view(*shape, -1),
            reward=self.reward[index].view(shape),
            next_obs=self.next_obs[index].view(*shape, -1),
            terminated=self.terminated[index].view(shape),
            chunk_task=chunk_task,
            chunk_valid=valid,
        )

    # -- checkpoints: tensors and plain Python only (torch.load(weights_only=True)) ---
    def state_dict(self) -> State:
        n = self.size
        return {
            "capacity": self.capacity,
            **{name: getattr(self, name)[:n].cpu() for name in FIELDS},
            "task_of": torch.from_numpy(self.task_of[:n].copy()),
            "queue": torch.from_numpy(self.queue.copy()),
            "head": torch.from_numpy(self.head.copy()),
            "count": torch.from_numpy(self.count.copy()),
            "pos": self.pos, "size": self.size,
            "rng": self.rng.bit_generator.state,
            **({"device_rng": self.generator.get_state()} if self.sampler == "device" else {}),
        }

    def load_state_dict(self, state: State) -> None:
        if state["capacity"] != self.capacity:
            raise ValueError(f"checkpoint replay capacity {state['capacity']} differs from "
                             f"this run's {self.capacity}")
        n = state["size"]
        for name in FIELDS:
            getattr(self, name)[:n] = state[name].to(self.device)
        self.task_of[:n] = state["task_of"].numpy()
        self.queue[:] = state["queue"].numpy()
        self.head[:] = state["head"].numpy()
        self.count[:] = state["count"].numpy()
        self.pos, self.size = state["pos"], n
        self.rng.bit_generator.state = state["rng"]
        if self.sampler == "device":
            self._queue_dev.copy_(torch.from_numpy(self.queue))
            self._head_dev.copy_(torch.from_numpy(self.head))
            self._count_dev.copy_(torch.from_numpy(self.count))
            if "device_rng" in state:  # absent in a checkpoint of a host-sampled buffer
                self.generator.set_state(state["device_rng"])

"""Static task-grouped batch layouts that follow a task distribution P.

A batch is ``C`` chunks of ``c`` samples, each chunk from one task; task tau gets
``m_tau`` chunks with ``m_tau / C`` close to ``p_tau``. Uniform P over T tasks is
``C = T`` (one chunk per task, exact); TaCo's P (three tasks at 2/13, seven at
1/13) is ``C = 13``, exact again. Shapes depend only on P and the batch size, so a
compiled update sees the same shapes at every step.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

TOLERANCE = 1e-3  # accept the first chunk count that represents P this closely


@dataclass(frozen=True)
class BatchLayout:
    chunk_task: tuple[int, ...]  # [C] the task of each chunk, grouped by task
    chunk_size: int  # c

    @property
    def num_chunks(self) -> int:
        return len(self.chunk_task)

    @property
    def batch_size(self) -> int:
        return self.num_chunks * self.chunk_size

    def task_counts(self, num_tasks: int) -> np.ndarray:
        """[num_tasks] samples per task in every batch."""
        return np.bincount(self.chunk_task, minlength=num_tasks) * self.chunk_size


def _round_to(total: int, probs: np.ndarray) -> np.ndarray:
    """Largest-remainder rounding of ``total * probs``; every p > 0 gets at least 1."""
    exact = total * probs
    counts = np.floor(exact).astype(int)
    counts[(probs > 0) & (counts == 0)] = 1
    while counts.sum() < total:
        counts[np.argmax(exact - counts)] += 1
    while counts.sum() > total:
        candidates = np.where(counts > 1, counts - exact, -np.inf)
        counts[np.argmax(candidates)] -= 1
    return counts


def make_layout(probs: Sequence[float], batch_size: int, max_chunks: int | None = None
                ) -> BatchLayout:
    """The layout of ``batch_size`` samples that follows ``probs`` most closely.

    Tries ``C = T, T+1, ..., max_chunks`` and keeps the first that matches P within
    ``TOLERANCE``, else the best. The default ``max_chunks`` is ``8 T``, but no chunk
    smaller than 8 samples: more chunks follow a skewed P more closely, and cost a
    composition each in compositional networks.
    """
    p = np.asarray(probs, dtype=np.float64)
    if p.ndim != 1 or len(p) == 0 or np.any(p < 0) or p.sum() <= 0:
        raise ValueError("a task distribution needs non-negative weights, not all 0, got "
                         + ", ".join(str(x) for x in np.ravel(p)))
    p = p / p.sum()
    active = int((p > 0).sum())
    if batch_size < active:
        raise ValueError(f"batch_size {batch_size} is smaller than the {active} tasks it serves")
    upper = min(max_chunks or max(len(p), min(8 * len(p), batch_size // 8)), batch_size)
    best: tuple[float, np.ndarray] | None = None
    for chunks in range(active, max(upper, active) + 1):
        counts = _round_to(chunks, p)
        error = float(np.abs(counts / chunks - p).max())
        if best is None or error < best[0] - 1e-12:
            best = (error, counts)
        if error <= TOLERANCE:
            break
    assert best is not None
    counts = best[1]
    chunk_task = tuple(int(t) for t in np.repeat(np.arange(len(p)), counts))
    return BatchLayout(chunk_task=chunk_task, chunk_size=batch_size // len(chunk_task))


def probs_over_agent_tasks(env_probs: Sequence[float] | None, task_indices: Sequence[int],
                           num_agent_tasks: int) -> np.ndarray:
    """P over an agent's task indices from P over its env's tasks (``None``: uniform),
    where the env's task i is the agent's task ``task_indices[i]`` (others get 0): a
    transfer agent knows its source tasks too, and trains on the new one only."""
    p = np.ones(len(task_indices)) if env_probs is None else np.asarray(env_probs, dtype=float)
    probs = np.zeros(num_agent_tasks)
    probs[list(task_indices)] = p / p.sum()
    return probs

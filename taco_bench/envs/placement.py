"""Where a vector env runs each episode: balancing MuJoCo work across worker processes.

A lockstep vector step waits for its slowest worker, and MT10's tasks differ up to
4x in cost per step (push and pick-place against button-press), so ten episodes
drawn at random leave the busier of two five-env workers about 15% more work than
the mean (the expectation over draws, from the table below). At a reset where every
sub-env starts an episode together, the episodes can be dealt out to the workers by
cost instead, which leaves about 4%.

Only *where* an episode runs changes: a logical sub-env (its RNG stream, its
episode, its place in every array the caller sees) moves as a unit to another
physical env, and a Meta-World env reset into an episode behaves the same whatever
it ran before. So the numbers a run produces do not depend on the placement, the
number of workers, or this table; only its speed does.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

# Milliseconds of CPU per env step (resets included), measured on one core of the
# 2-vCPU x86 CI machine: process time over 600 steps, best of two or three repeats,
# the mean of two such measurements, which differed by up to 35% (the VM's speed
# drifts) but ranked the tasks alike; the ranking is what matters here.
STEP_COST = {
    "reach": 0.47, "push": 0.87, "pick-place": 0.90, "door-open": 0.35,
    "drawer-open": 0.24, "drawer-close": 0.24, "button-press-topdown": 0.22,
    "peg-insert-side": 0.43, "window-open": 0.23, "window-close": 0.25,
}
_DEFAULT_COST = float(np.median(list(STEP_COST.values())))


def step_cost(task: str) -> float:
    return STEP_COST.get(task, _DEFAULT_COST)


def balanced_placement(costs: Sequence[float], sizes: Sequence[int]) -> np.ndarray:
    """``place[i]``: the physical env (workers hold contiguous blocks of ``sizes``)
    that logical env ``i``, whose episode costs ``costs[i]``, should run on.

    Largest cost first, each to the least loaded worker with a free env (ties to
    the lower worker, then the lower logical index): deterministic, and within a
    few percent of the best split for MT10's costs.
    """
    if sum(sizes) != len(costs):
        raise ValueError(f"{len(costs)} costs for workers of sizes "
                         + ", ".join(map(str, sizes)))
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    filled = np.zeros(len(sizes), dtype=int)
    load = np.zeros(len(sizes))
    place = np.empty(len(costs), dtype=int)
    for i in sorted(range(len(costs)), key=lambda i: (-costs[i], i)):
        open_workers = [w for w in range(len(sizes)) if filled[w] < sizes[w]]
        w = min(open_workers, key=lambda w: (load[w], w))
        place[i] = starts[w] + filled[w]
        filled[w] += 1
        load[w] += costs[i]
    return place

"""The protocols' measures as pure functions over arrays (rliable style): what a run or a
table reports (success, n, alpha, the transfer costs, IQM and its intervals). "Metrics"
in this package names a stage's log, metrics.jsonl (logs/metrics_file.py), only.

Shapes are in the docstrings: ``runs`` are seeds, ``tasks`` are tasks or transfer
targets. Every bootstrap takes an explicit ``numpy.random.Generator``.

Transfer metrics follow the paper: n is the env steps to the first evaluation at
or above the threshold (capped), averaged over the seeds that reached it; alpha is
the fraction of seeds that did; the transfer cost is n_method / n_scratch and the
relative transfer cost (n_t / alpha_t) / (n_s / alpha_s). Edge cases:

* no seed reaches the threshold: n is NaN, alpha is 0, n / alpha is +inf;
* relative cost when the method never reaches it but scratch does: +inf;
  when scratch never does but the method does: 0; when neither does: NaN;
* transfer cost (a ratio of n) is NaN unless both reach the threshold.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from taco_bench.cards.protocols import reaches


# -- MTRL ----------------------------------------------------------------------------------
def mtrl_success(success: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """success ``[runs, tasks]`` of the final policies -> (per task ``[tasks]`` mean over
    runs, per run ``[runs]`` mean over tasks: the paper's number for each seed)."""
    success = np.asarray(success, dtype=float)
    if success.ndim != 2:
        raise ValueError(f"success must be [runs, tasks], got shape {success.shape}")
    return success.mean(axis=0), success.mean(axis=1)


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    """The paper's statistic over runs: mean and (population) standard deviation."""
    values = np.asarray(values, dtype=float)
    if values.size == 0:
        return float("nan"), float("nan")
    return float(values.mean()), float(values.std())


# -- transfer ------------------------------------------------------------------------------
def steps_to_threshold(env_steps: Sequence[int], success: Sequence[float], threshold: float,
                       cap: int) -> float:
    """Env steps of the first evaluation with success >= threshold at or before ``cap``.

    env_steps, success: ``[evals]`` one run's evaluation curve. Returns NaN if never.
    """
    for steps, rate in zip(env_steps, success):
        if steps > cap:
            break
        if reaches(rate, threshold):
            return float(steps)
    return float("nan")


def success_normalized_steps(n: Sequence[float]) -> tuple[float, float, float]:
    """n ``[runs]`` (NaN: the run never reached the threshold) -> (mean n over the runs
    that reached it, alpha, n / alpha)."""
    n = np.asarray(n, dtype=float)
    reached = ~np.isnan(n)
    alpha = float(reached.mean()) if n.size else 0.0
    if not reached.any():
        return float("nan"), alpha, float("inf")
    mean_n = float(n[reached].mean())
    return mean_n, alpha, mean_n / alpha


def transfer_cost(n_method: Sequence[float], n_scratch: Sequence[float]) -> float:
    """n_method / n_scratch over the runs that reached the threshold (NaN unless both did)."""
    method, _, _ = success_normalized_steps(n_method)
    scratch, _, _ = success_normalized_steps(n_scratch)
    if np.isnan(method) or np.isnan(scratch):
        return float("nan")
    if scratch == 0:  # scratch solved it at its first evaluation
        return 1.0 if method == 0 else float("inf")
    return method / scratch


def relative_transfer_cost(n_method: Sequence[float], n_scratch: Sequence[float]) -> float:
    """(n_t / alpha_t) / (n_s / alpha_s); runs that never reach the threshold give NaN n."""
    _, _, method = success_normalized_steps(n_method)
    _, _, scratch = success_normalized_steps(n_scratch)
    if np.isinf(method) and np.isinf(scratch):
        return float("nan")
    if np.isinf(scratch):
        return 0.0
    if np.isinf(method):
        return float("inf")
    if scratch == 0:
        return 1.0 if method == 0 else float("inf")
    return method / scratch


def seed_transfer_costs(n: int | None, n_scratch: int | None
                        ) -> tuple[float | None, float | None]:
    """One seed's (transfer cost, relative transfer cost) on one target, from its n and
    SAC-scratch's n on the same target and seed (None: the threshold was not reached).

    Each is None where it is undefined (NaN above), as a result record stores it.
    """
    method = [float("nan") if n is None else float(n)]
    scratch = [float("nan") if n_scratch is None else float(n_scratch)]
    cost, relative = transfer_cost(method, scratch), relative_transfer_cost(method, scratch)
    return (None if np.isnan(cost) else cost), (None if np.isnan(relative) else relative)


# -- aggregates with uncertainty ----------------------------------------------------------
def iqm(scores: np.ndarray) -> float:
    """Interquartile mean of all entries of ``scores [runs, tasks]``: the mean of the
    middle 50% (a quarter trimmed from each end, by sorted position)."""
    flat = np.sort(np.asarray(scores, dtype=float).ravel())
    if flat.size == 0:
        return float("nan")
    cut = int(np.floor(0.25 * flat.size))
    middle = flat[cut: flat.size - cut] if flat.size - 2 * cut > 0 else flat
    return float(middle.mean())


def stratified_resamples(scores: np.ndarray, rng: np.random.Generator, reps: int
                         ) -> np.ndarray:
    """``[reps, runs, tasks]``: each replicate draws runs with replacement, task by task
    (the stratified bootstrap of rliable). Every interval here draws through it, so
    two statistics seeded alike resample alike."""
    scores = np.asarray(scores, dtype=float)
    runs, tasks = scores.shape
    picks = rng.integers(0, runs, size=(reps, runs, tasks))
    return scores[picks, np.arange(tasks)]


def stratified_bootstrap(scores: np.ndarray, statistic, rng: np.random.Generator,
                         reps: int = 2000, confidence: float = 0.95
                         ) -> tuple[float, float, float]:
    """(point estimate, lower, upper) of ``statistic(scores [runs, tasks])``.

    Each replicate resamples runs with replacement independently for every task (the
    stratified bootstrap of rliable), and the interval is the percentile interval.
    """
    scores = np.asarray(scores, dtype=float)
    point = float(statistic(scores))
    replicates = np.array([statistic(r) for r in stratified_resamples(scores, rng, reps)])
    tail = (1.0 - confidence) / 2.0
    low, high = np.quantile(replicates, [tail, 1.0 - tail])
    return point, float(min(low, point)), float(max(high, point))


def probability_of_improvement(x: np.ndarray, y: np.ndarray) -> float:
    """P(X > Y) averaged over tasks: x ``[runs_x, tasks]``, y ``[runs_y, tasks]``; ties
    count a half (the Mann-Whitney U statistic, normalised)."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if x.shape[1] != y.shape[1]:
        raise ValueError("x and y need the same tasks")
    per_task = []
    for task in range(x.shape[1]):
        greater = (x[:, task, None] > y[None, :, task]).mean()
        ties = (x[:, task, None] == y[None, :, task]).mean()
        per_task.append(greater + 0.5 * ties)
    return float(np.mean(per_task))


def probability_of_improvement_ci(x: np.ndarray, y: np.ndarray, rng: np.random.Generator,
                                  reps: int = 2000, confidence: float = 0.95
                                  ) -> tuple[float, float, float]:
    """P(X > Y) with a stratified-bootstrap interval: the runs of x and of y resampled
    independently of each other, each within every task (rliable's
    StratifiedIndependentBootstrap)."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    point = probability_of_improvement(x, y)
    bx, by = stratified_resamples(x, rng, reps), stratified_resamples(y, rng, reps)
    # [reps, runs_x, runs_y, tasks]: every pair of runs on every task at once
    greater = (bx[:, :, None, :] > by[:, None, :, :]).mean(axis=(1, 2))
    ties = (bx[:, :, None, :] == by[:, None, :, :]).mean(axis=(1, 2))
    replicates = (greater + 0.5 * ties).mean(axis=1)
    tail = (1.0 - confidence) / 2.0
    low, high = np.quantile(replicates, [tail, 1.0 - tail])
    return point, float(min(low, point)), float(max(high, point))

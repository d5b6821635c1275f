"""Aggregate statistics across methods, with rliable's semantics, from result records.

A method's scores are a matrix ``[runs, tasks]``: one row per record (seed), one
column per task. What a score is depends on the protocol's kind:

* MTRL: the final policy's success rate on each task (``metrics.success``);
* transfer: each target's final success rate (``targets[i].final_success``): the one
  per-run, per-target number in [0, 1] a transfer record holds. (The relative
  transfer cost is a ratio over all seeds of two methods, so it has no per-run value
  to resample; a transfer run stops at the threshold, so its final success says
  whether, and how nearly, it reached it.)

The statistics are rliable's (Agarwal et al., 2021), as pure numpy with an explicit
``numpy.random.Generator``: the stratified bootstrap resamples runs with replacement
independently within each task; IQM is the mean of the middle 50% of all run-task
scores (``scipy.stats.trim_mean(scores, 0.25, axis=None)``); the mean is the mean of
the per-task means; the performance profile at tau is the fraction of run-task
scores above tau; the probability of improvement P(X > Y) is computed per task
(ties count a half) and averaged over tasks. Intervals are percentile intervals.
tests/test_stats.py holds each against rliable's own functions.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from taco_bench.records.measures import (
    iqm,
    probability_of_improvement_ci,
    stratified_bootstrap,
    stratified_resamples,
)
from taco_bench.records.types import RECORD_TYPES, RecordLike, as_record

SEED = 0  # the same records give the same intervals, figure and page
REPS = 2000
CONFIDENCE = 0.95
TAUS = np.linspace(0.0, 1.0, 101)  # success thresholds of the performance profile
FIGURE_VERSION = 1  # part of the digest: raise it when the drawing itself changes
DIGEST_KEY = "taco-bench-data"  # the PNG text chunk of a figure that holds its digest


SCORES = {kind: record_type.SCORE for kind, record_type in RECORD_TYPES.items()}


class StatsError(ValueError):
    """Records that cannot be put in one score matrix; the message says which and why."""


# -- scores from records ------------------------------------------------------------------
def run_scores(record: RecordLike) -> dict[str, float]:
    """One record's score per task (MTRL) or per target (transfer), in [0, 1]."""
    return as_record(record).scores()


def score_matrices(records: Sequence[RecordLike]) -> tuple[list[str], dict[str, np.ndarray]]:
    """(tasks, method -> scores ``[runs, tasks]``) of one protocol's records.

    Every record must score the same tasks: a matrix with holes would weigh tasks
    unequally across methods, and the bootstrap needs every task in every run.
    """
    if not records:
        raise StatsError("no records")
    rows: dict[str, list[dict[str, float]]] = {}
    typed = [as_record(record) for record in records]
    for record in typed:
        rows.setdefault(record.method_name, []).append(record.scores())
    tasks = sorted(next(iter(rows.values()))[0])
    for method, runs in rows.items():
        for scores in runs:
            if sorted(scores) != tasks:
                raise StatsError(f"{typed[0].protocol_name}: a {method} record scores "
                                 f"{sorted(scores)}, another record {tasks}; plot records of "
                                 "one protocol card version together")
    return tasks, {method: np.array([[s[t] for t in tasks] for s in runs])
                   for method, runs in sorted(rows.items())}


# -- statistics over one score matrix -----------------------------------------------------
def mean_score(scores: np.ndarray) -> float:
    """Mean over tasks of the per-task mean over runs (rliable's aggregate_mean)."""
    return float(np.asarray(scores, dtype=float).mean(axis=0).mean())


def _interval(replicates: np.ndarray, confidence: float) -> tuple[np.ndarray, np.ndarray]:
    tail = (1.0 - confidence) / 2.0
    low, high = np.quantile(replicates, [tail, 1.0 - tail], axis=0)
    return low, high


def performance_profile(scores: np.ndarray, taus: np.ndarray = TAUS) -> np.ndarray:
    """``[taus]``: the fraction of all run-task scores above each tau (rliable's score
    distribution)."""
    flat = np.asarray(scores, dtype=float).ravel()
    return (flat[None, :] > np.asarray(taus)[:, None]).mean(axis=1)


def performance_profile_band(scores: np.ndarray, rng: np.random.Generator,
                             taus: np.ndarray = TAUS, reps: int = REPS,
                             confidence: float = CONFIDENCE
                             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(profile, lower, upper), each ``[taus]``, from a stratified bootstrap."""
    resampled = stratified_resamples(scores, rng, reps).reshape(reps, -1)
    # one threshold at a time: [reps, runs*tasks] stays small where [.., taus] would not
    replicates = np.stack([(resampled > tau).mean(axis=1) for tau in taus], axis=1)
    low, high = _interval(replicates, confidence)
    return performance_profile(scores, taus), low, high


def probability_of_improvement_band(x: np.ndarray, y: np.ndarray, rng: np.random.Generator,
                                    reps: int = REPS, confidence: float = CONFIDENCE
                                    ) -> tuple[float, float, float]:
    """(P(X > Y), lower, upper) of x ``[runs_x, tasks]`` against y ``[runs_y, tasks]``
    (:func:`taco_bench.records.measures.probability_of_improvement_ci`); records that score
    other tasks are a StatsError."""
    if np.shape(x)[1] != np.shape(y)[1]:
        raise StatsError(f"x scores {np.shape(x)[1]} tasks, y {np.shape(y)[1]}")
    return probability_of_improvement_ci(x, y, rng, reps, confidence)


# -- every method of one protocol ---------------------------------------------------------
@dataclass
class MethodStats:
    runs: int
    iqm: tuple[float, float, float]  # point, lower, upper
    mean: tuple[float, float, float]
    profile: tuple[np.ndarray, np.ndarray, np.ndarray]  # each [taus]


@dataclass
class Aggregates:
    """What an aggregate figure draws: each number in it, and nothing else."""

    tasks: list[str]
    methods: dict[str, MethodStats]  # best IQM first
    pairs: list[tuple[str, str, tuple[float, float, float]]]  # x, y, P(x > y) and interval
    taus: np.ndarray = field(default_factory=lambda: TAUS.copy())


def _pairs(order: list[str], reference: str | None) -> list[tuple[str, str]]:
    """Each method against the reference where there is one (the leaderboard's
    baseline), else every pair, the better IQM first."""
    if reference in order and len(order) > 1:
        return [(method, reference) for method in order if method != reference]
    return [(a, b) for i, a in enumerate(order) for b in order[i + 1:]]


def aggregate(tasks: list[str], matrices: Mapping[str, np.ndarray], reference: str | None = None,
              seed: int = SEED, reps: int = REPS) -> Aggregates:
    """The statistics of every method's scores ``[runs, tasks]``. Each statistic gets
    its own Generator seeded with ``seed`` (as the leaderboard's table does), so adding a
    method leaves the others' intervals as they were."""
    methods = {}
    for method, scores in matrices.items():
        methods[method] = MethodStats(
            runs=len(scores),
            iqm=stratified_bootstrap(scores, iqm, np.random.default_rng(seed), reps),
            mean=stratified_bootstrap(scores, mean_score, np.random.default_rng(seed), reps),
            profile=performance_profile_band(scores, np.random.default_rng(seed), reps=reps))
    order = sorted(methods, key=lambda m: (-methods[m].iqm[0], -methods[m].mean[0], m))
    pairs = [(x, y, probability_of_improvement_band(matrices[x], matrices[y],
                                                    np.random.default_rng(seed), reps))
             for x, y in _pairs(order, reference)]
    return Aggregates(tasks, {m: methods[m] for m in order}, pairs)


def digest(stats: Aggregates) -> str:
    """``sha256:<hex>`` of the numbers a figure draws, rounded to 6 decimals: it names a
    figure's content where PNG bytes vary with the matplotlib version."""
    def rounded(values) -> list[float]:
        return [round(float(v), 6) for v in np.ravel(values)]

    content = {
        "figure_version": FIGURE_VERSION, "tasks": stats.tasks, "taus": rounded(stats.taus),
        "methods": {m: {"runs": s.runs, "iqm": rounded(s.iqm), "mean": rounded(s.mean),
                        "profile": [rounded(part) for part in s.profile]}
                    for m, s in stats.methods.items()},
        "pairs": [[x, y, rounded(p)] for x, y, p in stats.pairs]}
    text = json.dumps(content, sort_keys=True, separators=(",", ":"))
    return "sha256:" + hashlib.sha256(text.encode()).hexdigest()

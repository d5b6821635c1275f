"""Protocol metrics: definitions, edge cases, and properties (hypothesis)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from taco_bench.records.measures import (
    iqm,
    mean_std,
    mtrl_success,
    probability_of_improvement,
    probability_of_improvement_ci,
    relative_transfer_cost,
    steps_to_threshold,
    stratified_bootstrap,
    success_normalized_steps,
    transfer_cost,
)

NAN = float("nan")
rates = st.floats(0.0, 1.0, allow_nan=False)
score_matrices = st.integers(2, 6).flatmap(lambda runs: st.integers(1, 5).flatmap(
    lambda tasks: arrays(np.float64, (runs, tasks), elements=rates)))


def test_mtrl_success_is_the_mean_over_tasks_per_seed():
    success = np.array([[1.0, 0.6, 0.0], [0.8, 0.4, 0.2]])
    per_task, per_run = mtrl_success(success)
    np.testing.assert_allclose(per_task, [0.9, 0.5, 0.1])
    np.testing.assert_allclose(per_run, [1.6 / 3, 1.4 / 3])
    with pytest.raises(ValueError, match="runs, tasks"):
        mtrl_success(np.ones(3))


def test_steps_to_threshold_takes_the_first_evaluation_within_the_cap():
    steps, success = [0, 100, 200, 300], [0.0, 0.95, 0.5, 1.0]
    assert steps_to_threshold(steps, success, 0.9, cap=1000) == 100
    assert math.isnan(steps_to_threshold(steps, [0, 0.5, 0.89, 0.899], 0.9, cap=1000))
    assert math.isnan(steps_to_threshold(steps, [0, 0, 0, 1.0], 0.9, cap=250))


def test_transfer_costs_follow_the_paper():
    # TaCo reaches in 0.6M on 4 of 5 seeds, scratch in 1.0M on all 5
    taco = [0.5e6, 0.7e6, 0.6e6, 0.6e6, NAN]
    scratch = [1.0e6] * 5
    mean_n, alpha, normalized = success_normalized_steps(taco)
    assert (mean_n, alpha) == (0.6e6, 0.8)
    assert normalized == pytest.approx(0.75e6)
    assert transfer_cost(taco, scratch) == pytest.approx(0.6)
    assert relative_transfer_cost(taco, scratch) == pytest.approx(0.75)


def test_transfer_cost_edge_cases():
    never = [NAN, NAN]
    assert success_normalized_steps(never)[1:] == (0.0, math.inf)
    assert relative_transfer_cost(never, [1e6, 1e6]) == math.inf   # only scratch reaches it
    assert relative_transfer_cost([1e6, NAN], never) == 0.0        # scratch never does
    assert math.isnan(relative_transfer_cost(never, never))         # neither does
    assert math.isnan(transfer_cost(never, [1e6]))
    assert math.isnan(transfer_cost([1e6], never))
    assert transfer_cost([0.0], [0.0]) == 1.0


@settings(max_examples=60, deadline=None)
@given(st.lists(st.one_of(st.just(NAN), st.floats(1.0, 6e6)), min_size=1, max_size=8),
       st.lists(st.one_of(st.just(NAN), st.floats(1.0, 6e6)), min_size=1, max_size=8),
       st.randoms())
def test_transfer_costs_ignore_the_order_of_seeds_and_are_non_negative(n_t, n_s, random):
    shuffled_t, shuffled_s = n_t[:], n_s[:]
    random.shuffle(shuffled_t)
    random.shuffle(shuffled_s)
    for fn in (transfer_cost, relative_transfer_cost):
        a, b = fn(n_t, n_s), fn(shuffled_t, shuffled_s)
        assert (math.isnan(a) and math.isnan(b)) or a == pytest.approx(b)
        assert math.isnan(a) or a >= 0


@settings(max_examples=60, deadline=None)
@given(score_matrices)
def test_iqm_lies_between_min_and_max(scores):
    value = iqm(scores)
    assert scores.min() - 1e-12 <= value <= scores.max() + 1e-12


@settings(max_examples=40, deadline=None)
@given(score_matrices, st.randoms())
def test_aggregates_ignore_the_order_of_seeds_and_tasks(scores, random):
    runs, tasks = list(range(scores.shape[0])), list(range(scores.shape[1]))
    random.shuffle(runs)
    random.shuffle(tasks)
    shuffled = scores[runs][:, tasks]
    assert iqm(shuffled) == pytest.approx(iqm(scores))
    assert mean_std(mtrl_success(shuffled)[1]) == pytest.approx(mean_std(mtrl_success(scores)[1]))
    other = np.clip(scores[::-1] * 0.9, 0, 1)
    assert probability_of_improvement(shuffled, other[runs][:, tasks]) == pytest.approx(
        probability_of_improvement(scores, other))


@settings(max_examples=25, deadline=None)
@given(score_matrices, st.integers(0, 2**16))
def test_bootstrap_interval_contains_the_point_and_is_reproducible(scores, seed):
    point, low, high = stratified_bootstrap(scores, iqm, np.random.default_rng(seed), reps=200)
    assert low <= point <= high
    assert stratified_bootstrap(scores, iqm, np.random.default_rng(seed), reps=200) == (
        point, low, high)


@settings(max_examples=25, deadline=None)
@given(score_matrices, score_matrices)
def test_probability_of_improvement_is_a_probability(x, y):
    if x.shape[1] != y.shape[1]:
        return
    p = probability_of_improvement(x, y)
    assert 0.0 <= p <= 1.0
    assert p + probability_of_improvement(y, x) == pytest.approx(1.0)
    point, low, high = probability_of_improvement_ci(x, y, np.random.default_rng(0), reps=100)
    assert low <= point <= high


def test_probability_of_improvement_of_clear_winner_is_one():
    assert probability_of_improvement(np.ones((3, 2)), np.zeros((4, 2))) == 1.0
    assert probability_of_improvement(np.ones((3, 2)), np.ones((4, 2))) == 0.5

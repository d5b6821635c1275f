"""The aggregate statistics against rliable's own functions, their properties, and the
aggregate figure that carries them."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from taco_bench.records import stats
from taco_bench.records.measures import (
    iqm,
    probability_of_improvement,
    stratified_bootstrap,
)

# Fixed score matrices [runs, tasks] on a 0.05 grid, so that ties occur (as they do
# with success rates over a few episodes) and the percentile intervals are not too
# coarse to compare.
_RNG = np.random.default_rng(2024)
X = np.round(_RNG.beta(3, 2, size=(10, 5)) * 20) / 20
Y = np.round(_RNG.beta(2, 2, size=(8, 5)) * 20) / 20
TAUS = np.linspace(0.0, 1.0, 21)
REPS = 2000
# Two bootstraps of 2000 replicates on different random streams: the 2.5% and 97.5%
# quantiles differ by their Monte Carlo error, ~0.005 here (measured: at most 0.0075).
INTERVAL_TOLERANCE = 0.02


@pytest.fixture(scope="module")
def rliable():
    library = pytest.importorskip("rliable.library")
    metrics = pytest.importorskip("rliable.metrics")
    return library, metrics


def _rliable_intervals(library, score_dict, func, reps=REPS):
    np.random.seed(0)  # rliable's resampling draws from numpy's global stream
    return library.get_interval_estimates(score_dict, func, reps=reps)


# -- against rliable ----------------------------------------------------------------------
def test_point_estimates_are_rliables(rliable):
    library, metrics = rliable
    tied = Y.copy()
    tied[:, 0] = X[:8, 0]  # a task where x and y score alike
    for scores in (X, Y, tied):
        assert iqm(scores) == pytest.approx(metrics.aggregate_iqm(scores), abs=1e-12)
        assert stats.mean_score(scores) == pytest.approx(metrics.aggregate_mean(scores),
                                                         abs=1e-12)
        np.testing.assert_array_equal(stats.performance_profile(scores, TAUS),
                                      library.score_distributions(scores, TAUS))
    for x, y in ((X, Y), (Y, X), (X[:8], tied), (X, X)):
        assert probability_of_improvement(x, y) == pytest.approx(
            metrics.probability_of_improvement(x, y), abs=1e-12)


def test_probability_of_improvement_is_rliables_on_resampled_scores(rliable):
    """The same function on 50 stratified resamples (where runs repeat and ties are
    many): ours and rliable's (Mann-Whitney U) agree exactly on each."""
    _, metrics = rliable
    rng = np.random.default_rng(1)
    bx, by = stats.stratified_resamples(X, rng, 50), stats.stratified_resamples(Y, rng, 50)
    for x, y in zip(bx, by):
        assert probability_of_improvement(x, y) == pytest.approx(
            metrics.probability_of_improvement(x, y), abs=1e-12)


def test_iqm_and_mean_intervals_agree_with_rliables(rliable):
    library, metrics = rliable
    points, intervals = _rliable_intervals(library, {"x": X, "y": Y}, lambda s: np.array(
        [metrics.aggregate_iqm(s), metrics.aggregate_mean(s)]))
    for name, scores in (("x", X), ("y", Y)):
        ours = [stratified_bootstrap(scores, statistic, np.random.default_rng(0), REPS)
                for statistic in (iqm, stats.mean_score)]
        for column, (point, low, high) in enumerate(ours):
            assert point == pytest.approx(points[name][column], abs=1e-12)
            assert low == pytest.approx(intervals[name][0, column], abs=INTERVAL_TOLERANCE)
            assert high == pytest.approx(intervals[name][1, column], abs=INTERVAL_TOLERANCE)


def test_performance_profile_bands_agree_with_rliables(rliable):
    library, _ = rliable
    np.random.seed(0)
    profiles, bands = library.create_performance_profile({"x": X, "y": Y}, TAUS, reps=REPS)
    for name, scores in (("x", X), ("y", Y)):
        point, low, high = stats.performance_profile_band(scores, np.random.default_rng(0),
                                                          TAUS, REPS)
        np.testing.assert_array_equal(point, profiles[name])
        # a profile moves in steps of 1/(runs*tasks): allow two steps
        step = 1.0 / scores.size
        np.testing.assert_allclose(low, bands[name][0], atol=2 * step + 1e-9)
        np.testing.assert_allclose(high, bands[name][1], atol=2 * step + 1e-9)


def test_probability_of_improvement_interval_agrees_with_rliables(rliable):
    """rliable's independent stratified bootstrap of (x, y) around the point function
    (shown equal to rliable's above; its Mann-Whitney version costs seconds here)."""
    library, _ = rliable
    points, intervals = _rliable_intervals(
        library, {"xy": [X, Y]}, lambda x, y: np.array([probability_of_improvement(x, y)]))
    point, low, high = stats.probability_of_improvement_band(X, Y, np.random.default_rng(0),
                                                             REPS)
    assert point == pytest.approx(points["xy"][0], abs=1e-12)
    assert low == pytest.approx(intervals["xy"][0, 0], abs=INTERVAL_TOLERANCE)
    assert high == pytest.approx(intervals["xy"][1, 0], abs=INTERVAL_TOLERANCE)


# -- properties ---------------------------------------------------------------------------
rates = st.floats(0.0, 1.0, allow_nan=False)
matrices = st.integers(2, 6).flatmap(lambda runs: st.integers(1, 4).flatmap(
    lambda tasks: arrays(np.float64, (runs, tasks), elements=rates)))


@settings(max_examples=25, deadline=None)
@given(st.integers(2, 6), st.integers(1, 5), rates)
def test_a_constant_matrix_aggregates_to_its_constant(runs, tasks, value):
    scores = np.full((runs, tasks), value)
    result = stats.aggregate([f"t{i}" for i in range(tasks)], {"a": scores}, reps=50)
    assert result.methods["a"].iqm == pytest.approx((value,) * 3)
    assert result.methods["a"].mean == pytest.approx((value,) * 3)
    point, low, high = result.methods["a"].profile
    np.testing.assert_array_equal(point, (value > stats.TAUS).astype(float))
    np.testing.assert_array_equal(low, point)
    np.testing.assert_array_equal(high, point)


@settings(max_examples=25, deadline=None)
@given(matrices, st.integers(0, 2**16))
def test_a_method_against_itself_is_even_and_bands_hold_their_points(scores, seed):
    point, low, high = stats.probability_of_improvement_band(
        scores, scores, np.random.default_rng(seed), reps=100)
    assert point == 0.5 and low <= 0.5 <= high
    profile, low, high = stats.performance_profile_band(scores, np.random.default_rng(seed),
                                                        reps=100)
    assert np.all(np.diff(profile) <= 0)  # a higher bar is passed by fewer scores
    assert np.all(low <= profile) and np.all(profile <= high)


@settings(max_examples=25, deadline=None)
@given(matrices, matrices)
def test_improvement_of_x_over_y_and_of_y_over_x_sum_to_one(x, y):
    if x.shape[1] != y.shape[1]:
        with pytest.raises(stats.StatsError, match="tasks"):
            stats.probability_of_improvement_band(x, y, np.random.default_rng(0), reps=10)
        return
    p_xy = stats.probability_of_improvement_band(x, y, np.random.default_rng(0), reps=10)[0]
    p_yx = stats.probability_of_improvement_band(y, x, np.random.default_rng(0), reps=10)[0]
    assert p_xy + p_yx == pytest.approx(1.0)


# -- from records, and the figure ---------------------------------------------------------
# Real smoke records (tests/data/records) with the method, seed and scores changed: a
# record is a whole record, whatever reads it.
RECORDS = Path(__file__).parent / "data" / "records"


def _real(name: str, method: str, seed: int) -> dict:
    record = json.loads((RECORDS / name).read_text())
    record["method"]["name"], record["seed"] = method, seed
    return record


def _mtrl(method, seed, success):
    record = _real("mtrl-mt10-paco.json", method, seed)
    record["protocol"]["name"] = "p"
    record["metrics"]["success"] = success
    return record


def _transfer(method, seed, finals):
    record = _real("transfer-3to1-paco.json", method, seed)
    record["protocol"]["name"] = "q"
    first = record["targets"][0]
    record["targets"] = [{**first, "task": t, "final_success": v} for t, v in finals]
    return record


def test_score_matrices_hold_each_records_scores_by_task():
    records = [_mtrl("b", 0, {"push": 0.2, "reach": 1.0}), _mtrl("a", 0, {"reach": 0.4,
                                                                          "push": 0.6}),
               _mtrl("b", 1, {"reach": 0.8, "push": 0.0})]
    tasks, found = stats.score_matrices(records)
    assert tasks == ["push", "reach"] and list(found) == ["a", "b"]
    np.testing.assert_array_equal(found["b"], [[0.2, 1.0], [0.0, 0.8]])
    tasks, found = stats.score_matrices([_transfer("sac", 0, [("door-close", 0.9),
                                                              ("drawer-close", 0.3)])])
    assert tasks == ["door-close", "drawer-close"]
    np.testing.assert_array_equal(found["sac"], [[0.9, 0.3]])
    with pytest.raises(stats.StatsError, match="a b record scores"):
        stats.score_matrices([*records, _mtrl("b", 2, {"reach": 1.0})])


def test_pairs_are_against_the_reference_else_every_pair_best_first():
    scores = {"low": np.zeros((3, 2)), "high": np.ones((3, 2)), "mid": np.full((3, 2), 0.5)}
    every = stats.aggregate(["a", "b"], scores, reps=20)
    assert list(every.methods) == ["high", "mid", "low"]
    assert [(x, y) for x, y, _ in every.pairs] == [("high", "mid"), ("high", "low"),
                                                   ("mid", "low")]
    assert every.pairs[0][2] == (1.0, 1.0, 1.0)
    against = stats.aggregate(["a", "b"], scores, reference="low", reps=20)
    assert [(x, y) for x, y, _ in against.pairs] == [("high", "low"), ("mid", "low")]


def test_the_digest_names_the_numbers_drawn():
    scores = {"a": X, "b": Y}
    result = stats.aggregate([f"t{i}" for i in range(5)], scores, reps=200)
    assert stats.digest(result) == stats.digest(
        stats.aggregate([f"t{i}" for i in range(5)], scores, reps=200))
    changed = Y.copy()
    changed[0, 0] = 1.0 - changed[0, 0]
    assert stats.digest(result) != stats.digest(
        stats.aggregate([f"t{i}" for i in range(5)], {"a": X, "b": changed}, reps=200))


def test_the_aggregate_figure_is_written_per_protocol_with_its_digest(tmp_path, capsys):
    from taco_bench import leaderboard, plot

    records = [(tmp_path, _mtrl(m, s, {"reach": v, "push": v / 2}))
               for s in range(3) for m, v in (("a", 0.2 + 0.1 * s), ("b", 0.8))]
    records.append((tmp_path, _transfer("sac", 0, [("door-close", 1.0)])))
    paths = plot.plot_aggregates(records, tmp_path)
    assert [p.name for p in paths] == ["aggregate_p.png", "aggregate_q.png"]
    first = paths[0].read_bytes()
    expected = stats.aggregate(*stats.score_matrices([r for _, r in records[:-1]]))
    assert leaderboard.png_digest(paths[0]) == stats.digest(expected)
    assert b"Software" not in first  # no matplotlib version: the same numbers, the same file
    again = plot.draw_aggregate("p", expected, tmp_path / "again.png", stats.SCORES["mtrl"])
    assert again.read_bytes() == first
    # records that do not make one matrix: that protocol is named and left out
    (tmp_path / "x").mkdir()
    assert plot.plot_aggregates([*records, (tmp_path, _mtrl("a", 9, {"reach": 1.0}))],
                                tmp_path / "x") == [tmp_path / "x" / "aggregate_q.png"]
    assert "a a record scores" in capsys.readouterr().err

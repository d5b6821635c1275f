"""Every ``python -m taco_bench.bench`` subcommand runs its real code path at ``--quick``
size (seconds each), so that a bench that breaks fails CI. The figures are not
checked against anything (benchmarks are numbers for notes, not pass/fail); what is
checked is that each measured what it names."""

from __future__ import annotations

import json
import math

import pytest
from conftest import compiles_on_cpu

from taco_bench.bench.__main__ import main as bench_main
from taco_bench.bench.accel import _speed_path

pytestmark = pytest.mark.slow


def quick(tmp_path, *what: str, extra: tuple[str, ...] = ()) -> dict:
    figures = tmp_path / "figures.json"
    assert bench_main([*what, "--quick", "--out", str(tmp_path / "runs"), "--json",
                       str(figures), *extra]) == 0
    return json.loads(figures.read_text())


def positive(value) -> bool:
    return isinstance(value, (int, float)) and math.isfinite(value) and value > 0


@pytest.mark.parametrize(("what", "key", "field"), [
    ("env", "single_env", "ours_over_raw"),
    ("update", "update_mtsac", "update_ms"),
    ("paco-cost", "paco_over_mhsac", "ratio"),
    ("collect", "collect", "end_to_end_steps_per_s"),
    ("learn", "learn_reach_seed0", "wall_time_s"),
])
def test_each_bench_runs_at_quick_size(tmp_path, what, key, field):
    assert positive(quick(tmp_path, what)[key][field])


def test_cost_gives_the_flop_and_time_ratios_and_their_efficiency(tmp_path):
    figure = quick(tmp_path, "cost")["cost_mtsac"]
    cost = figure["over_mhsac"]
    assert all(positive(cost[key]) for key in ("flop_ratio", "time_ratio", "efficiency"))
    assert cost["efficiency"] == pytest.approx(cost["flop_ratio"] / cost["time_ratio"])
    # the update's rate beside this machine's matmul peak, measured in the same run
    assert positive(figure["peak_matmul_gflops"]) and figure["peak_matmul_size"] == 128
    assert figure["fraction_of_peak"] == pytest.approx(
        figure["update_gflops"] / figure["peak_matmul_gflops"])


def test_learn_mtrl_and_its_evaluation_run_at_quick_size(tmp_path):
    figures = quick(tmp_path, "learn-mtrl", "eval-learned", extra=("--task-set",
                                                                     "reach-door-drawer"))
    run = figures["learn_mtrl_mtsac_reach-door-drawer_seed0"]
    assert run["curve"][-1][0] == 400  # env steps of the quick run, evaluated at its end
    evaluation = figures["eval_learned_mtsac_reach-door-drawer_seed0"]
    assert evaluation["env_steps"] == 400 and evaluation["goals_per_task"] == 1
    assert set(evaluation["success"]) == {"reach", "door-open", "drawer-open"}


def test_accel_runs_at_quick_size_and_keeps_no_speed(tmp_path):
    speed = _speed_path()
    kept = speed.read_bytes() if speed.exists() else None
    accel = quick(tmp_path, "accel", extra=("--device", "cpu"))["accel"]
    assert {(row["stack"], positive(row["eager_ms"])) for row in accel["updates"]} == {
        (1, True), (2, True)}
    assert all(positive(p["hours"]) for p in accel["projections"])
    assert positive(accel["real_run"]["steady_env_steps_per_s"])
    # a quick figure never feeds the sweep's estimates
    assert (speed.read_bytes() if speed.exists() else None) == kept


@compiles_on_cpu
def test_accel_ratios_run_at_quick_size(tmp_path):
    ratios = quick(tmp_path, "accel-ratios", extra=("--device", "cpu"))["accel_ratios"]
    assert positive(ratios["mtsac"]["compiled_over_eager"])
    assert positive(ratios["mtsac"]["stacked2_over_two_lone_throughput"])

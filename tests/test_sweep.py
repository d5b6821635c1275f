"""Sweeps: the plan, and the same smoke grid through the local, Ray and submitit engines.

Ray runs a real two-node cluster on this machine (ray.cluster_utils.Cluster), started
and shut down by the test; one of its workers is SIGKILLed mid-run, by its PID.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from ray_logs import diagnosis

from taco_bench.sweep.__main__ import main as sweep_main
from taco_bench.sweep.plan import SweepSpec, build_plan

CLOCK = {"wall_time", "env_steps_per_s", "updates_per_s", "seconds", "created", "git",
         "evidence", "dir", "execution"}


def comparable(record):
    if isinstance(record, dict):
        return {k: comparable(v) for k, v in record.items() if k not in CLOCK}
    if isinstance(record, list):
        return [comparable(v) for v in record]
    return record


def records(out: Path) -> dict[str, dict]:
    return {str(p.relative_to(out)): comparable(json.loads(p.read_text()))
            for p in out.glob("*/*/*/seed-*/result.json")}


def test_the_plan_shares_sources_and_baselines_and_leaves_misfits_out():
    spec = SweepSpec(methods=("taco", "mtsac", "random"), protocols=("transfer-mt10",
                     "transfer-12", "mtrl-mt10"), seeds=(0, 1), out="/tmp/x", budget="smoke")
    plan = {node.name: node for node in build_plan(spec)}
    # transfer-mt10 and transfer-12 train taco's MT10 source alike, and mtrl-mt10 trains
    # that very stage (cards/twins.py): its run is their source, one node a seed
    assert not [n for n in plan.values() if n.kind == "source"]
    sources = [plan[f"mtrl-mt10-taco-smoke-s{seed}"] for seed in (0, 1)]
    baselines = [n for n in plan.values() if n.method == "sac"]
    assert len(baselines) == 4  # two protocols x two seeds, shared by taco and random
    transfer = plan["transfer-12-taco-smoke-s1"]
    assert set(transfer.needs) == {sources[1].name, "transfer-12-sac-smoke-s1"}
    assert len([n for n in plan.values() if n.method == "taco"]) == 2 + 4  # no twice-run
    # a source set no MTRL protocol trains keeps a source node of its own
    three = build_plan(SweepSpec(methods=("taco",), protocols=("transfer-3to1",), seeds=(0,),
                                 out="/tmp/x", budget="smoke"))
    assert sorted(n.source_set for n in three if n.kind == "source") == [
        "reach-door-drawer", "reach-push-peg"]
    assert not any("mtsac" in name and "transfer" in name for name in plan)
    order = list(plan)
    assert all(order.index(need) < order.index(name) for name, node in plan.items()
               for need in node.needs)
    stacked = build_plan(dataclasses.replace(spec, stack=True))
    # one stack a cell, but for random, which cannot stack (it does not learn)
    assert {n.seeds for n in stacked if n.method != "random"} == {(0, 1)}
    assert {n.seeds for n in stacked if n.method == "random"} == {(0,), (1,)}


GRID = ["--methods", "paco,random", "--protocols", "transfer-mt10", "--seeds", "0-1",
        "--budget", "smoke"]


def evaluate_one_by_one(out: Path) -> None:
    """What a user gets from ``evaluate``, one run at a time (in this process, its envs
    stepped in it too: the numbers are a process's own either way and the same in sync
    and async envs, tests/test_runner.py; the local sweep below steps them async)."""
    from taco_bench.evaluate import main as evaluate_main

    for method in ("paco", "random"):
        for seed in ("0", "1"):
            assert evaluate_main(["--method", method, "--protocol", "transfer-mt10",
                                  "--budget", "smoke", "--seeds", seed, "--vector-mode",
                                  "sync", "--out", str(out)]) == 0


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> dict[str, dict]:
    out = tmp_path_factory.mktemp("evaluate")
    evaluate_one_by_one(out)
    return records(out)


@pytest.mark.slow
def test_a_local_sweep_gives_evaluates_records_and_reruns_nothing(tmp_path, reference):
    out = tmp_path / "runs"
    assert sweep_main([*GRID, "--engine", "local", "--out", str(out)]) == 0
    assert records(out) == reference
    stamps = {p: p.stat().st_mtime_ns for p in out.glob("*/*/*/seed-*/result.json")}
    assert sweep_main([*GRID, "--engine", "local", "--out", str(out)]) == 0  # again
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps  # nothing rerun or rewritten
    progress = json.loads((out / "sweep.json").read_text())
    assert progress["done"] == progress["nodes"] == 8
    assert set(progress["states"].values()) == {"finished"}


# On Ray, one seed of the grid: a source (paco's mtrl-mt10 run), its baseline and two
# transfers, four nodes,
# enough for a worker killed mid-run and a driver stopped half-way. Each node steps its
# envs in its own process (sync): env worker processes for every node would cost the
# test a third of its time and prove nothing the local sweep does not.
RAY_GRID = [*GRID[:GRID.index("--seeds")], "--seeds", "0", "--budget", "smoke",
            "--vector-mode", "sync"]


def ray_sweep(out: Path, address: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "taco_bench.sweep", *RAY_GRID, "--engine",
                             "ray",
                             "--address", address, "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)


def wait_for(condition, what: str, seconds: float = 300, out: Path | None = None) -> None:
    deadline = time.time() + seconds
    while not condition():
        if time.time() >= deadline:
            pytest.fail(f"timed out waiting for {what}"
                        + (f"; what the sweep and Ray logged:\n{diagnosis(out)}" if out else ""))
        time.sleep(0.1)


@pytest.mark.slow
def test_a_ray_sweep_on_two_nodes_survives_a_killed_worker_and_a_stopped_driver(tmp_path,
                                                                               reference):
    import ray
    from ray.cluster_utils import Cluster

    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
    cluster.add_node(num_cpus=1)
    out = tmp_path / "runs"
    plan = build_plan(SweepSpec(methods=("paco", "random"), protocols=("transfer-mt10",),
                                seeds=(0,), out=str(out), budget="smoke"))
    (source,) = [n for n in plan if n.method == "paco" and n.protocol == "mtrl-mt10"]
    pid_file = out / "sweep-logs" / f"{source.name}.pid"
    progress = out / "sweep.json"
    drivers = [ray_sweep(out, cluster.address)]
    try:
        # a worker killed mid-run, after its run's first checkpoint: Ray retries it
        wait_for(lambda: pid_file.exists() and (Path(source.folders[0]) / "checkpoint.pt")
                 .exists(), "the source run's first checkpoint", out=out)
        os.kill(int(pid_file.read_text()), signal.SIGKILL)
        # then the driver itself stopped, half-way through the sweep
        wait_for(lambda: progress.exists() and json.loads(progress.read_text())["done"] >= 2,
                 "half of the sweep", out=out)
        os.killpg(drivers[0].pid, signal.SIGKILL)
        drivers[0].wait()
        before = json.loads(progress.read_text())["states"]
        drivers.append(ray_sweep(out, cluster.address))  # started again
        output, _ = drivers[1].communicate(timeout=600)
        assert drivers[1].returncode == 0, output + diagnosis(out)
        # the retried and resumed runs: the same numbers
        assert records(out) == {k: v for k, v in reference.items() if "/seed-0/" in k}
        after = json.loads(progress.read_text())["states"]
        done_before = [name for name, state in before.items() if state in ("ran", "resumed")]
        assert done_before and all(after[name] == "finished" for name in done_before)
        log = (out / "sweep-logs" / f"{source.name}.log").read_text()
        assert "(started)" in log  # a run resumed from its checkpoint, not started over
    finally:
        for driver in drivers:
            if driver.poll() is None:
                os.killpg(driver.pid, signal.SIGKILL)
        ray.shutdown()
        cluster.shutdown()


def test_a_run_that_fails_for_a_reason_of_its_own_fails_alone(tmp_path, capsys):
    out = tmp_path / "runs"
    taken = out / "mtrl-mt10" / "mtsac" / "smoke" / "seed-0"
    taken.mkdir(parents=True)
    (taken / "run.json").write_text(json.dumps({"method": "mtsac", "protocol": "mtrl-mt10",
                                                "budget": "smoke", "seed": 0, "device": "auto",
                                                "vector_mode": "sync",
                                                "overrides": ["num_envs=1"], "source": None}))
    assert sweep_main(["--methods", "mtsac,random", "--protocols", "mtrl", "--seeds", "0",
                       "--budget", "smoke", "--engine", "local", "--vector-mode", "sync",
                       "--out", str(out)]) == 1
    printed = capsys.readouterr().out
    assert "| mtrl-mt10-mtsac-smoke-s0 | failed |" in printed and "other settings" in printed
    assert (out / "mtrl-mt10" / "random" / "smoke" / "seed-0" / "result.json").exists()


def test_a_sweeps_folder_is_what_submit_and_plot_take(tiny_cards, tmp_path, monkeypatch,
                                                      verifier):
    """Full-budget runs on the tiny cards (conftest), one of them a stack: the sweep's
    --out goes to submit --verify and to plot as it is."""
    from taco_bench import plot, submit

    monkeypatch.setenv("TACO_BENCH_CARDS", str(tiny_cards))
    out = tmp_path / "runs"
    assert sweep_main(["--methods", "mtsac,random", "--protocols", "mtrl", "--seeds", "0-2",
                       "--budget", "full", "--stack", "--engine", "local", "--vector-mode",
                       "sync", "--out", str(out)]) == 0
    assert submit.main([str(out), "--results", str(tmp_path / "results"), "--policies",
                        str(tmp_path / "policies"), "--verify", *verifier.flags()]) == 0
    accepted = sorted(p.relative_to(tmp_path / "results").as_posix()
                      for p in (tmp_path / "results").glob("*/*/seed-*.json"))
    assert accepted == [f"mtrl-mt10/{m}/seed-{s}.json" for m in ("mtsac", "random")
                        for s in range(3)]
    for method in ("mtsac", "random"):  # --verify stamps the rows it re-evaluated
        assert (tmp_path / "results" / "mtrl-mt10" / method / "verified.json").exists()
    assert plot.main([str(out), "--out", str(tmp_path / "figures")]) == 0
    assert (tmp_path / "figures" / "success_curves.png").stat().st_size > 0


@pytest.mark.slow
def test_a_sweep_through_submitits_local_executor(tmp_path):
    out = tmp_path / "runs"
    assert sweep_main(["--methods", "random", "--protocols", "mtrl", "--seeds", "0",
                       "--budget", "smoke", "--engine", "slurm", "--slurm-cluster", "local",
                       "--out", str(out)]) == 0
    assert (out / "mtrl-mt10" / "random" / "smoke" / "seed-0" / "result.json").exists()
    assert list((out / "sweep-logs" / "submitit").glob("*_log.out"))  # submitit's own logs


def test_a_node_that_fails_fails_alone_and_its_dependents_are_skipped(tmp_path):
    from taco_bench.sweep.execute import NodeOutcome, execute

    spec = SweepSpec(methods=("paco",), protocols=("transfer-mt10",), seeds=(0,),
                     out=str(tmp_path), budget="smoke")
    failed = NodeOutcome("transfer-mt10-sac-smoke-s0", "failed")
    plan = {n.name: n for n in build_plan(spec)}
    outcome = execute(plan["transfer-mt10-paco-smoke-s0"], spec, failed)
    assert outcome.state == "skipped" and "transfer-mt10-sac-smoke-s0" in outcome.error
    assert not (tmp_path / "transfer-mt10").exists()


def test_without_seeds_each_protocol_plans_its_own_count_and_the_plan_has_totals(capsys):
    """transfer-mt10's 5 seeds stay 5 beside mtrl's 10 (the help says each its own)."""
    spec = dict(methods=("paco",), protocols=("transfer-mt10", "mtrl-mt10"), seeds=None,
                out="/tmp/x", budget="full")
    plan = build_plan(SweepSpec(**spec))
    transfers = [n for n in plan if n.protocol == "transfer-mt10" and n.method == "paco"]
    mtrl = [n for n in plan if n.protocol == "mtrl-mt10"]
    assert sorted(n.seeds for n in transfers) == [(s,) for s in range(5)]
    assert sorted(n.seeds for n in mtrl) == [(s,) for s in range(10)]
    assert sweep_main(["--methods", "paco", "--protocols", "transfer-mt10,mtrl", "--out",
                       "/tmp/x", "--dry-run"]) == 0
    # 10 x 20M (MTRL, 5 of them the sources) + 5 x 2 x 4 targets x 6M (paco and sac)
    assert "20 node(s), 440.0M env steps in all" in capsys.readouterr().out

"""Sweeps: the plan, and the same smoke grid through the local, Ray and submitit engines.

Ray runs a real two-node cluster on this machine (ray.cluster_utils.Cluster), started
and shut down by the test; one of its workers is SIGKILLed mid-run, by its PID.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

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
    sources = [n for n in plan.values() if n.kind == "source"]
    # transfer-mt10 and transfer-12 train taco's MT10 source alike: one node a seed
    assert sorted(n.seeds for n in sources) == [(0,), (1,)]
    baselines = [n for n in plan.values() if n.method == "sac"]
    assert len(baselines) == 4  # two protocols x two seeds, shared by taco and random
    transfer = plan["transfer-12-taco-smoke-s1"]
    assert set(transfer.needs) == {sources[1].name, "transfer-12-sac-smoke-s1"}
    assert not any("mtsac" in name and "transfer" in name for name in plan)
    order = list(plan)
    assert all(order.index(need) < order.index(name) for name, node in plan.items()
               for need in node.needs)
    stacked = build_plan(SweepSpec(**{**spec.as_dict(), "stack": True}))
    # one stack a cell, but for random, which cannot stack (it does not learn)
    assert {n.seeds for n in stacked if n.method != "random"} == {(0, 1)}
    assert {n.seeds for n in stacked if n.method == "random"} == {(0,), (1,)}


GRID = ["--methods", "paco,random", "--protocols", "transfer-mt10", "--seeds", "0-1",
        "--budget", "smoke"]


def evaluate_one_by_one(out: Path) -> None:
    for method in ("paco", "random"):
        for seed in ("0", "1"):
            done = subprocess.run([sys.executable, "-m", "taco_bench.evaluate", "--method",
                                   method, "--protocol", "transfer-mt10", "--budget", "smoke",
                                   "--seeds", seed, "--out", str(out)],
                                  capture_output=True, text=True, timeout=600)
            assert done.returncode == 0, done.stderr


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


@pytest.mark.slow
def test_a_ray_sweep_on_two_nodes_survives_a_killed_worker(tmp_path, reference):
    import ray
    from ray.cluster_utils import Cluster

    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
    cluster.add_node(num_cpus=1)
    out = tmp_path / "runs"
    driver = subprocess.Popen([sys.executable, "-m", "taco_bench.sweep", *GRID, "--engine",
                               "ray", "--address", cluster.address, "--out", str(out)],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        plan = build_plan(SweepSpec(methods=("paco", "random"), protocols=("transfer-mt10",),
                                    seeds=(0, 1), out=str(out), budget="smoke"))
        (source,) = [n for n in plan if n.kind == "source" and n.seeds == (0,)]
        pid_file = out / "sweep-logs" / f"{source.name}.pid"
        sources = out / "sources" / "paco" / "mt10" / "smoke"
        deadline, killed = time.time() + 300, None
        while time.time() < deadline and killed is None:  # mid-run: after a checkpoint
            checkpoints = list(sources.glob("seed-0-*/checkpoint.pt"))
            if pid_file.exists() and checkpoints:
                killed = int(pid_file.read_text())
                os.kill(killed, signal.SIGKILL)
            time.sleep(0.1)
        assert killed is not None, "the source run never reached its first checkpoint"
        output, _ = driver.communicate(timeout=600)
        assert driver.returncode == 0, output
        assert records(out) == reference  # the retried run resumed to the same numbers
        log = (out / "sweep-logs" / pid_file.with_suffix(".log").name).read_text()
        assert log.count("== source-paco") == 2 and "(started)" in log  # ran, then resumed
    finally:
        if driver.poll() is None:
            driver.kill()
        ray.shutdown()
        cluster.shutdown()


@pytest.mark.slow
def test_a_sweep_through_submitits_local_executor(tmp_path):
    out = tmp_path / "runs"
    assert sweep_main(["--methods", "random", "--protocols", "mtrl", "--seeds", "0",
                       "--budget", "smoke", "--engine", "slurm", "--slurm-cluster", "local",
                       "--out", str(out)]) == 0
    assert (out / "mtrl-mt10" / "random" / "smoke" / "seed-0" / "result.json").exists()
    assert list((out / "sweep-logs" / "submitit").glob("*_log.out"))  # submitit's own logs


def test_a_node_that_fails_fails_alone_and_its_dependents_are_skipped(tmp_path):
    from taco_bench.sweep.execute import execute

    spec = SweepSpec(methods=("paco",), protocols=("transfer-mt10",), seeds=(0,),
                     out=str(tmp_path), budget="smoke").as_dict()
    failed = {"name": "transfer-mt10-sac-smoke-s0", "state": "failed"}
    plan = {n.name: n.as_dict() for n in build_plan(SweepSpec(**spec))}
    outcome = execute(plan["transfer-mt10-paco-smoke-s0"], spec, failed)
    assert outcome["state"] == "skipped" and "transfer-mt10-sac-smoke-s0" in outcome["error"]
    assert not (tmp_path / "transfer-mt10").exists()

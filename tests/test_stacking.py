"""Seeds stacked in one update (--stack): the same numbers as lone seeds, lone files.

Stacked and lone seeds compute the same sums in other orders: a stacked update runs
the seeds' matmuls as one batched matmul (torch.func.vmap), and a batched GEMM does
not add its products in the order that one GEMM per seed does. So they agree to
float32 rounding, not bit for bit: after 5 updates, losses and parameters within
1e-5 relative (measured: at most 3e-6 over whole smoke runs). That holds for multi-head
SAC too, whose layers are batched matmuls either way: a batched matmul of S x T
matrices and one of T need not round alike (they do with MKL on Intel's AVX-512, they
do not with its AVX2 kernels on AMD Zen 2), so no test here asks for bit-identity.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from test_accelerator import filled_replay, small_card

from taco_bench.evaluate import main as evaluate_main
from taco_bench.logs.metrics_file import read_metrics
from taco_bench.loop.batch_layout import make_layout
from taco_bench.loop.stack import reconcile_pending
from taco_bench.methods.base import TransferSource
from taco_bench.runner.agents import build_agent, task_spec
from taco_bench.store.checkpoint import load_checkpoint, save_checkpoint
from taco_bench.store.run_files import PENDING

MT3 = ("reach", "push", "door-open")
RTOL = 1e-5
# Parameters after a few Adam steps: Adam divides each gradient by its own running
# size, so where a gradient is near zero a rounding-sized difference moves that step
# by a visible part of the learning rate (3e-4). Measured: at most 3.8e-6 (MOORE, with
# ATen's kernels pinned to no vector instruction set), 1e-5 is a thirtieth of a step.
PARAM_ATOL = 1e-5


def lone_and_stacked(method, spec, source=None, seeds=(0, 1)):
    card = small_card(method)
    build = lambda s: build_agent(card, spec, torch.device("cpu"), s, source=source)  # noqa: E731
    lone = [build(s) for s in seeds]
    stacked = [build(s) for s in seeds]
    return card, lone, stacked, type(stacked[0]).stack(stacked)


@pytest.mark.parametrize(("method", "transfer"), [
    ("sac", None), ("mtsac", None), ("mhsac", None), ("paco", None), ("taco", None),
    ("paco", "finetune"), ("paco", "fixed-phi"), ("anil", "finetune"),
    ("film", None), ("soft-module", None), ("care", None), ("moore", None)])
def test_a_stacked_update_gives_each_seed_its_lone_update(method, transfer):
    spec, source = task_spec(MT3[:1] if method == "sac" else MT3), None
    if transfer is not None:
        trained = build_agent(small_card(method), spec, torch.device("cpu"), 0)
        source = TransferSource(trained.state_dict(), spec, transfer)
        spec = spec.with_task("sweep", "")
    card, lone, stacked, learner = lone_and_stacked(method, spec, source)
    replays = [filled_replay(spec.num_tasks, "host") for _ in lone]
    probs = np.ones(spec.num_tasks) if transfer is None else [0] * (spec.num_tasks - 1) + [1]
    layout = make_layout(probs, card.config.batch_size)
    for step in range(5):
        if transfer is not None and step == 2:
            for agent in (*lone, *stacked):
                agent.end_exploration()
        batches = [replay.sample(layout) for replay in replays]
        expected = [agent.update(batch) for agent, batch in zip(lone, batches)]
        got = learner.update(batches, [True, True])
        for mine, theirs in zip(got, expected):
            for key in theirs:
                torch.testing.assert_close(mine[key], theirs[key], rtol=RTOL, atol=1e-6)
    for mine, theirs in zip(stacked, lone):
        a, b = mine.state_dict(), theirs.state_dict()
        assert a.keys() == b.keys() and a["optimizers"].keys() == b["optimizers"].keys()
        for name in b["modules"]:
            for key, value in b["modules"][name].items():
                torch.testing.assert_close(a["modules"][name][key], value, rtol=RTOL,
                                           atol=PARAM_ATOL)
        for part, state in b["optimizers"].items():
            assert a["optimizers"][part]["param_groups"] == state["param_groups"]
            for index, entry in state["state"].items():
                for key, value in entry.items():
                    assert a["optimizers"][part]["state"][index][key].shape == value.shape
        assert mine.updates == theirs.updates == 5


def test_a_stacked_seeds_checkpoint_resumes_a_lone_agent():
    """A seed's state from a stack loads into a lone agent of it, which then updates as
    the stacked seed does."""
    spec = task_spec(MT3)
    card, _, stacked, learner = lone_and_stacked("paco", spec)
    replays = [filled_replay(3, "host") for _ in stacked]
    layout = make_layout(np.ones(3), card.config.batch_size)
    for _ in range(3):
        learner.update([replay.sample(layout) for replay in replays], [True, True])
    lone = build_agent(card, spec, torch.device("cpu"), 1)
    lone.load_state_dict(stacked[1].state_dict())
    batches = [replay.sample(layout) for replay in replays]
    theirs = lone.update(batches[1])
    mine = learner.update(batches, [True, True])[1]
    for key in theirs:
        torch.testing.assert_close(mine[key], theirs[key], rtol=RTOL, atol=1e-6)


def test_an_inactive_seed_leaves_the_others_as_they_were():
    spec = task_spec(MT3)
    card, lone, stacked, learner = lone_and_stacked("mtsac", spec)
    replays = [filled_replay(3, "host") for _ in stacked]
    layout = make_layout(np.ones(3), card.config.batch_size)
    for _ in range(3):
        batches = [replay.sample(layout) for replay in replays]
        expected = lone[1].update(batches[1])
        got = learner.update(batches, [False, True])[1]
        for key in expected:
            torch.testing.assert_close(got[key], expected[key], rtol=RTOL, atol=1e-6)


def write_round(folder: Path, vstep: int, finished: bool = False, pending: bool = False):
    folder.mkdir(parents=True, exist_ok=True)
    save_checkpoint(folder / (PENDING if pending else "checkpoint.pt"),
                    {"vstep": vstep, "finished": finished})


def test_a_stack_stopped_mid_round_resumes_from_one_round(tmp_path):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    # killed while writing a round: a has its pending file, b not yet: undone
    write_round(a, 80), write_round(a, 160, pending=True), write_round(b, 80)
    reconcile_pending([a, b])
    assert load_checkpoint(a / "checkpoint.pt")["vstep"] == 80 and not (a / PENDING).exists()
    # killed while renaming: b already renamed, a not: finished
    write_round(a, 160, pending=True), write_round(b, 160)
    reconcile_pending([a, b])
    assert load_checkpoint(a / "checkpoint.pt")["vstep"] == 160
    # a seed that finished earlier (a transfer target at its threshold) is no obstacle
    write_round(c, 40, finished=True), write_round(a, 240, pending=True)
    write_round(b, 240, pending=True)
    reconcile_pending([a, b, c])
    assert [load_checkpoint(d / "checkpoint.pt")["vstep"] for d in (a, b, c)] == [240, 240, 40]


def comparable(run_dir: Path) -> list[dict]:
    clock = {"wall_time", "env_steps_per_s", "updates_per_s", "seconds", "git"}
    return [{k: v for k, v in line.items() if k not in clock}
            for line in read_metrics(run_dir / "metrics.jsonl")]


def successes_agree(a: dict[str, float], b: dict[str, float], episodes: int) -> bool:
    """Per-task success of a stacked and a lone seed's evaluation: their parameters agree
    to float32 rounding, so an episode's outcome can flip only where it ends within that
    of the success threshold: at most one episode of one task (equal, in practice)."""
    differ = [t for t in a if abs(a[t] - b[t]) > 1e-12]
    return a.keys() == b.keys() and len(differ) <= 1 and all(
        abs(a[t] - b[t]) <= 1 / episodes + 1e-12 for t in differ)


def run_dir(out: Path, seed: int, method: str = "mtsac") -> Path:
    return out / "mtrl-mt10" / method / "smoke" / f"seed-{seed}"


@pytest.mark.slow
def test_stacked_seeds_reproduce_lone_seeds_and_write_lone_files(tmp_path):
    common = ["--method", "mtsac", "--protocol", "mtrl", "--budget", "smoke", "--seeds", "0-1",
              "--vector-mode", "sync"]  # a stack's env workers: the next test
    assert evaluate_main([*common, "--out", str(tmp_path / "lone")]) == 0
    assert evaluate_main([*common, "--stack", "--out", str(tmp_path / "stacked")]) == 0
    for seed in (0, 1):
        lone, stacked = run_dir(tmp_path / "lone", seed), run_dir(tmp_path / "stacked", seed)
        assert sorted(p.name for p in lone.iterdir()) == sorted(p.name for p in stacked.iterdir())
        a, b = comparable(lone), comparable(stacked)
        assert [line["kind"] for line in a] == [line["kind"] for line in b]
        for x, y in zip(a, b):
            if x["kind"] == "eval":
                assert successes_agree(x["success"], y["success"], episodes=1)
            if x["kind"] == "train":
                for key, value in x["losses"].items():
                    assert y["losses"][key] == pytest.approx(value, rel=RTOL)
        lone_record = json.loads((lone / "result.json").read_text())
        record = json.loads((stacked / "result.json").read_text())
        assert record["execution"]["stacked"] == 2 and lone_record["execution"]["stacked"] is None
        assert record.keys() == lone_record.keys()
        assert successes_agree(record["metrics"]["success"], lone_record["metrics"]["success"],
                               episodes=1)


@pytest.mark.slow
def test_a_stack_gives_the_same_numbers_with_sync_and_async_envs(tmp_path):
    common = ["--method", "mhsac", "--protocol", "mtrl", "--budget", "smoke", "--seeds",
              "0-1", "--stack"]
    assert evaluate_main([*common, "--vector-mode", "sync", "--out", str(tmp_path / "s")]) == 0
    assert evaluate_main([*common, "--out", str(tmp_path / "a")]) == 0  # async: workers
    for seed in (0, 1):
        assert comparable(run_dir(tmp_path / "s", seed, "mhsac")) == comparable(
            run_dir(tmp_path / "a", seed, "mhsac"))


@pytest.mark.slow
def test_a_transfer_protocol_stacks(tmp_path, capsys):
    common = ["--method", "paco", "--protocol", "transfer-mt10", "--budget", "smoke",
              "--seeds", "0-1", "--vector-mode", "sync"]
    assert evaluate_main([*common, "--out", str(tmp_path / "lone")]) == 0
    # the stack starts from the lone runs' finished sources (the MTRL stage, whose
    # stacking is test_stacked_seeds_reproduce_lone_seeds_and_write_lone_files'), so
    # what is stacked here is the transfer: its targets and SAC-scratch baselines
    shutil.copytree(tmp_path / "lone" / "mtrl-mt10", tmp_path / "stacked" / "mtrl-mt10")
    assert evaluate_main([*common, "--stack", "--out", str(tmp_path / "stacked")]) == 0
    for seed in (0, 1):
        for method in ("paco", "sac"):  # the target stages and the SAC-scratch baseline
            path = f"transfer-mt10/{method}/smoke/seed-{seed}/result.json"
            lone = json.loads((tmp_path / "lone" / path).read_text())
            stacked = json.loads((tmp_path / "stacked" / path).read_text())
            for mine, theirs in zip(stacked["targets"], lone["targets"], strict=True):
                assert [p["env_steps"] for p in mine["curve"]] == [
                    p["env_steps"] for p in theirs["curve"]]
                assert all(successes_agree(p["success"], q["success"], episodes=2)
                           for p, q in zip(mine["curve"], theirs["curve"]))
            assert stacked["execution"]["stacked"] == 2


@pytest.mark.slow
def test_a_method_that_cannot_stack_runs_its_seeds_in_turn(tmp_path, capsys):
    assert evaluate_main(["--method", "taco-online", "--protocol", "mtrl", "--budget",
                          "smoke", "--seeds", "0-1", "--stack", "--vector-mode", "sync",
                          "--set", "total_env_steps=200", "--out", str(tmp_path)]) == 0
    assert "cannot stack its seeds" in capsys.readouterr().out
    record = json.loads((run_dir(tmp_path, 1, "taco-online") / "result.json").read_text())
    assert record["execution"]["stacked"] is None


LONGER = ["--set", "total_env_steps=400", "--set", "checkpoint_interval=80",
          "--set", "eval_interval=200"]  # stopped between its second checkpoint and its end


def stack_args(out: Path) -> list[str]:
    return ["--method", "mtsac", "--protocol", "mtrl", "--budget", "smoke", "--seeds", "0-1",
            "--stack", "--out", str(out), "--vector-mode", "sync",
            *LONGER]  # workers killed with a run: test_runner


@pytest.mark.slow
def test_a_killed_stack_resumes_to_the_uninterrupted_stack(tmp_path):
    # the reference and the resume in this process (torch's threads as the victim's,
    # OMP_NUM_THREADS from conftest); only the run that is killed needs a process
    assert evaluate_main(stack_args(tmp_path / "ref")) == 0
    victim = subprocess.Popen([sys.executable, "-m", "taco_bench.evaluate",
                               *stack_args(tmp_path / "killed")], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, start_new_session=True)
    checkpoint = run_dir(tmp_path / "killed", 1) / "checkpoint.pt"
    deadline = time.time() + 300
    while time.time() < deadline:  # kill it after its second checkpoint round
        if checkpoint.exists() and load_checkpoint(checkpoint)["vstep"] >= 80:
            break
        time.sleep(0.2)
    os.killpg(victim.pid, signal.SIGKILL)
    victim.wait()
    assert not load_checkpoint(checkpoint)["finished"]
    assert evaluate_main(["--resume", str(run_dir(tmp_path / "killed", 0))]) == 0
    for seed in (0, 1):  # --resume of one seed's folder resumed its whole stack
        assert comparable(run_dir(tmp_path / "killed", seed)) == comparable(
            run_dir(tmp_path / "ref", seed))

"""Issue 26, item 2: what a row proves, said and shown.

A record keeps and hashes the policies of evenly spaced evaluation points of each stage
(its snapshots), and --verify (submit's and the leaderboard's) evaluates them again
against the curve: exactly for a run on the CPU (an evaluation there is deterministic,
as the final policy's check has it), within the evaluation's sampling error (Fisher's
exact test) for a run on a GPU. The two
forgeries a hostile tester found, each with every hash recomputed, are refused by
--verify: a better curve written into metrics.jsonl, and an untrained network with a
fake curve that ends at that network's true success. submit without --verify says its
rows are self-reported; the board marks each row by what was checked of it.

All on a real full-budget record made in seconds: a copy of the cards whose mtrl-mt10
full budget is 800 env steps, evaluated every 160 on 2 goals per task, one seed.
"""

from __future__ import annotations

import itertools
import json
import math
import shutil
from pathlib import Path

import pytest
import torch
from conftest import tiny_stage

from taco_bench import leaderboard, submit
from taco_bench.cards.files import cards_root
from taco_bench.logs.lines import OpenHeader
from taco_bench.records.evidence_files import file_sha256
from taco_bench.runner.verification import ALPHA, GPU_RECHECK_FACTOR, fisher_p
from taco_bench.store.run_files import snapshot_file

TINY_FULL = tiny_stage(total_env_steps=800, eval_interval=160, eval_episodes_per_task=2,
                       checkpoint_interval=160)
SNAPSHOTS = [160, 320, 480, 640]  # 1/5 .. 4/5 of 800; the 5th point is the final policy
EPISODES = 10 * 2  # MT10's tasks x the evaluation episodes of each


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """A 32-wide network's matmuls on one thread (as nox's workers run them): two threads
    on a busy 2-core machine made the run 3x slower, the same numbers."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def cards(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("forgery-cards")
    for kind in ("envs", "protocols", "baselines"):
        shutil.copytree(cards_root() / kind, root / kind)
    path = root / "protocols" / "mtrl-mt10.toml"
    text = path.read_text().replace("seeds = 10", "seeds = 1")
    start, end = text.index("[full.train]"), text.index("[smoke.train]")
    path.write_text(text[:start] + TINY_FULL + "\n" + text[end:])
    return root


@pytest.fixture(scope="module")
def honest(cards, tmp_path_factory) -> Path:
    """The --out of a real full-budget mtsac run on the tiny card (seed 0)."""
    from taco_bench.evaluate import main as evaluate_main

    out = tmp_path_factory.mktemp("honest")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("TACO_BENCH_CARDS", str(cards))
        assert evaluate_main(["--method", "mtsac", "--protocol", "mtrl", "--budget", "full",
                              "--seeds", "0", "--vector-mode", "sync", "--out",
                              str(out)]) == 0
    return out


@pytest.fixture
def runs(honest, cards, tmp_path, monkeypatch) -> Path:
    """A copy of the honest run for a test to forge, with the tiny cards current."""
    monkeypatch.setenv("TACO_BENCH_CARDS", str(cards))
    shutil.copytree(honest, tmp_path / "runs")
    return tmp_path / "runs"


def run_dir(runs: Path) -> Path:
    return runs / "mtrl-mt10" / "mtsac" / "full" / "seed-0"


def submit_to(runs: Path, *extra: str, verifier=None) -> int:
    """submit; with ``verifier`` (and --verify), its stamps signed by the verifier, whom
    results/allowed_signers then lists."""
    root = runs.parent
    signing = verifier.flags() if verifier is not None else []
    status = submit.main([str(runs), "--results", str(root / "results"), "--policies",
                          str(root / "policies"), *extra, *signing])
    if verifier is not None and status == 0:
        verifier.trust(root / "results")
    return status


def lb_verify(root: Path, verifier) -> int:
    verifier.trust(root / "results")
    return leaderboard.main(["--results", str(root / "results"), "--verify",
                             str(root / "policies"), *verifier.flags()])


def mark(root: Path) -> str:
    """The 'checked' cell of mtsac's mtrl-mt10 row on the page the results give."""
    page = leaderboard.render(root / "results")
    section = page.split("\n## mtrl-mt10\n", 1)[1]
    row = next(line for line in section.splitlines() if line.startswith("| mtsac |"))
    # what was checked; a "≠ lock" mark says which torch this test's environment has
    # (tests/test_results.py tests that mark), which is not what these tests are about
    return row.split(" | ")[2].split(" **≠ lock:**")[0]


def rewrite(folder: Path, curve: list[dict]) -> None:
    """The forger's pen: metrics.jsonl's eval lines and the record say ``curve``, and
    every hash of the record is recomputed from the folder's files as they now are."""
    metrics = folder / "metrics.jsonl"
    lines = [json.loads(line) for line in metrics.read_text().splitlines()]
    said = {point["env_steps"]: point["success"] for point in curve}
    for line in lines:
        if line["kind"] == "eval":
            line["success"] = said[line["env_steps"]]
            line["mean_success"] = sum(line["success"].values()) / len(line["success"])
    metrics.write_text("".join(json.dumps(line) + "\n" for line in lines))
    path = folder / "result.json"
    record = json.loads(path.read_text())
    record["curve"] = curve
    record["metrics"]["success"] = dict(curve[-1]["success"])
    record["metrics"]["mean_success"] = (sum(curve[-1]["success"].values())
                                         / len(curve[-1]["success"]))
    evidence = record["evidence"]["final"]
    evidence["metrics"] = file_sha256(metrics)
    evidence["policy"] = file_sha256(folder / "policy.pt")
    evidence["snapshots"] = {str(step): file_sha256(snapshot_file(folder, step))
                             for step in SNAPSHOTS}
    path.write_text(json.dumps(record))


def curve_of(folder: Path) -> list[dict]:
    return json.loads((folder / "result.json").read_text())["curve"]


# -- the test itself ----------------------------------------------------------------------
def test_fisher_refuses_an_honest_count_at_most_alpha_of_the_time():
    """The false-refusal rate, exactly: two independent evaluations of one policy (the
    worst case of another machine's rounding; on the run's own kernels the two are equal),
    for any success probability, are refused at alpha at most alpha of the time."""
    assert fisher_p(10, 0, 10) == pytest.approx(2 / math.comb(20, 10))  # the textbook value
    assert fisher_p(12, 12, 20) == pytest.approx(1.0)
    n = EPISODES
    for p in (0.02, 0.1, 0.3, 0.5, 0.8, 0.97):
        binom = [math.comb(n, k) * p**k * (1 - p) ** (n - k) for k in range(n + 1)]
        refused = sum(binom[a] * binom[b] for a, b in itertools.product(range(n + 1), repeat=2)
                      if fisher_p(a, b, n) < ALPHA)
        assert refused <= ALPHA, p
    assert fisher_p(EPISODES, 3, EPISODES) < ALPHA / len(SNAPSHOTS)  # 20/20 against 3/20


def test_fisher_on_a_gpu_runs_recheck_refuses_an_honest_count_at_most_alpha_of_the_time():
    """A GPU run's snapshot is held against an evaluation on GPU_RECHECK_FACTOR times as
    many goals the run never used: two independent evaluations of one policy (the goals of
    a task are exchangeable, drawn by the seed's permutation), of n and 4n episodes. Its
    false-refusal rate, exactly, for any success probability, is at most alpha; and the
    larger recheck refuses claims the equal-sized one let through."""
    n, m = EPISODES, GPU_RECHECK_FACTOR * EPISODES
    assert fisher_p(3, 4, 10, 10) == fisher_p(3, 4, 10)  # the equal-sized case, unchanged
    assert fisher_p(2, 0, 2, 8) == pytest.approx(1 / math.comb(10, 2))  # both successes in the 2
    for p in (0.02, 0.1, 0.3, 0.5, 0.8, 0.97):
        first = [math.comb(n, k) * p**k * (1 - p) ** (n - k) for k in range(n + 1)]
        second = [math.comb(m, k) * p**k * (1 - p) ** (m - k) for k in range(m + 1)]
        refused = sum(first[a] * second[b] for a in range(n + 1) for b in range(m + 1)
                      if fisher_p(a, b, n, m) < ALPHA)
        assert refused <= ALPHA, p
    alpha = ALPHA / 4  # an MT10 record's 4 snapshots
    # SUBMITTING.md's bounds: a policy at 20/50, claims of 50 episodes accepted up to
    # 38 against 50 episodes, up to 34 against 200 (MT10's 5 goals a task, x4)
    assert max(s for s in range(51) if fisher_p(s, 20, 50) >= alpha) == 38
    assert max(s for s in range(51) if fisher_p(s, 80, 50, 200) >= alpha) == 34
    # a transfer target (10 episodes, 16 snapshots) whose policy has none: 9, then 5
    alpha = ALPHA / 16
    assert max(s for s in range(11) if fisher_p(s, 0, 10) >= alpha) == 9
    assert max(s for s in range(11) if fisher_p(s, 0, 10, 40) >= alpha) == 5


# -- an honest record ---------------------------------------------------------------------
def test_a_record_keeps_its_snapshots_and_verify_stamps_its_row(runs, capsys, verifier):
    folder = run_dir(runs)
    record = json.loads((folder / "result.json").read_text())
    assert record["schema_version"] == 3
    assert sorted(map(int, record["evidence"]["final"]["snapshots"])) == SNAPSHOTS
    for step in SNAPSHOTS:
        assert record["evidence"]["final"]["snapshots"][str(step)] == file_sha256(
            folder / "snapshots" / f"{step}.pt")

    assert submit_to(runs) == 0
    assert "self-reported" in capsys.readouterr().out
    root = runs.parent
    published = root / "policies" / "mtrl-mt10" / "mtsac" / "seed-0"
    assert sorted(p.name for p in published.iterdir()) == [
        "final.pt", *(f"final@{step}.pt" for step in SNAPSHOTS)]
    assert mark(root) == "consistency-checked only"

    assert lb_verify(root, verifier) == 0
    assert "stamped the 1 record(s)" in capsys.readouterr().out
    assert mark(root).startswith("re-evaluated: `leaderboard --verify`, taco-bench ")
    assert mark(root).endswith(f", signed by {verifier.name}")

    path = root / "results" / "mtrl-mt10" / "mtsac" / "seed-0.json"
    edited = json.loads(path.read_text())
    # a record changed since its re-evaluation loses the mark
    edited["created"] = "2026-12-20T00:00:00+00:00"
    path.write_text(json.dumps(edited))
    assert mark(root) == "consistency-checked only"


# -- the two forgeries ----------------------------------------------------------------------
def test_a_better_curve_with_its_hashes_recomputed_is_refused_by_verify(runs, capsys, verifier):
    """Forgery 1: metrics.jsonl and the record say every task succeeded at every point
    before the end (the final point, whose policy --verify has always re-evaluated,
    is left true), and the record's hashes are recomputed."""
    folder = run_dir(runs)
    curve = curve_of(folder)
    for point in curve[1:-1]:
        point["success"] = {task: 1.0 for task in point["success"]}
    rewrite(folder, curve)

    assert submit_to(runs) == 0  # consistent with itself and its files: self-reported
    assert "self-reported" in capsys.readouterr().out
    root = runs.parent
    assert mark(root) == "consistency-checked only"
    assert lb_verify(root, verifier) == 1  # the published snapshots are not that curve's
    err = capsys.readouterr().err
    assert "mtrl-mt10/mtsac/seed-0: curve (final) at 160 env steps: the curve says " \
           "button-press-topdown 1.00" in err
    assert "an evaluation on the CPU is deterministic" in err
    assert "the policy re-evaluated gives" not in err  # the final point is true
    assert mark(root) == "consistency-checked only"  # no stamp

    shutil.rmtree(root / "results")
    shutil.rmtree(root / "policies")
    assert submit_to(runs, "--verify", verifier=verifier) == 1
    err = capsys.readouterr().err
    assert "nothing was written" in err and "curve (final) at 640 env steps" in err
    assert not (root / "results").exists()


def test_an_untrained_network_with_a_fake_curve_ending_at_its_success_is_refused(runs, capsys):
    """Forgery 2: an untrained network as the final policy and as every snapshot (the
    forger has no other), and a curve that climbs to the full budget and ends at that
    network's true success, so that the final policy re-evaluates exactly."""
    from taco_bench.cards.plan import plan_budget
    from taco_bench.cards.protocols import load_protocol
    from taco_bench.methods.registry import get_method
    from taco_bench.runner.agents import build_agent, task_spec
    from taco_bench.runner.stages import evaluate_agent
    from taco_bench.store.checkpoint import save_checkpoint

    folder = run_dir(runs)
    record = json.loads((folder / "result.json").read_text())
    protocol = load_protocol("mtrl-mt10")
    tasks = tuple(record["env"]["tasks"])
    plan = plan_budget(protocol, "full", get_method("mtsac").card()).train.for_seed(0).on_env(
        "mtrl", record["env"]["id"], tasks)
    untrained = build_agent(plan.card, task_spec(tasks), torch.device("cpu"), 12345)
    true = evaluate_agent(untrained, plan, "sync", torch.device("cpu")).per_task()
    for path in [folder / "policy.pt", *(snapshot_file(folder, s) for s in SNAPSHOTS)]:
        save_checkpoint(path, {"policy": untrained.policy_state(), "eval": {}})
    climb = [0.5, 1.0, 1.0, 1.0]  # whole numbers of its 2 episodes per task
    curve = [{"env_steps": 0, "success": dict(true)},
             *({"env_steps": step, "success": {task: rate for task in tasks}}
               for step, rate in zip(SNAPSHOTS, climb)),
             {"env_steps": 800, "success": dict(true)}]
    assert sum(true.values()) * 2 <= 3  # an untrained network: far below the fake climb
    rewrite(folder, curve)

    assert submit_to(runs) == 0  # self-reported, it passes
    capsys.readouterr()
    root = runs.parent
    shutil.rmtree(root / "results")
    shutil.rmtree(root / "policies")
    assert submit_to(runs, "--verify") == 1
    err = capsys.readouterr().err
    assert "the policy re-evaluated gives" not in err  # the final policy is what it says
    for step in SNAPSHOTS:  # ...its snapshots are not the curve's (at 160 env steps too:
        # 10 of 20 against a few, within sampling error, but not the same numbers)
        assert f"curve (final) at {step} env steps: the curve says " in err


def test_a_curve_one_episode_better_than_its_snapshot_is_refused(runs, capsys, verifier):
    """The slack a sampling-error test leaves (one successful episode more than the
    policy kept there has, at one point, with every hash recomputed) is refused: on the
    CPU a snapshot re-evaluates to its curve point exactly."""
    folder = run_dir(runs)
    curve = curve_of(folder)
    point = curve[2]  # a snapshot point (320 env steps)
    task = min(point["success"], key=point["success"].get)
    point["success"][task] += 0.5  # one of its 2 episodes
    rewrite(folder, curve)
    assert submit_to(runs) == 0  # self-reported, it passes
    capsys.readouterr()
    assert lb_verify(runs.parent, verifier) == 1
    err = capsys.readouterr().err
    assert f"curve (final) at {point['env_steps']} env steps: the curve says " in err
    assert err.count("curve (final) at") == 1  # the other points are the policies' own


def label_as_gpu(folder: Path) -> None:
    """The record and its metrics header say the run was on a GPU (every hash
    recomputed): what a GPU run's record says, and what a forger may claim for slack."""
    metrics = folder / "metrics.jsonl"
    lines = [json.loads(line) for line in metrics.read_text().splitlines()]
    for line in lines:
        if "device" in line:
            line["device"] = "cuda:0"
    metrics.write_text("".join(json.dumps(line) + "\n" for line in lines))
    path = folder / "result.json"
    record = json.loads(path.read_text())
    record["device"] = "cuda:0"
    record["evidence"]["final"]["metrics"] = file_sha256(metrics)
    path.write_text(json.dumps(record))


def test_a_gpu_runs_curve_is_held_against_goals_it_never_saw(runs, capsys, verifier):
    """A GPU run's snapshots are evaluated on 4x as many goals the run did not evaluate on
    (SUBMITTING.md: an evaluation there may tip an episode): its honest curve passes, and
    a curve claiming every episode where the policy has few is refused, naming the
    evaluation it was held against."""
    folder = run_dir(runs)
    label_as_gpu(folder)
    assert submit_to(runs, "--dry-run", "--verify") == 0
    out = capsys.readouterr().out
    assert ("the snapshots within sampling error of an evaluation on 4x as many goals the "
            "run did not use (a GPU run)") in out

    curve = curve_of(folder)
    point = curve[2]  # a snapshot point (320 env steps)
    point["success"] = {task: 1.0 for task in point["success"]}
    rewrite(folder, curve)
    assert submit_to(runs, "--dry-run", "--verify") == 1
    err = capsys.readouterr().err
    assert f"curve (final) at {point['env_steps']} env steps: the curve says 20/20 " in err
    assert (f"evaluated on {GPU_RECHECK_FACTOR * EPISODES} goals the run did not evaluate "
            "on, has ") in err
    assert err.count("curve (final) at") == 1


def board_row(root: Path) -> list[str]:
    """The cells of mtsac's mtrl-mt10 row (its numbers and marks)."""
    section = leaderboard.render(root / "results").split("\n## mtrl-mt10\n", 1)[1]
    row = next(line for line in section.splitlines() if line.startswith("| mtsac |"))
    return row.split(" | ")


def test_a_point_between_the_snapshots_is_unchecked_and_no_number_on_the_board_reads_it(
        runs, tmp_path, capsys, verifier):
    """The bound of what --verify proves of a curve: the points it keeps no policy for
    (here the untrained evaluation at 0 env steps; at the full budget every point but
    the 4 snapshots and the final) are not re-evaluated, so a forged one passes; but an
    MTRL row's numbers are not read from them (SUBMITTING.md: fixed-Phi's n is)."""
    honest = tmp_path / "honest"
    shutil.copytree(runs.parent, honest)
    assert submit_to(honest / "runs", "--verify", verifier=verifier) == 0
    folder = run_dir(runs)
    curve = curve_of(folder)
    assert curve[0]["env_steps"] == 0 and 0 not in SNAPSHOTS
    curve[0]["success"] = {task: 1.0 for task in curve[0]["success"]}
    rewrite(folder, curve)
    assert submit_to(runs, "--verify", verifier=verifier) == 0  # not re-evaluated: passes
    capsys.readouterr()
    assert board_row(runs.parent)[1:] == board_row(honest)[1:]


def test_a_curve_its_snapshots_really_had_passes_and_the_board_says_what_that_proves(
        runs, capsys, verifier):
    """What cannot be refused: snapshots of policies that really had the curve's
    successes, whatever trained them. Here the same run's policies, relabelled: its
    curve is theirs, so --verify passes; the board says what that does and does not
    prove (no check proves the training budget)."""
    assert submit_to(runs, "--verify", verifier=verifier) == 0
    assert "the training budget stays self-reported" in capsys.readouterr().out
    root = runs.parent
    assert mark(root).startswith("re-evaluated: `submit --verify`, taco-bench ")
    page = leaderboard.render(root / "results")
    assert "No check proves the training budget" in page
    assert "*consistency-checked only*:" in page and "*re-evaluated*:" in page


def test_a_record_of_the_schema_before_snapshots_is_refused_and_marked(runs, capsys, verifier):
    """An old record (schema 2: no snapshots): submit refuses it in one line naming the
    reason; in results/ already, leaderboard --verify refuses it with why (no
    traceback) and its row stays consistency-checked only."""
    folder = run_dir(runs)
    path = folder / "result.json"
    record = json.loads(path.read_text())
    record["schema_version"] = 2
    del record["evidence"]["final"]["snapshots"]
    path.write_text(json.dumps(record))
    assert submit_to(runs) == 1
    assert "keeps no snapshot policies, so its curve cannot be re-evaluated" in (
        capsys.readouterr().err)

    root = runs.parent
    results = root / "results" / "mtrl-mt10" / "mtsac"
    results.mkdir(parents=True)
    (results / "seed-0.json").write_text(json.dumps(record))
    published = root / "policies" / "mtrl-mt10" / "mtsac" / "seed-0"
    published.mkdir(parents=True)
    shutil.copy(folder / "policy.pt", published / "final.pt")
    assert lb_verify(root, verifier) == 1  # refused by the checks every build runs
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert (f"refused {results / 'seed-0.json'}: evidence: a record of schema 2 keeps no "
            "snapshot policies" in err)
    assert not (results / "verified.json").exists()


# -- fixed-Phi: its n is read from the curve ------------------------------------------------
def test_the_points_a_stage_keeps_add_n_where_it_trains_past_the_threshold():
    """cards.protocols.kept_points: the schedule's snapshots, and n where the stage
    trains on past it (fixed-Phi's targets); not where n is the end (a finetune target
    stops there: its final policy) nor in a stage that keeps no snapshots (smoke)."""
    from taco_bench.cards.protocols import kept_points

    schedule = [160, 320, 480, 640]
    assert kept_points(800, 160, 800) == schedule  # MTRL: no threshold
    assert kept_points(800, 160, 800, reached=80) == [80, *schedule]  # fixed-Phi
    assert kept_points(800, 160, 800, reached=320) == schedule  # a snapshot already
    assert kept_points(800, 160, 240, reached=240) == [160]  # finetune: stopped at n
    assert kept_points(200, 200, 200, reached=0) == []  # a smoke stage keeps none


def test_a_stage_that_trains_past_its_threshold_keeps_its_policy_at_n(tmp_path):
    """The loop keeps the policy of the evaluation that first reached the threshold, in
    a stage that trains on past it (its n is read from the curve there, and --verify
    re-evaluates every kept point as it does the snapshots): Meta-World's scripted reach
    policy as a method reaches 0.9 at its first evaluation, 0 env steps."""
    from taco_bench.cards.plan import bench_plan
    from taco_bench.cards.protocols import Stage
    from taco_bench.envs.registration import single_task_id
    from taco_bench.experts import expert_policy
    from taco_bench.loop.drive import train_stage
    from taco_bench.loop.stage_loop import StageRun
    from taco_bench.methods.random_agent import RandomMethod
    from taco_bench.methods.registry import get_method
    from taco_bench.runner.agents import build_agent, task_spec

    class ReachExpert(RandomMethod):
        def act(self, obs, task_ids, deterministic):
            acts = expert_policy(("reach",))(obs.numpy(), task_ids.numpy())
            return torch.as_tensor(acts, dtype=torch.float32)

    stage = Stage(total_env_steps=300, num_envs=1, episode_length=100,
                  exploration_env_steps=0, eval_interval=60, eval_episodes_per_task=1,
                  checkpoint_interval=300)
    card = get_method("random").card()
    plan = bench_plan(stage, card, 0, single_task_id("reach"), ("reach",), threshold=0.9)
    random_agent = build_agent(card, task_spec(("reach",)), torch.device("cpu"), 0)
    agent = ReachExpert(random_agent.config, random_agent.spec, torch.device("cpu"), 0)
    outcome = train_stage(StageRun(plan=plan, agent=agent, run_dir=tmp_path / "run",
                                   device=torch.device("cpu"), vector_mode="sync",
                                   header=OpenHeader({"test": "kept at n"})))
    assert outcome.reached_at == 0 and outcome.env_steps == 300  # trained on past n
    kept = sorted(int(p.stem) for p in (tmp_path / "run" / "snapshots").iterdir())
    assert kept == [0, *plan.snapshot_steps] == [0, 60, 120, 180, 240]

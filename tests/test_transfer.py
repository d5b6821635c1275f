"""The transfer phase: ANIL's frozen trunk, and transfer protocols end to end."""

from __future__ import annotations

import json

import pytest
import torch

from taco_bench.methods.anil import ANIL
from taco_bench.methods.base import Batch, TaskSpec, TransferSource
from taco_bench.methods.sac import SACConfig
from taco_bench.store.checkpoint import load_checkpoint

CONFIG = SACConfig(batch_size=24, hidden_sizes=(16, 16), replay_capacity=100)
SPEC = TaskSpec(39, 4, ("a", "b", "c"))


def batch(task, seed=0):
    g = torch.Generator().manual_seed(seed)
    return Batch(obs=torch.randn(1, 8, 39, generator=g),
                 action=torch.rand(1, 8, 4, generator=g) * 2 - 1,
                 reward=torch.rand(1, 8, generator=g), next_obs=torch.randn(1, 8, 39, generator=g),
                 terminated=torch.zeros(1, 8), chunk_task=torch.tensor([task]),
                 chunk_valid=torch.ones(1))


def test_anil_freezes_the_trunk_and_learns_a_new_head():
    source = ANIL(CONFIG, SPEC, torch.device("cpu"), 0)
    for seed in range(3):
        source.update(batch(seed % 3, seed))
    agent = ANIL.from_source(CONFIG, SPEC.with_task("d"),
                             TransferSource(source.state_dict(), SPEC, "finetune"),
                             torch.device("cpu"), 1)
    *trunk, head = agent.actor.layers
    *source_trunk, source_head = source.actor.layers
    frozen = [p.detach().clone() for layer in trunk for p in layer.parameters()]
    assert all(torch.equal(a, b) for a, b in zip(
        frozen, [p for layer in source_trunk for p in layer.parameters()]))
    assert torch.equal(head.weight[:3], source_head.weight)
    new_head = head.weight[3].detach().clone()
    for seed in range(3):
        agent.update(batch(3, seed))
    assert all(torch.equal(a, b) for a, b in zip(
        frozen, [p for layer in trunk for p in layer.parameters()]))
    assert not torch.equal(head.weight[3], new_head)
    assert torch.equal(head.weight[:3], source_head.weight)  # other heads get no data


@pytest.mark.slow
def test_taco_transfer_end_to_end_its_source_the_mtrl_run_of_the_same_stage(smoke_runs,
                                                                             capsys):
    """The source stage of transfer-mt10 (and transfer-12) is mtrl-mt10's training stage
    (cards/twins.py): one run serves all three, whichever comes first."""
    from taco_bench.evaluate import main as evaluate_main

    first = smoke_runs.get("taco", "transfer-mt10")
    mtrl_run = smoke_runs.out / "mtrl-mt10" / "taco" / "smoke" / "seed-0"
    assert f"source policy: {mtrl_run} " in first
    # the costs against SAC-scratch, each with its numbers or why it has none (at the
    # smoke budget neither reaches 0.9: "transfer costs undefined: neither reached 0.9")
    assert "SAC-scratch" in first and "transfer cost" in first
    assert "mt10 -> sweep" in first
    assert not (smoke_runs.out / "sources" / "taco" / "mt10").exists()  # no run of its own
    record = json.loads((smoke_runs.out / "transfer-mt10" / "taco" / "smoke" / "seed-0"
                         / "result.json").read_text())
    assert {t["source_run"]["dir"] for t in record["targets"]} == {str(mtrl_run)}
    second = smoke_runs.get("taco", "transfer-12")
    assert "training it first" not in second and f"source policy: {mtrl_run} " in second
    assert evaluate_main(["--method", "taco", "--protocol", "mtrl-mt10", "--budget", "smoke",
                          "--vector-mode", "sync", "--out", str(smoke_runs.out)]) == 0
    assert "already holds this finished run" in capsys.readouterr().out  # nothing trained


@pytest.mark.slow
def test_fixed_phi_keeps_the_source_phi_through_a_run(smoke_runs):
    smoke_runs.get("paco", "fixed-phi")
    out = smoke_runs.out
    run_dir = out / "fixed-phi" / "paco" / "smoke" / "seed-0"
    for source_set, task in (("reach-door-drawer", "drawer-close"),
                             ("window-door", "door-close")):
        (source,) = (out / "sources" / "paco" / source_set / "smoke").glob("seed-0-*")
        target = run_dir / task
        phi = load_checkpoint(source / "best.pt")["agent"]["modules"]["actor"]
        after = load_checkpoint(target / "checkpoint.pt")["agent"]["modules"]["actor"]
        assert all(torch.equal(phi[k], after[k]) for k in phi)


def test_source_for_a_protocol_with_two_sources_is_refused(tmp_path, capsys):
    from taco_bench.evaluate import main

    assert main(["--method", "taco", "--protocol", "transfer-3to1", "--budget", "smoke",
                 "--source", str(tmp_path), "--out", str(tmp_path)]) == 2
    assert "2 source sets" in capsys.readouterr().err


def test_the_scratch_baseline_a_transfer_ran_is_reported_not_rerun(tmp_path, capsys):
    """random's transfer runs SAC-scratch for its costs; asking for sac then reports that
    run, while the same folder asked for with other overrides stays an error."""
    from taco_bench.evaluate import main

    out = str(tmp_path / "runs")
    common = ["--protocol", "transfer-mt10", "--budget", "smoke", "--out", out]
    assert main(["--method", "random", *common, "--set", "eval_episodes_per_task=1"]) == 0
    printed = capsys.readouterr().out
    assert "the transfer cost needs sac" in printed
    run_dir = tmp_path / "runs" / "transfer-mt10" / "sac" / "smoke" / "seed-0"
    saved = (run_dir / "result.json").read_bytes()
    # random's stage override went to the baseline, so this is the very same request
    assert main(["--method", "sac", *common, "--set", "eval_episodes_per_task=1"]) == 0
    assert "already holds this finished run" in capsys.readouterr().out
    assert (run_dir / "result.json").read_bytes() == saved
    assert main(["--method", "sac", *common]) == 3
    assert "already holds a run" in capsys.readouterr().err


@pytest.mark.slow
def test_the_csv_export_carries_budget_overrides_and_each_targets_outcome(smoke_runs, tmp_path):
    import csv

    from taco_bench.export import main as export_main

    smoke_runs.get("taco", "transfer-mt10")
    run = smoke_runs.out / "transfer-mt10" / "taco" / "smoke" / "seed-0"
    record = json.loads((run / "result.json").read_text())
    table = tmp_path / "t.csv"
    assert export_main([str(run), "--csv", str(table)]) == 0
    with open(table, newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert {(r["budget"], r["overrides"]) for r in rows} == {("smoke", "{}")}
    for target in record["targets"]:
        mine = {r["metric"]: r["value"] for r in rows
                if r["task"] == target["task"] and r["metric"].startswith("transfer/")}
        assert mine["transfer/reached"] == str(float(target["reached"]))
        assert mine["transfer/n"] == ("" if target["n"] is None else str(float(target["n"])))
        assert set(mine) == {f"transfer/{k}" for k in ("n", "reached", "transfer_cost",
                                                        "relative_transfer_cost",
                                                        "final_success")}

"""Result records, the leaderboard and submissions, from real (smoke) run records."""

from __future__ import annotations

import copy
import json
import shutil
from pathlib import Path

import pytest

from taco_bench import leaderboard, submit
from taco_bench.cards.protocols import load_protocol
from taco_bench.methods.registry import get_method
from taco_bench.results import ResultError, read_record, validate_record
from taco_bench.runner.protocol import RunRequest, run_protocol


@pytest.fixture(scope="module")
def smoke_records(tmp_path_factory):
    """Real records: random on an MTRL and a transfer protocol, at the smoke budget."""
    out = tmp_path_factory.mktemp("runs")
    records = {}
    for protocol in ("mtrl-mt10", "transfer-3to1"):
        request = RunRequest(method=get_method("random"), protocol=load_protocol(protocol),
                             budget="smoke", seed=0, out=out, device="cpu",
                             vector_mode="sync")
        records[protocol] = json.loads(json.dumps(run_protocol(request)))  # as on disk
    return records


def as_full(record, seed, method=None, success=None):
    """A full-budget variant of a smoke record (to exercise the machinery only)."""
    record = copy.deepcopy(record)
    record["budget"], record["seed"] = "full", seed
    if method is not None:
        entry = get_method(method)
        record["method"] = {**record["method"], "name": method, "hash": entry.card().hash}
    if success is not None:
        record["metrics"]["success"] = {t: success for t in record["metrics"]["success"]}
        record["metrics"]["mean_success"] = success
    return record


def write(root: Path, record, name="result.json"):
    path = root / record["protocol"]["name"] / record["method"]["name"] / f"seed-{record['seed']}"
    path.mkdir(parents=True, exist_ok=True)
    (path / name).write_text(json.dumps(record))
    return path / name


# -- the validator -------------------------------------------------------------------------
def test_a_real_record_validates(smoke_records):
    for record in smoke_records.values():
        validate_record(record)
        assert record["versions"]["metaworld"] == "3.1.1"
        assert record["protocol"]["hash"].startswith("sha256:")


@pytest.mark.parametrize(("edit", "field", "reason"), [
    (lambda r: r.pop("seed"), "seed", "missing"),
    (lambda r: r.update(seed="zero"), "seed", "expected int"),
    (lambda r: r.update(schema_version=99), "schema_version", "reads version 1"),
    (lambda r: r["metrics"]["success"].update(reach=1.5), "metrics.success.reach", "[0, 1]"),
    (lambda r: r.update(budget="huge"), "budget", "'full' or 'smoke'"),
    (lambda r: r["versions"].pop("mujoco"), "versions.mujoco", "missing"),
    (lambda r: r.update(curve=[]), "curve", "non-empty"),
])
def test_the_validator_names_field_and_reason(smoke_records, edit, field, reason):
    record = copy.deepcopy(smoke_records["mtrl-mt10"])
    edit(record)
    with pytest.raises(ResultError) as info:
        validate_record(record, "r.json")
    assert info.value.field == field and reason in info.value.reason


def test_transfer_targets_are_validated(smoke_records):
    record = copy.deepcopy(smoke_records["transfer-3to1"])
    record["targets"][0]["reached"] = True
    with pytest.raises(ResultError, match=r"targets\[0\]\.n: a reached target needs n"):
        validate_record(record)
    record["targets"][0].update(reached=True, n=10**9)
    with pytest.raises(ResultError, match="exceeds the step cap"):
        validate_record(record)


def test_unreadable_files_are_reported(tmp_path):
    path = tmp_path / "r.json"
    path.write_text("{not json")
    with pytest.raises(ResultError, match="not valid JSON"):
        read_record(path)


# -- the leaderboard -----------------------------------------------------------------------
def results_tree(root: Path, smoke_records) -> Path:
    base = smoke_records["mtrl-mt10"]
    for seed in range(3):
        for method, success in (("mtsac", 0.2 + 0.1 * seed), ("paco", 0.6 + 0.1 * seed)):
            record = as_full(base, seed, method, success)
            target = root / "mtrl-mt10" / method / f"seed-{seed}.json"
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_text(json.dumps(record))
    return root


def test_leaderboard_rows_are_deterministic(tmp_path, smoke_records):
    root = results_tree(tmp_path / "results", smoke_records)
    page = leaderboard.render(root)
    assert page == leaderboard.render(root)
    row = next(line for line in page.splitlines() if line.startswith("| paco |"))
    assert "| 3 | 70.0 ± 8.2 |" in row and "| 1.00 |" in row  # P(paco > mtsac) = 1
    assert "TaCo — *reported (Meta-World v2), tab:MT10*" in page
    assert "no full-budget results yet" in page  # the other protocols


def test_leaderboard_refuses_smoke_and_misplaced_records(tmp_path, smoke_records):
    root = tmp_path / "results"
    bad = root / "mtrl-mt10" / "random" / "seed-0.json"
    bad.parent.mkdir(parents=True)
    bad.write_text(json.dumps(smoke_records["mtrl-mt10"]))
    with pytest.raises(ResultError, match="smoke-budget records never enter"):
        leaderboard.render(root)
    bad.write_text(json.dumps(as_full(smoke_records["mtrl-mt10"], 4)))
    with pytest.raises(ResultError, match=r"belongs in results/mtrl-mt10/random/seed-4\.json"):
        leaderboard.render(root)


def test_leaderboard_check_mode(tmp_path, smoke_records):
    root = results_tree(tmp_path / "results", smoke_records)
    page = tmp_path / "leaderboard.md"
    assert leaderboard.main(["--results", str(root), "--out", str(page), "--check"]) == 1
    assert leaderboard.main(["--results", str(root), "--out", str(page)]) == 0
    assert leaderboard.main(["--results", str(root), "--out", str(page), "--check"]) == 0


def test_the_committed_leaderboard_is_what_the_results_give():
    assert (leaderboard.REPO / "leaderboard.md").read_text() == leaderboard.render(
        leaderboard.REPO / "results")


# -- submissions -----------------------------------------------------------------------------
def full_run_dir(root: Path, smoke_records, seeds=10, method="mtsac") -> Path:
    for seed in range(seeds):
        write(root, as_full(smoke_records["mtrl-mt10"], seed, method, 0.5))
    return root


def test_a_complete_submission_is_accepted(tmp_path, smoke_records):
    runs = full_run_dir(tmp_path / "runs", smoke_records)
    results = tmp_path / "results"
    assert submit.main([str(runs), "--results", str(results)]) == 0
    written = sorted(p.name for p in (results / "mtrl-mt10" / "mtsac").iterdir())
    assert written == [f"seed-{i}.json" for i in range(10)]
    leaderboard.render(results)  # and the leaderboard takes them


def test_compiled_and_stacked_records_are_accepted(tmp_path, smoke_records):
    """--compile and --stack change speed, not numbers: unlike --set, submit takes them."""
    runs = tmp_path / "runs"
    for seed in range(10):
        record = as_full(smoke_records["mtrl-mt10"], seed, "mtsac", 0.5)
        record["execution"] = {"compile": "reduce-overhead", "stacked": 10}
        write(runs, record)
    assert submit.main([str(runs), "--results", str(tmp_path / "results")]) == 0


def test_one_bad_record_refuses_everything(tmp_path, smoke_records, capsys):
    runs = full_run_dir(tmp_path / "runs", smoke_records)
    bad = as_full(smoke_records["mtrl-mt10"], 3, "mtsac", 0.5)
    bad["protocol"]["hash"] = "sha256:" + "0" * 64
    path = write(runs, bad)
    results = tmp_path / "results"
    assert submit.main([str(runs), "--results", str(results)]) == 1
    err = capsys.readouterr().err
    assert "nothing was written" in err and str(path) in err
    assert "protocol.hash" in err and "rerun under the current card" in err
    assert not results.exists()


@pytest.mark.parametrize(("edit", "expected"), [
    (lambda r: r.update(budget="smoke"), "budget: is 'smoke'"),
    (lambda r: r.update(overridden=True, overrides={"num_envs": 1}), "rerun without --set"),
    (lambda r: r["versions"].update(mujoco="3.5.0"), "versions.mujoco: the run used 3.5.0"),
    (lambda r: r["method"].update(hash="sha256:" + "1" * 64), "method.hash"),
])
def test_each_check_names_the_field_and_fix(tmp_path, smoke_records, capsys, edit, expected):
    runs = full_run_dir(tmp_path / "runs", smoke_records)
    record = as_full(smoke_records["mtrl-mt10"], 0, "mtsac", 0.5)
    edit(record)
    write(runs, record)
    assert submit.main([str(runs), "--results", str(tmp_path / "results")]) == 1
    assert expected in capsys.readouterr().err


def test_too_few_seeds_are_refused(tmp_path, smoke_records, capsys):
    runs = full_run_dir(tmp_path / "runs", smoke_records, seeds=4)
    assert submit.main([str(runs), "--results", str(tmp_path / "results")]) == 1
    err = capsys.readouterr().err
    assert "4 seed(s)" in err and "--seeds 0-9" in err


def test_existing_results_are_not_overwritten_silently(tmp_path, smoke_records, capsys):
    runs = full_run_dir(tmp_path / "runs", smoke_records)
    results = tmp_path / "results"
    assert submit.main([str(runs), "--results", str(results)]) == 0
    shutil.rmtree(runs)
    runs = tmp_path / "runs2"
    for seed in range(10):
        write(runs, as_full(smoke_records["mtrl-mt10"], seed, "mtsac", 0.9))
    before = (results / "mtrl-mt10" / "mtsac" / "seed-0.json").read_text()
    assert submit.main([str(runs), "--results", str(results)]) == 1
    assert "--replace" in capsys.readouterr().err
    assert (results / "mtrl-mt10" / "mtsac" / "seed-0.json").read_text() == before
    assert submit.main([str(runs), "--results", str(results), "--replace"]) == 0


def test_the_leaderboard_names_a_plugin_by_its_name_not_its_folder(tmp_path, smoke_records):
    results = tmp_path / "results"
    for seed in range(10):
        record = as_full(smoke_records["mtrl-mt10"], seed, None, 0.5)
        record["method"] = {**record["method"], "name": "mw_expert:expert"}
        path = results / "mtrl-mt10" / "mw_expert__expert" / f"seed-{seed}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(record))
    page = leaderboard.render(results)
    assert "| mw_expert:expert |" in page and "mw_expert__expert" not in page

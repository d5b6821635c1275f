"""Result records, the leaderboard and submissions, from real (smoke) run records."""

from __future__ import annotations

import copy
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from taco_bench import leaderboard, submit
from taco_bench.cards.protocols import load_protocol, protocol_names
from taco_bench.methods.registry import get_method
from taco_bench.records.locked_versions import locked_versions, version_differences
from taco_bench.records.types import ResultError, read_record, validate_record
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
        records[protocol] = run_protocol(request).to_json()  # its JSON, as on disk
    return records


def as_full(record, seed, method=None, success=None):
    """A full-budget variant of a smoke record (to exercise the machinery only)."""
    record = copy.deepcopy(record)
    record["budget"], record["seed"] = "full", seed
    # as made under uv.lock's versions (nox's), whatever this test's environment has
    record["versions"].update({name: min(versions) for name, versions in
                               locked_versions().items()})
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
# Built on `board` (conftest): results/ as submit makes it from real full-budget records,
# mtsac and random with three seeds each on the tiny cards, so every check passes.
def row_of(page: str, method: str) -> str:
    return next(line for line in page.splitlines() if line.startswith(f"| {method} |"))


def test_leaderboard_rows_are_deterministic(board):
    page = leaderboard.render(board)
    assert page == leaderboard.render(board)
    for method in ("random", "mtsac"):
        assert row_of(page, method).startswith(f"| {method} | 3 | consistency-checked only | ")
    assert "TaCo — *reported (Meta-World v2), tab:MT10*" in page
    assert "no full-budget results yet" in page  # the other protocols


def test_the_leaderboard_removes_only_what_it_made_and_follows_no_symlink(board, tmp_path,
                                                                          capsys):
    root = board
    args = ["--results", str(root), "--out", str(tmp_path / "leaderboard.md")]
    folder = tmp_path / "leaderboard"
    folder.mkdir()
    mine = folder / "my-plot.png"  # a user's own files beside the board's
    mine.write_bytes(b"not the board's")
    (folder / "notes.txt").write_text("mine")
    assert leaderboard.main(args) == 0 and leaderboard.main([*args, "--check"]) == 0
    assert mine.read_bytes() == b"not the board's" and (folder / "notes.txt").exists()
    # a manifest edited to name a file outside the folder removes nothing
    outside = tmp_path / "outside.png"
    outside.write_bytes(b"x")
    (folder / leaderboard.MANIFEST).write_text(json.dumps({"made": ["../outside.png"]}))
    assert leaderboard.main(args) == 0 and outside.exists()
    # a link in place of a file it writes, or of its folder, is refused: nothing written
    target = tmp_path / "elsewhere"
    target.mkdir()
    (folder / "mtrl-mt10.png").unlink()
    (folder / "mtrl-mt10.png").symlink_to(target / "x.png")
    before = (tmp_path / "leaderboard.md").read_text()
    assert leaderboard.main(args) == 2
    assert "is a symlink" in capsys.readouterr().err and not (target / "x.png").exists()
    (folder / "mtrl-mt10.png").unlink()
    folder.rename(tmp_path / "moved")
    folder.symlink_to(target)
    assert leaderboard.main(args) == 2 and list(target.iterdir()) == []
    assert (tmp_path / "leaderboard.md").read_text() == before


def test_a_row_made_off_the_lock_says_which_versions_differ(board, tmp_path, capsys):
    path = board / "mtrl-mt10" / "mtsac" / "seed-1.json"
    record = json.loads(path.read_text())
    record["versions"].update(torch="9.9.9+cpu", gymnasium="1.9.9")
    path.write_text(json.dumps(record))
    page = leaderboard.render(board)
    (locked_torch,) = locked_versions()["torch"]
    (locked_gym,) = locked_versions()["gymnasium"]
    assert (f"consistency-checked only **≠ lock:** gymnasium 1.9.9 (lock: {locked_gym}); "
            f"torch 9.9.9+cpu (lock: {locked_torch}) |") in row_of(page, "mtsac")
    assert "≠ lock" not in row_of(page, "random")
    # a package the benchmark pins (==) at another version: refused, not only marked
    record["versions"]["mujoco"] = "3.5.0"
    path.write_text(json.dumps(record))
    assert leaderboard.main(["--results", str(board), "--out", str(tmp_path / "lb.md")]) == 1
    assert f"refused {path}: versions.mujoco: the run used 3.5.0, the benchmark pins " \
           "3.3.0" in capsys.readouterr().err


def _zero_method_hash(record):
    record["method"]["hash"] = "sha256:" + "0" * 64


def _curve_off_schedule(record):
    record["curve"][-1]["env_steps"] += 1


@pytest.mark.parametrize(("forge", "field"), [
    (_zero_method_hash, "method.hash"),
    (lambda record: record.update(evidence={}), "evidence"),
    (_curve_off_schedule, None),  # the stage's schedule, and its metrics file, disagree
    (None, "evidence.final.metrics"),  # placed without the metrics file submit publishes
])
def test_a_record_put_into_results_by_hand_is_refused_by_every_build(board, tmp_path, capsys,
                                                                      forge, field):
    """submit's checks run again at every build: a record that skipped submit (edited, or
    placed by hand) is refused by name, its row counts only what passed (here too few
    seeds, so it is not shown), and --check, which CI runs, fails."""
    path = board / "mtrl-mt10" / "mtsac" / "seed-2.json"
    if forge is None:
        shutil.rmtree(path.with_suffix(""))
    else:
        record = json.loads(path.read_text())
        forge(record)
        path.write_text(json.dumps(record))
    page = tmp_path / "lb.md"
    args = ["--results", str(board), "--out", str(page)]
    assert leaderboard.main(args) == 1
    err = capsys.readouterr().err
    assert f"refused {path}: {field or ''}" in err
    assert "seed(s) (0, 1), the protocol needs 3" in err
    assert "| mtsac |" not in page.read_text() and "| random | 3 |" in page.read_text()
    assert leaderboard.main([*args, "--check"]) == 1
    assert f"  - refused {path}: " in capsys.readouterr().err


def test_a_build_label_is_the_same_release_and_a_missing_version_differs():
    locked = {"torch": frozenset({"2.13.0"}), "numpy": frozenset({"2.2.6", "2.4.6"})}
    assert version_differences({"torch": "2.13.0+cpu", "numpy": "2.2.6"}, locked) == []
    assert version_differences({"torch": "2.13.0"}, locked) == [
        "numpy unrecorded (lock: 2.2.6, 2.4.6)"]
    assert {"torch", "mujoco", "metaworld", "numpy", "gymnasium"} <= set(locked_versions())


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


def test_leaderboard_check_mode(board, tmp_path):
    root = board
    page = tmp_path / "leaderboard.md"
    assert leaderboard.main(["--results", str(root), "--out", str(page), "--check"]) == 1
    assert leaderboard.main(["--results", str(root), "--out", str(page)]) == 0
    assert leaderboard.main(["--results", str(root), "--out", str(page), "--check"]) == 0


def test_each_section_with_records_has_its_figure_and_check_holds_it(board, tmp_path, capsys):
    from taco_bench.plot import draw_aggregate
    from taco_bench.records import stats

    root = board
    page = tmp_path / "leaderboard.md"
    args = ["--results", str(root), "--out", str(page)]
    assert leaderboard.main(args) == 0
    figure = tmp_path / "leaderboard" / "mtrl-mt10.png"
    assert sorted((tmp_path / "leaderboard").glob("*.png")) == [figure]  # no records, no figure
    assert len(list((tmp_path / "leaderboard").glob("*.md"))) == len(protocol_names())
    _, figures = leaderboard.build(root)
    digest = stats.digest(figures["mtrl-mt10"])
    assert leaderboard.png_digest(figure) == digest
    assert "](leaderboard/mtrl-mt10.png)" in page.read_text()
    assert f"figure data `{digest[:19]}`" in page.read_text()
    assert [(x, y) for x, y, _ in figures["mtrl-mt10"].pairs] == [("random", "mtsac")]

    figure.unlink()
    assert leaderboard.main([*args, "--check"]) == 1
    assert f"{figure} is missing" in capsys.readouterr().err
    other = stats.aggregate(["reach"], {"random": np.ones((2, 1))}, reps=10)
    draw_aggregate("mtrl-mt10", other, figure)  # a figure, but of other numbers
    assert leaderboard.main([*args, "--check"]) == 1
    assert "was drawn from other numbers" in capsys.readouterr().err
    assert leaderboard.main(args) == 0
    left = tmp_path / "leaderboard" / "transfer-12.png"
    left.write_bytes(figure.read_bytes())  # as if transfer-12's records had been removed:
    manifest = tmp_path / "leaderboard" / leaderboard.MANIFEST  # a figure the build made
    made = json.loads(manifest.read_text())
    manifest.write_text(json.dumps({"made": [*made["made"], left.name]}))
    assert leaderboard.main([*args, "--check"]) == 1
    assert "transfer-12.png belongs to no protocol with records" in capsys.readouterr().err
    assert leaderboard.main(args) == 0 and not left.exists()
    assert leaderboard.main([*args, "--check"]) == 0
    notes = tmp_path / "leaderboard" / "mtrl-mt10.md"
    notes.write_text(notes.read_text().replace("| random |", "| random2 |"))  # edited by hand
    assert leaderboard.main([*args, "--check"]) == 1
    assert f"{notes} is not what the records" in capsys.readouterr().err
    notes.unlink()
    assert leaderboard.main([*args, "--check"]) == 1
    assert f"{notes} is missing" in capsys.readouterr().err
    assert leaderboard.main(args) == 0 and leaderboard.main([*args, "--check"]) == 0


def test_the_committed_leaderboard_is_what_the_results_give():
    assert (leaderboard.REPO / "leaderboard.md").read_text() == leaderboard.render(
        leaderboard.REPO / "results")


# -- submissions -----------------------------------------------------------------------------
# Real full-budget records, made in seconds on the tiny cards (conftest.tiny_cards).
@pytest.fixture(scope="module")
def tiny(tiny_cards, tiny_mtsac_runs):
    """(cards root, the --out of mtsac's three full-budget seeds on the tiny card)."""
    return tiny_cards, tiny_mtsac_runs


@pytest.fixture
def tiny_runs(tiny, tmp_path, monkeypatch):
    """A copy of the tiny runs for a test to forge, with the tiny cards current."""
    root, runs = tiny
    monkeypatch.setenv("TACO_BENCH_CARDS", str(root))
    copy = tmp_path / "runs"
    shutil.copytree(runs, copy)
    return copy


def seed_dir(runs: Path, seed: int) -> Path:
    return runs / "mtrl-mt10" / "mtsac" / "full" / f"seed-{seed}"


def edit_record(runs: Path, seed: int, edit) -> Path:
    path = seed_dir(runs, seed) / "result.json"
    record = json.loads(path.read_text())
    edit(record)
    path.write_text(json.dumps(record))
    return path


def submit_to(runs: Path, tmp_path: Path, *extra: str) -> int:
    return submit.main([str(runs), "--results", str(tmp_path / "results"), "--policies",
                        str(tmp_path / "policies"), *extra])


def test_a_complete_submission_is_accepted_with_its_policies(tiny_runs, tmp_path, verifier):
    assert submit_to(tiny_runs, tmp_path, "--verify", *verifier.flags()) == 0
    row = tmp_path / "results" / "mtrl-mt10" / "mtsac"
    written = sorted(p.name for p in row.iterdir())
    assert written == [*(f"seed-{i}{suffix}" for i in range(3) for suffix in ("", ".json")),
                       "verified.json"]  # the records, their metrics, --verify's stamps
    for seed in range(3):  # each stage's metrics.jsonl, which every build checks again
        assert (row / f"seed-{seed}" / "final.metrics.jsonl").read_bytes() == (
            seed_dir(tiny_runs, seed) / "metrics.jsonl").read_bytes()
    policy = tmp_path / "policies" / "mtrl-mt10" / "mtsac" / "seed-1" / "final.pt"
    assert policy.read_bytes() == (seed_dir(tiny_runs, 1) / "policy.pt").read_bytes()
    leaderboard.render(tmp_path / "results")  # and the leaderboard takes them
    assert leaderboard.main(["--results", str(tmp_path / "results"), "--verify",
                             str(tmp_path / "policies")]) == 0


def test_compiled_and_stacked_records_are_accepted(tiny_runs, tmp_path):
    """--compile and --stack change speed, not numbers: unlike --set, submit takes them."""
    for seed in range(3):
        edit_record(tiny_runs, seed, lambda r: r.update(
            execution={"compile": "reduce-overhead", "stacked": 3}))
    assert submit_to(tiny_runs, tmp_path) == 0


def test_one_bad_record_refuses_everything(tiny_runs, tmp_path, capsys):
    path = edit_record(tiny_runs, 1, lambda r: r["protocol"].update(hash="sha256:" + "0" * 64))
    assert submit_to(tiny_runs, tmp_path) == 1
    err = capsys.readouterr().err
    assert "nothing was written" in err and str(path) in err
    assert "protocol.hash" in err and "rerun under the current card" in err
    assert not (tmp_path / "results").exists() and not (tmp_path / "policies").exists()


def _success_one(record):
    record["metrics"]["success"] = {task: 1.0 for task in record["metrics"]["success"]}
    record["metrics"]["mean_success"] = 1.0


def _mean_only(record):
    record["metrics"]["mean_success"] = 0.95


@pytest.mark.parametrize(("edit", "expected"), [
    (lambda r: r.update(budget="smoke"), "budget: is 'smoke'"),
    (lambda r: r.update(overridden=True, overrides={"num_envs": 1}), "rerun without --set"),
    (lambda r: r["versions"].update(mujoco="3.5.0"), "versions.mujoco: the run used 3.5.0"),
    (lambda r: r["method"].update(hash="sha256:" + "1" * 64), "method.hash"),
    # a record made before the card's last version: the message names what changed
    (lambda r: r["method"]["card"].update(version=1),
     "method.card.version: the run used mtsac card v1; the installed card is v3, which "
     "changed v2: issue 24"),
    (lambda r: r["method"]["card"].update(version=4),
     "method.card.version: the run used mtsac card v4, newer than the installed v3"),
    # the forgeries of issue 15, each alone
    (_success_one, "metrics.success: differs from the curve's last evaluation"),
    (_mean_only, "metrics.mean_success: is 0.95, and its per-task numbers give"),
    (lambda r: r["curve"].pop(), "curve: ends at 200 env steps; this stage ends at 400"),
    (lambda r: r.update(seed=2, created="2026-12-20T00:00:00+00:00"), "seed: the record says 2"),
    (lambda r: r.update(schema_version=1), "evidence: missing"),
])
def test_each_check_names_the_field_and_fix(tiny_runs, tmp_path, capsys, edit, expected):
    edit_record(tiny_runs, 0, edit)
    if "seed: the record says 2" in expected:  # a record copied over another seed's
        (seed_dir(tiny_runs, 2) / "result.json").unlink()
    assert submit_to(tiny_runs, tmp_path) == 1
    assert expected in capsys.readouterr().err
    assert not (tmp_path / "results").exists()


def test_a_smoke_record_relabelled_full_is_refused(smoke_records, tmp_path, capsys):
    runs = tmp_path / "runs"
    for seed in range(10):
        write(runs, as_full(smoke_records["mtrl-mt10"], seed, "random", 1.0))
    assert submit.main([str(runs), "--results", str(tmp_path / "results")]) == 1
    assert "stage: is not mtrl-mt10's full stage" in capsys.readouterr().err


@pytest.mark.parametrize("name", ["metrics.jsonl", "policy.pt"])
def test_a_record_whose_files_were_changed_is_refused(tiny_runs, tmp_path, capsys, name):
    path = seed_dir(tiny_runs, 0) / name
    path.write_bytes(path.read_bytes() + b"\n")
    assert submit_to(tiny_runs, tmp_path) == 1
    kind = "metrics" if name == "metrics.jsonl" else "policy"
    assert f"evidence.final.{kind}: {path} is not the file the record was made from" in (
        capsys.readouterr().err)


def test_a_malformed_metrics_file_is_named_with_its_line(tiny_runs, tmp_path, capsys):
    """submit and export say which file and line do not parse, in one line each, where
    they read it (a traceback before)."""
    from taco_bench.export import main as export_main

    path = seed_dir(tiny_runs, 0) / "metrics.jsonl"
    lines = path.read_text().splitlines(keepends=True)
    path.write_text("".join([lines[0], lines[1][:10] + "\n", *lines[2:]]))
    assert submit_to(tiny_runs, tmp_path) == 1
    assert f"{path}:2: not a JSON line" in capsys.readouterr().err
    assert export_main([str(seed_dir(tiny_runs, 0)), "--csv", str(tmp_path / "t.csv")]) == 2
    err = capsys.readouterr().err
    assert f"{path}:2: not a JSON line" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "t.csv").exists()


@pytest.mark.parametrize("kind,field", [("eval", "success"), ("header", "seed")])
def test_a_metrics_line_without_a_field_of_its_kind_is_named_with_the_field(
        tiny_runs, tmp_path, capsys, kind, field):
    """A line that parses but lacks a field its kind holds: submit names the file, the
    line and the field (verification took the eval line as a dict and died on the
    missing key: a traceback)."""
    path = seed_dir(tiny_runs, 0) / "metrics.jsonl"
    lines = [json.loads(line) for line in path.read_text().splitlines()]
    number = next(i for i, line in enumerate(lines, 1) if line["kind"] == kind)
    del lines[number - 1][field]
    path.write_text("".join(json.dumps(line) + "\n" for line in lines))
    assert submit_to(tiny_runs, tmp_path) == 1
    assert f"{path}:{number}: {field}: missing (a '{kind}' line)" in capsys.readouterr().err


def test_verify_refuses_a_success_forged_with_every_file_made_to_match(tiny_runs, tmp_path,
                                                                     capsys):
    """A forger who edits the record, its metrics.jsonl and the hash in step passes every
    check of the files; the policy evaluated again does not say what they say."""
    from taco_bench.records.evidence_files import file_sha256

    run_dir = seed_dir(tiny_runs, 0)
    lines = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    for line in lines:
        if line["kind"] == "eval" and line["env_steps"] == 400:
            line["success"]["reach"] = 1.0
    (run_dir / "metrics.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))

    def forge(record):
        record["curve"][-1]["success"]["reach"] = 1.0
        record["metrics"]["success"]["reach"] = 1.0
        rates = record["metrics"]["success"].values()
        record["metrics"]["mean_success"] = sum(rates) / len(rates)
        record["evidence"]["final"]["metrics"] = file_sha256(run_dir / "metrics.jsonl")

    edit_record(tiny_runs, 0, forge)
    assert submit_to(tiny_runs, tmp_path) == 0  # consistent with itself and its files...
    shutil.rmtree(tmp_path / "results")
    assert submit_to(tiny_runs, tmp_path, "--verify") == 1  # ...but not with its policy
    assert "the policy re-evaluated gives" in capsys.readouterr().err


def test_the_leaderboard_verifies_the_submitted_policies(tiny_runs, tmp_path, capsys):
    assert submit_to(tiny_runs, tmp_path) == 0
    swapped = tmp_path / "policies" / "mtrl-mt10" / "mtsac"
    (swapped / "seed-0" / "final.pt").write_bytes((swapped / "seed-1" / "final.pt").read_bytes())
    assert leaderboard.main(["--results", str(tmp_path / "results"), "--verify",
                             str(tmp_path / "policies")]) == 1
    assert "seed-0: evidence.final.policy" in capsys.readouterr().err


def test_too_few_seeds_are_refused(tiny_runs, tmp_path, capsys):
    shutil.rmtree(seed_dir(tiny_runs, 2))
    assert submit_to(tiny_runs, tmp_path) == 1
    err = capsys.readouterr().err
    assert "2 seed(s)" in err and "--seeds 0-2" in err


def test_existing_results_are_not_overwritten_silently(tiny_runs, tmp_path, capsys):
    results = tmp_path / "results"
    assert submit_to(tiny_runs, tmp_path) == 0
    before = (results / "mtrl-mt10" / "mtsac" / "seed-0.json").read_text()
    edit_record(tiny_runs, 0, lambda r: r.update(created="2026-12-20T00:00:00+00:00"))
    assert submit_to(tiny_runs, tmp_path) == 1
    assert "--replace" in capsys.readouterr().err
    assert (results / "mtrl-mt10" / "mtsac" / "seed-0.json").read_text() == before
    assert submit_to(tiny_runs, tmp_path, "--replace") == 0


def test_the_leaderboard_names_a_plugin_by_its_name_not_its_folder(board, tmp_path, capsys):
    """A plugin's records sit in a folder named without its ':'; the build knows them by
    the name (here one that is not installed, so its records are refused by that name)."""
    for path in sorted((board / "mtrl-mt10" / "random").glob("seed-*.json")):
        record = json.loads(path.read_text())
        record["method"] = {**record["method"], "name": "mw_expert:expert"}
        moved = board / "mtrl-mt10" / "mw_expert__expert" / path.name
        moved.parent.mkdir(exist_ok=True)
        moved.write_text(json.dumps(record))
        path.unlink()
    assert set(leaderboard.load_results(board)["mtrl-mt10"]) == {"mtsac", "mw_expert:expert"}
    assert leaderboard.main(["--results", str(board), "--out", str(tmp_path / "lb.md")]) == 1
    err = capsys.readouterr().err
    assert "mw_expert__expert/seed-0.json: method.name: " in err and "mw_expert:expert" in err
    page = (tmp_path / "lb.md").read_text()
    assert "mw_expert" not in page and "| mtsac |" in page  # the rest of the board stands


def _late_n(record):
    record["targets"][0].update(reached=True, n=200)


def _final_success(record):
    record["targets"][0]["final_success"] = 0.5


def _cost(record):
    record["targets"][0]["transfer_cost"] = 0.1


@pytest.mark.parametrize(("edit", "field"), [
    (_late_n, "targets[0].n"), (_final_success, "targets[0].final_success"),
    (_cost, "targets[0].transfer_cost"),
    (lambda r: r["targets"].pop(), "targets"),
])
def test_a_transfer_records_arithmetic_is_recomputed(smoke_records, edit, field):
    """The transfer branch of the checks, on a real (smoke) transfer record held
    against its own budget: as made it passes; each edit is named."""
    from taco_bench.runner.verification import record_problems

    card = load_protocol("transfer-3to1")
    record = copy.deepcopy(smoke_records["transfer-3to1"])
    assert record_problems(record, card, "smoke") == []
    edit(record)
    assert field in [found for found, _ in record_problems(record, card, "smoke")]


def test_every_reported_row_names_a_method_of_the_suite():
    """The paper's numbers (and MOORE's) sit beside the suite's own rows: each reported
    row names the method that reproduces it."""
    import tomllib

    from taco_bench.methods.registry import available_methods

    with open(leaderboard.REPORTED, "rb") as handle:
        reported = tomllib.load(handle)
    rows = [row for blocks in reported.values() for block in blocks for row in block["rows"]]
    assert {row["method"] for row in rows} <= set(available_methods())
    assert {"film", "pcgrad", "soft-module", "care", "moore"} <= {row["method"] for row in rows}


# -- smoke records at submit, and submit --dry-run (issue 27 item 6) --------------------------
@pytest.fixture
def random_smoke(smoke_runs) -> Path:
    """The folder of a fresh smoke run (random: no training, so it costs seconds)."""
    smoke_runs.get("random", "mtrl-mt10")
    return smoke_runs.out / "mtrl-mt10" / "random"


def test_a_smoke_record_is_refused_in_one_line_for_its_budget(random_smoke, tmp_path, capsys):
    """A method that learns: its smoke record's card is the method card shrunk by the smoke
    budget's method_overrides, and submit said 'method.hash: differs from the installed
    method's card' (and asked for 9 more seeds): neither is the cause."""
    from taco_bench.cards.plan import plan_budget

    smoke_card = plan_budget(load_protocol("mtrl-mt10"), "smoke", get_method("mtsac").card()
                             ).train.card
    runs = tmp_path / "runs"
    shutil.copytree(random_smoke, runs)
    path = runs / "smoke" / "seed-0" / "result.json"
    record = json.loads(path.read_text())
    record["method"].update(name="mtsac", hash=smoke_card.hash, card=smoke_card.as_dict())
    path.write_text(json.dumps(record))  # as an mtsac smoke run writes it (its card)
    assert submit_to(runs, tmp_path) == 1
    problems = [line for line in capsys.readouterr().err.splitlines() if line.startswith("  - ")]
    assert problems == [f"  - {path}: budget: is 'smoke', and the leaderboard takes "
                        "full-budget records only: submit runs made with --budget full "
                        "(submit --dry-run rehearses a submission on smoke runs)"]
    assert not (tmp_path / "results").exists()


def test_dry_run_rehearses_a_whole_submission_on_a_smoke_run(random_smoke, tmp_path, capsys):
    assert submit_to(random_smoke, tmp_path, "--dry-run", "--verify") == 0
    out = capsys.readouterr().out
    assert "dry run: submit would accept 1 record(s); nothing was written:" in out
    assert (f"mtrl-mt10/random: seed(s) 0 (smoke budget) -> "
            f"{tmp_path / 'results' / 'mtrl-mt10' / 'random'}/seed-<n>.json, 1 policy file(s)"
            in out)
    assert "note: " in out and "1 seed(s) (0), the protocol needs 10" in out  # not refused
    assert f"verifying {random_smoke / 'smoke' / 'seed-0' / 'result.json'}" in out
    assert ("  re-evaluated: each stage's final success as the record says, exactly (a CPU "
            "run: evaluation is deterministic)") in out  # what the re-evaluation found
    assert not (tmp_path / "results").exists() and not (tmp_path / "policies").exists()


def test_dry_run_refuses_what_submit_would_and_writes_nothing(random_smoke, tmp_path, capsys):
    runs = tmp_path / "runs"
    shutil.copytree(random_smoke, runs)
    policy = runs / "smoke" / "seed-0" / "policy.pt"
    policy.write_bytes(policy.read_bytes() + b"\n")  # an evidence hash that fails
    held = tmp_path / "results" / "mtrl-mt10" / "random" / "seed-0.json"
    held.parent.mkdir(parents=True)
    held.write_text("{}\n")  # results/ holds this seed with other numbers
    assert submit_to(runs, tmp_path, "--dry-run") == 1
    err = capsys.readouterr().err
    assert "dry run: submit would refuse this submission; nothing was written (2 problem(s))" in err
    assert f"evidence.final.policy: {policy} is not the file the record was made from" in err
    assert f"results already hold {held}, with other numbers; pass --replace" in err
    assert held.read_text() == "{}\n" and not (tmp_path / "policies").exists()


# -- what a run prints at its end --------------------------------------------------------------
def _transfer_record(n, n_scratch, method="taco"):
    """A real transfer record (a smoke run's, in tests/data) with one target of these n."""
    from taco_bench.records.measures import seed_transfer_costs

    record = json.loads((Path(__file__).parent / "data" / "records"
                         / "transfer-3to1-paco.json").read_text())
    cost, relative = seed_transfer_costs(n, n_scratch)
    target = {**record["targets"][0], "task": "door-open", "source": "reach-push-peg",
              "reached": n is not None, "n": n, "step_cap": 6_000_000, "final_success": 0.9,
              "scratch": {"n": n_scratch, "reached": n_scratch is not None},
              "transfer_cost": cost, "relative_transfer_cost": relative}
    record["method"]["name"], record["targets"] = method, [target]
    return record


@pytest.mark.parametrize(("n", "n_scratch", "expected"), [
    (120_000, 240_000, ["taco         n = 120,000 env steps, alpha 1",
                        "SAC-scratch  n = 240,000 env steps, alpha 1",
                        "transfer cost 0.500 = 120,000 / 240,000",
                        "relative transfer cost 0.500 = (120,000 / 1) / (240,000 / 1)"]),
    (None, 240_000, ["taco         did not reach 0.9 in 6,000,000 env steps, alpha 0",
                     "SAC-scratch  n = 240,000 env steps, alpha 1",
                     "transfer cost undefined: taco did not reach 0.9",
                     "relative transfer cost inf: taco did not reach 0.9, SAC-scratch did"]),
    (120_000, None, ["taco         n = 120,000 env steps, alpha 1",
                     "SAC-scratch  did not reach 0.9 in 6,000,000 env steps, alpha 0",
                     "transfer cost undefined: SAC-scratch did not reach 0.9",
                     "relative transfer cost 0.000: SAC-scratch did not reach 0.9, taco did"]),
    (None, None, ["taco         did not reach 0.9 in 6,000,000 env steps, alpha 0",
                  "SAC-scratch  did not reach 0.9 in 6,000,000 env steps, alpha 0",
                  "transfer costs undefined: neither reached 0.9"]),
])
def test_a_transfer_summary_gives_n_alpha_and_each_cost(n, n_scratch, expected):
    """It printed one long line, with 'n/a (needs both to reach it)' and 'n/a (neither
    reached it)' side by side, and never alpha nor where the record went."""
    from taco_bench.records.evidence_files import summary_lines

    lines = summary_lines(_transfer_record(n, n_scratch), "runs/x/result.json")
    assert lines == ["transfer-3to1 / taco / seed 0: success threshold 0.9",
                     "  reach-push-peg -> door-open: final success 0.900",
                     *(f"    {line}" for line in expected), "result record: runs/x/result.json"]
    assert max(map(len, lines)) <= 80


def test_a_run_ends_naming_its_result_file(smoke_runs):
    printed = smoke_runs.get("random", "mtrl-mt10")
    path = smoke_runs.out / "mtrl-mt10" / "random" / "smoke" / "seed-0" / "result.json"
    assert printed.splitlines()[-1] == f"result record: {path}"

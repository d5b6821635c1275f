"""The battery's records surface (issue 35, items 5 and 6): a record in a run folder or
in results/ made or edited by hand, as each command that reads records meets it.

Each case is one of the battery's, and fails on the code before the issue: JSON nested
100,000 deep (a RecursionError traceback in submit, leaderboard, evaluate, plot, export
and resume), a 5000-digit seed (a ValueError), a 1.5 GB result.json (a MemoryError), a
record from the future or of a run longer than taco-bench has existed, a protocol
version the card does not have, overrides in a record that says it has none (all
accepted), a corrupt result.json met by evaluate (a traceback), and a record of a
protocol with no card (skipped, and ``leaderboard --check`` passed). Each is now one
line naming the file and the field, with the exit status of taco_bench/cli.py.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from battery import (
    NESTED,
    as_full,
    copy_run,
    edit_json,
    no_traceback,
    one_error_line,
    put_huge,
    read_json,
    results_with,
)

from taco_bench import leaderboard
from taco_bench.cli import EXIT_RUN, EXIT_USAGE
from taco_bench.evaluate import main as evaluate_main
from taco_bench.export import main as export_main
from taco_bench.plot import main as plot_main
from taco_bench.records.times import EARLIEST_RUN
from taco_bench.records.types import ResultError, validate_record
from taco_bench.store.reading import JSON_LIMIT, MAX_JSON_DEPTH
from taco_bench.store.run_files import METRICS, REQUEST_FILE, RESULT_FILE
from taco_bench.submit import main as submit_main

DATA = Path(__file__).parent / "data" / "records"
EVALUATE_RANDOM = ["--method", "random", "--protocol", "mtrl-mt10", "--budget", "smoke",
                   "--vector-mode", "sync", "--device", "cpu"]
DEEP = f"nests deeper than the {MAX_JSON_DEPTH} levels JSON from taco-bench has"


@pytest.fixture
def run_dir(smoke_runs, tmp_path) -> Path:
    """A copy of a real smoke run folder (run.json, result.json, metrics.jsonl, policy)."""
    return copy_run(smoke_runs, tmp_path / "runs")


def a_record() -> dict:
    """A hand-made record (no run needed) that validates."""
    return json.loads((DATA / "mtrl-mt10-paco.json").read_text())


# -- JSON beyond the limits, in every command that reads a record --------------------------------
def test_submit_refuses_json_nested_100000_deep_in_one_line(run_dir, capsys):
    (run_dir / RESULT_FILE).write_text(NESTED)
    assert submit_main([str(run_dir.parents[3]), "--dry-run"]) == 1
    err = no_traceback(capsys.readouterr().err)
    assert f"{run_dir / RESULT_FILE}: : {DEEP}" in err


def test_the_leaderboard_refuses_json_nested_100000_deep_in_one_line(tmp_path, capsys):
    results = tmp_path / "results"
    path = results_with({"seed": 0}, results)
    path.write_text(NESTED)
    assert leaderboard.main(["--results", str(results), "--out", str(tmp_path / "lb.md"),
                             "--check"]) == EXIT_USAGE
    line = one_error_line(capsys.readouterr().err)
    assert f"{path}: : {DEEP}" in line


def test_plot_refuses_json_nested_100000_deep_in_one_line(run_dir, tmp_path, capsys):
    (run_dir / RESULT_FILE).write_text(NESTED)
    assert plot_main([str(run_dir), "--out", str(tmp_path / "plots")]) == EXIT_USAGE
    assert DEEP in one_error_line(capsys.readouterr().err)


def test_export_refuses_a_metrics_line_nested_100000_deep_in_one_line(run_dir, tmp_path,
                                                                       capsys):
    with open(run_dir / METRICS, "a") as handle:
        handle.write(NESTED + "\n")
    assert export_main([str(run_dir), "--csv", str(tmp_path / "m.csv")]) == EXIT_USAGE
    line = one_error_line(capsys.readouterr().err)
    assert f"{run_dir / METRICS}:" in line and DEEP in line


def test_resume_refuses_a_run_json_nested_100000_deep_in_one_line(run_dir, capsys):
    (run_dir / REQUEST_FILE).write_text(NESTED)
    assert evaluate_main(["--resume", str(run_dir)]) == EXIT_RUN
    line = one_error_line(capsys.readouterr().err)
    assert f"{run_dir / REQUEST_FILE} is corrupt ({DEEP}" in line


@pytest.mark.parametrize(("edit", "found"), [
    (lambda r: r.pop("protocol"), "has no 'protocol', where a run request holds a string"),
    (lambda r: r.update(seed="0"), "its 'seed' is '0', where a run request holds an integer"),
])
def test_resume_refuses_a_run_json_without_what_a_request_holds(run_dir, capsys, edit, found):
    edit_json(run_dir / REQUEST_FILE, edit)
    assert evaluate_main(["--resume", str(run_dir)]) == EXIT_RUN
    line = one_error_line(capsys.readouterr().err)
    assert f"{run_dir / REQUEST_FILE} is corrupt ({found}); it was left untouched" in line


def test_evaluate_refuses_a_finished_runs_corrupt_result_json_in_one_line(run_dir, capsys):
    """The same command again finds the run finished and reads its record: corrupt, it
    was a ResultError traceback."""
    (run_dir / RESULT_FILE).write_text('{"schema_version": 3, "kind": ')
    before = (run_dir / RESULT_FILE).read_bytes()
    assert evaluate_main([*EVALUATE_RANDOM, "--out", str(run_dir.parents[3])]) == EXIT_RUN
    line = one_error_line(capsys.readouterr().err)
    assert f"{run_dir / RESULT_FILE}: : not valid JSON" in line
    assert "it was left untouched" in line and "move the run folder" in line
    assert (run_dir / RESULT_FILE).read_bytes() == before


def test_a_5000_digit_seed_is_one_line(run_dir, capsys):
    text = (run_dir / RESULT_FILE).read_text()
    (run_dir / RESULT_FILE).write_text(re.sub(r'"seed": 0', '"seed": ' + "7" * 5000, text))
    assert submit_main([str(run_dir.parents[3]), "--dry-run"]) == 1
    err = no_traceback(capsys.readouterr().err)
    assert "holds a number of 5000 characters (777777777777...), more than the 40" in err


def test_a_15_gb_result_json_is_refused_by_its_size_without_reading_it(run_dir, capsys):
    put_huge(run_dir / RESULT_FILE, 1_500_000_000)
    assert submit_main([str(run_dir.parents[3]), "--dry-run"]) == 1
    err = no_traceback(capsys.readouterr().err)
    assert (f"{run_dir / RESULT_FILE}: : is 1.4 GiB, more than the "
            f"{JSON_LIMIT >> 20}.0 MiB a result record can be") in err


# -- the time fields -----------------------------------------------------------------------------
@pytest.mark.parametrize(("field", "value", "reason"), [
    ("created", "2999-01-01", "'2999-01-01' is not an ISO 8601 time with its UTC offset"),
    ("created", "2999-01-01T00:00:00+00:00", "2999-01-01T00:00:00+00:00 is in the future"),
    ("created", "2026-02-30T00:00:00+00:00", "is no date and time"),
    ("created", "2020-01-01T00:00:00+00:00", "is before taco-bench's first version"),
    ("wall_time", 1e300, "1e+300 s is longer than the"),
    ("wall_time", float("inf"), "must be a finite number of seconds >= 0, got inf"),
    ("wall_time", -1.0, "must be a finite number of seconds >= 0, got -1.0"),
])
def test_time_fields_are_iso_8601_not_in_the_future_and_bounded(field, value, reason):
    record = a_record()
    record[field] = value
    with pytest.raises(ResultError) as info:
        validate_record(record, "r.json")
    assert info.value.field == field and reason in info.value.reason


def test_a_wall_time_up_to_the_projects_age_is_accepted():
    record = a_record()
    record["created"] = "2026-12-20T00:00:00+00:00"
    record["wall_time"] = (EARLIEST_RUN.replace(day=20, hour=0, minute=0, second=0)
                           - EARLIEST_RUN).total_seconds()
    validate_record(record, "r.json")


def test_submit_names_a_record_from_the_future(run_dir, capsys):
    edit_json(run_dir / RESULT_FILE, lambda r: r.update(created="2999-01-01"))
    assert submit_main([str(run_dir.parents[3]), "--dry-run"]) == 1
    assert (f"{run_dir / RESULT_FILE}: created: '2999-01-01' is not an ISO 8601 time"
            in no_traceback(capsys.readouterr().err))


# -- what a record says of its protocol and its overrides ---------------------------------------
def test_overrides_in_a_record_that_says_it_is_not_overridden_are_refused():
    record = a_record()
    record["overrides"], record["overridden"] = {"method.batch_size": 40}, False
    with pytest.raises(ResultError) as info:
        validate_record(record, "r.json")
    assert info.value.field == "overridden"
    assert "is false, and overrides lists method.batch_size" in info.value.reason


def test_a_protocol_version_the_card_does_not_have_is_refused(run_dir, capsys):
    edit_json(run_dir / RESULT_FILE, lambda r: r["protocol"].update(version=7))
    assert submit_main([str(run_dir.parents[3]), "--dry-run"]) == 1
    assert (f"{run_dir / RESULT_FILE}: protocol.version: is 7, and the mtrl-mt10 card it "
            "names by its hash is version 1" in capsys.readouterr().err)


# -- records the leaderboard cannot check ---------------------------------------------------------
def test_leaderboard_check_fails_on_a_record_of_a_protocol_with_no_card(run_dir, tmp_path,
                                                                         capsys):
    record = as_full(read_json(run_dir / RESULT_FILE))
    record["protocol"]["name"] = "nosuch"
    results = tmp_path / "results"
    path = results_with(record, results, protocol="nosuch")
    page = tmp_path / "leaderboard.md"
    assert leaderboard.main(["--results", str(results), "--out", str(page)]) == 1
    assert f"refused {path}: protocol.name: " in capsys.readouterr().err
    assert leaderboard.main(["--results", str(results), "--out", str(page), "--check"]) == 1
    err = capsys.readouterr().err
    assert f"  - refused {path}: protocol.name: " in err and "'nosuch'" in err

"""The battery's files surface (issue 35, items 5 and 6): what stands where a command
expects a file it reads from a user or a run folder.

A FIFO there made the command wait for ever (opening it blocks until a writer comes),
``/dev/zero`` filled the memory (a MemoryError, after minutes), and a huge file the same.
Every such read now goes through taco_bench/store/reading.py: a regular file (checked
before it is opened, and opened so that it cannot block), of at most a stated size, and
the answer is one line naming the file. Each case runs under :func:`battery.no_hang`,
so that the code before the issue fails it instead of hanging the suite.
"""

from __future__ import annotations

import os

import pytest
from battery import (
    BAD_FILE_WORDS,
    BAD_FILES,
    copy_run,
    no_hang,
    no_traceback,
    one_error_line,
    put_fifo,
    put_huge,
)

from taco_bench import leaderboard
from taco_bench.cli import EXIT_RUN, EXIT_USAGE
from taco_bench.evaluate import main as evaluate_main
from taco_bench.export import main as export_main
from taco_bench.records.stamps import STAMP_FILE
from taco_bench.store import reading
from taco_bench.store.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from taco_bench.store.reading import InputFileError
from taco_bench.store.run_files import METRICS, POLICY, REQUEST_FILE, RESULT_FILE
from taco_bench.submit import main as submit_main

KINDS = sorted(BAD_FILES)


@pytest.fixture
def run_dir(smoke_runs, tmp_path):
    return copy_run(smoke_runs, tmp_path / "runs")


# -- the reader itself -----------------------------------------------------------------------------
@pytest.mark.parametrize("kind", KINDS)
def test_the_reader_refuses_what_is_not_a_regular_file_before_opening_it(tmp_path, kind):
    path = tmp_path / "f.json"
    BAD_FILES[kind](path)
    with no_hang(), pytest.raises(InputFileError) as info:
        reading.read_text_limited(path, 1000, "thing")
    assert str(info.value) == (f"{path}: {BAD_FILE_WORDS[kind]}, where a thing must be a "
                               "regular file: replace it with the file itself")


def test_the_reader_refuses_a_file_over_its_limit_by_its_size(tmp_path):
    path = tmp_path / "big"
    put_huge(path, 3 * reading.MIB)
    with pytest.raises(InputFileError, match=r"is 3\.0 MiB, more than the 1\.0 MiB a thing"):
        reading.read_bytes_limited(path, reading.MIB, "thing")
    assert len(reading.read_bytes_limited(path, 3 * reading.MIB, "thing")) == 3 * reading.MIB


def test_the_reader_reads_through_a_symlink_to_a_regular_file(tmp_path):
    (tmp_path / "real.json").write_text('{"a": [1, 2.5]}')
    (tmp_path / "link.json").symlink_to(tmp_path / "real.json")
    assert reading.load_json(tmp_path / "link.json", "thing") == {"a": [1, 2.5]}


def test_json_at_the_depth_limit_reads_and_one_deeper_does_not(tmp_path):
    depth = reading.MAX_JSON_DEPTH
    assert reading.parse_json("[" * depth + "]" * depth, "x") is not None
    with pytest.raises(InputFileError, match="nests deeper than the"):
        reading.parse_json("[" * (depth + 1) + "]" * (depth + 1), "x")


@pytest.mark.parametrize("kind", [*KINDS, "huge"])
def test_a_checkpoint_that_is_no_file_a_run_wrote_is_a_checkpoint_error(tmp_path, kind):
    path = tmp_path / "checkpoint.pt"
    save_checkpoint(path, {"step": 1})
    if kind == "huge":
        put_huge(path, reading.CHECKPOINT_LIMIT + 1)  # sparse: no disk used
    else:
        BAD_FILES[kind](path)
    with no_hang(), pytest.raises(CheckpointError, match=f"^{path}: is "):
        load_checkpoint(path)


# -- a run folder's files, as submit meets them ----------------------------------------------------
@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("name", [RESULT_FILE, METRICS, POLICY])
def test_submit_names_a_run_file_that_is_no_regular_file(run_dir, capsys, name, kind):
    path = run_dir / name
    BAD_FILES[kind](path)
    with no_hang():
        assert submit_main([str(run_dir.parents[3]), "--dry-run"]) == 1
    err = no_traceback(capsys.readouterr().err)
    named = [line for line in err.splitlines() if f"{path}: " in line]
    assert named and f"{BAD_FILE_WORDS[kind]}, where a " in named[0], err


def test_submit_names_a_huge_metrics_file_by_its_size(run_dir, capsys):
    put_huge(run_dir / METRICS, reading.METRICS_LIMIT + 1)
    assert submit_main([str(run_dir.parents[3]), "--dry-run"]) == 1
    assert (f"{run_dir / METRICS}: is 1,073,741,825 bytes, more than the 1,073,741,824 "
            "bytes a metrics file can be" in no_traceback(capsys.readouterr().err))


@pytest.mark.parametrize("kind", KINDS)
def test_export_names_a_metrics_file_that_is_no_regular_file(run_dir, tmp_path, capsys, kind):
    BAD_FILES[kind](run_dir / METRICS)
    with no_hang():
        assert export_main([str(run_dir), "--csv", str(tmp_path / "m.csv")]) == EXIT_USAGE
    line = one_error_line(capsys.readouterr().err)
    assert f"{run_dir / METRICS}: {BAD_FILE_WORDS[kind]}" in line


@pytest.mark.parametrize("kind", KINDS)
def test_resume_names_a_run_json_that_is_no_regular_file(run_dir, capsys, kind):
    BAD_FILES[kind](run_dir / REQUEST_FILE)
    with no_hang():
        assert evaluate_main(["--resume", str(run_dir)]) == EXIT_RUN
    line = one_error_line(capsys.readouterr().err)
    assert f"{run_dir / REQUEST_FILE} is corrupt ({BAD_FILE_WORDS[kind]}" in line


# -- results/ and the published policies, as the leaderboard meets them ----------------------------
@pytest.fixture
def results(board, tmp_path):
    """results/ as submit makes it, every check passing (conftest.board), and its page."""
    assert leaderboard.main(["--results", str(board), "--out", str(tmp_path / "lb.md")]) == 0
    return board


@pytest.mark.parametrize("kind", KINDS)
def test_the_leaderboard_names_a_published_metrics_file_that_is_no_regular_file(
        results, tmp_path, capsys, kind):
    path = results / "mtrl-mt10" / "random" / "seed-0" / "final.metrics.jsonl"
    BAD_FILES[kind](path)
    with no_hang():
        assert leaderboard.main(["--results", str(results), "--out", str(tmp_path / "lb.md"),
                                 "--check"]) == 1
    err = capsys.readouterr().err
    assert f"refused {results / 'mtrl-mt10' / 'random' / 'seed-0.json'}: " \
           f"evidence.final.metrics: {path}: {BAD_FILE_WORDS[kind]}" in err
    assert "Traceback" not in err


@pytest.mark.parametrize("kind", KINDS)
def test_the_leaderboard_names_a_seed_file_that_is_no_regular_file(results, tmp_path, capsys,
                                                                    kind):
    path = results / "mtrl-mt10" / "random" / "seed-0.json"
    BAD_FILES[kind](path)
    with no_hang():
        assert leaderboard.main(["--results", str(results), "--out", str(tmp_path / "lb.md"),
                                 "--check"]) == EXIT_USAGE
    line = one_error_line(capsys.readouterr().err)
    assert f"{path}: : {BAD_FILE_WORDS[kind]}, where a result record must be" in line


def test_the_leaderboard_names_a_huge_seed_file_by_its_size(results, tmp_path, capsys):
    path = results / "mtrl-mt10" / "random" / "seed-0.json"
    put_huge(path, 2 * reading.JSON_LIMIT)
    assert leaderboard.main(["--results", str(results), "--out", str(tmp_path / "lb.md"),
                             "--check"]) == EXIT_USAGE
    assert f"{path}: : is 128.0 MiB, more than the 64.0 MiB a result record can be" in \
        one_error_line(capsys.readouterr().err)


@pytest.mark.parametrize("kind", KINDS)
def test_the_leaderboard_names_a_stamp_file_that_is_no_regular_file(results, tmp_path, capsys,
                                                                     kind):
    path = results / "mtrl-mt10" / "random" / STAMP_FILE
    BAD_FILES[kind](path)
    with no_hang():
        assert leaderboard.main(["--results", str(results), "--out",
                                 str(tmp_path / "lb.md")]) == EXIT_USAGE
    line = one_error_line(capsys.readouterr().err)
    assert f"{path}: (file): {BAD_FILE_WORDS[kind]}" in line


@pytest.mark.parametrize("kind", KINDS)
def test_leaderboard_check_names_a_page_that_is_no_regular_file(results, tmp_path, capsys,
                                                                kind):
    page = tmp_path / "lb.md"
    BAD_FILES[kind](page)
    with no_hang():
        assert leaderboard.main(["--results", str(results), "--out", str(page),
                                 "--check"]) == EXIT_USAGE
    assert f"{page}: {BAD_FILE_WORDS[kind]}" in one_error_line(capsys.readouterr().err)


def test_leaderboard_check_calls_a_fifo_figure_stale_without_opening_it(results, tmp_path,
                                                                        capsys):
    figure = tmp_path / leaderboard.FIGURES / "mtrl-mt10.png"
    put_fifo(figure)
    with no_hang():
        assert leaderboard.main(["--results", str(results), "--out", str(tmp_path / "lb.md"),
                                 "--check"]) == 1
    assert f"{figure} was drawn from other numbers" in capsys.readouterr().err


@pytest.mark.parametrize("kind", KINDS)
def test_verify_names_a_published_policy_that_is_no_regular_file(results, tmp_path, capsys,
                                                                  kind):
    policy = tmp_path / "policies" / "mtrl-mt10" / "random" / "seed-0" / "final.pt"
    policy.parent.mkdir(parents=True)
    BAD_FILES[kind](policy)
    with no_hang():
        assert leaderboard.main(["--results", str(results), "--verify",
                                 str(tmp_path / "policies")]) == 1
    err = no_traceback(capsys.readouterr().err)
    assert f"policy (final): {policy}: {BAD_FILE_WORDS[kind]}" in err
    assert not os.path.exists(results / "mtrl-mt10" / "random" / STAMP_FILE)

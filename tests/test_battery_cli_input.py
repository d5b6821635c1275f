"""The battery's command-line-input surface (issue 35, items 5 and 6): what a user types
on the command line, as ``evaluate`` meets it.

A wrong ``--set`` value (a batch smaller than its tasks, more evaluation episodes than
goals, a non-finite rate, exploration past the stage, a card version, a type the field
does not hold) is refused in one line naming the field and the fix, before anything is
written. An ``--out`` that holds shell syntax is printed back quoted in the resume hint
(the line is meant to be pasted: unquoted, ``$(...)`` in it ran). A finished run's
result.json nested 100,000 deep was a RecursionError traceback; it is one line. A
non-ASCII ``--out`` runs, its files where the README says. (The ``--set task_weights``
values are the cards surface's: tests/test_battery_cards.py.)
"""

from __future__ import annotations

import os
import shlex
import signal
import subprocess

import pytest
from battery import NESTED, RUN, copy_run, no_traceback, one_error_line

from taco_bench.cards.overrides import parse_overrides
from taco_bench.cards.protocols import load_protocol
from taco_bench.cards.schema import CardError
from taco_bench.cli import EXIT_RUN
from taco_bench.envs.goals import NUM_GOALS
from taco_bench.evaluate import main as evaluate_main
from taco_bench.methods.registry import get_method
from taco_bench.runner.protocol import RunRequest, run_protocol
from taco_bench.store.reading import MAX_JSON_DEPTH
from taco_bench.store.run_files import RESULT_FILE

SMOKE = ["--protocol", "mtrl-mt10", "--budget", "smoke", "--vector-mode", "sync",
         "--device", "cpu"]
MTSAC = ["--method", "mtsac", *SMOKE]
RANDOM = ["--method", "random", *SMOKE]
DEEP = f"nests deeper than the {MAX_JSON_DEPTH} levels JSON from taco-bench has"


def refusal(capsys) -> str:
    return one_error_line(capsys.readouterr().err)


# -- wrong --set values: refused before anything is written ------------------------------------
def test_a_batch_smaller_than_the_tasks_it_serves_is_refused(tmp_path, capsys):
    out = tmp_path / "runs"
    assert evaluate_main([*MTSAC, "--out", str(out), "--set", "batch_size=5"]) == 2
    assert not out.exists()
    line = refusal(capsys)
    assert "--set: batch_size: 5 is smaller than the 10 tasks of mt10" in line
    assert "set batch_size to at least 10" in line


def test_more_evaluation_episodes_than_goals_is_refused(tmp_path, capsys):
    out = tmp_path / "runs"
    assert evaluate_main([*RANDOM, "--out", str(out),
                          "--set", f"eval_episodes_per_task={NUM_GOALS + 1}"]) == 2
    assert not out.exists()
    line = refusal(capsys)
    assert f"eval_episodes_per_task: {NUM_GOALS + 1} is more than the {NUM_GOALS} goals" in line
    assert f"set it to at most {NUM_GOALS}" in line
    from taco_bench.cards import protocols

    assert protocols.METAWORLD_NUM_GOALS == NUM_GOALS  # the cards' copy of Meta-World's


@pytest.mark.parametrize("item", ["actor_lr=nan", "actor_lr=inf", "init_temperature=inf"])
def test_non_finite_learning_rates_and_temperatures_are_refused(tmp_path, capsys, item):
    name, _, text = item.partition("=")
    out = tmp_path / "runs"
    assert evaluate_main([*MTSAC, "--out", str(out), "--set", item]) == 2
    assert not out.exists()
    line = refusal(capsys)
    assert f"--set: {name}: must be a finite number, got {float(text)}" in line
    with pytest.raises(CardError, match=f"{name}: must be a finite number"):  # any card
        get_method("mtsac").card().with_config({name: float(text)}, "--set")


def test_exploration_beyond_the_stage_is_refused_and_the_fix_runs_there(tmp_path, capsys):
    out = tmp_path / "runs"
    assert evaluate_main([*RANDOM, "--out", str(out),
                          "--set", "exploration_env_steps=800"]) == 2
    assert not out.exists()
    line = refusal(capsys)
    assert "exploration_env_steps: 800 is more than the stage's total_env_steps=400" in line
    assert "set it to at most 400" in line
    assert evaluate_main([*RANDOM, "--out", str(out)]) == 0  # the corrected command
    assert (out / "mtrl-mt10" / "random" / "smoke" / "seed-0" / "result.json").exists()


def test_a_version_is_not_something_set_can_change(tmp_path, capsys):
    out = tmp_path / "runs"
    assert evaluate_main([*MTSAC, "--out", str(out), "--set", "version=2"]) == 2
    assert "--set: version: unknown card key 'version'" in refusal(capsys)
    assert not out.exists()


def test_a_finite_value_that_is_not_an_integer_stays_refused(tmp_path, capsys):
    # nan and inf in an integer field were refused by the card's type check already
    out = tmp_path / "runs"
    assert evaluate_main([*MTSAC, "--out", str(out), "--set", "batch_size=inf"]) == 2
    assert "batch_size: expected an integer, got inf" in refusal(capsys)
    assert not out.exists()


def test_bad_overrides_are_refused_before_running():
    fields = ["batch_size", "hidden_sizes"]
    with pytest.raises(CardError, match="did you mean 'batch_size'"):
        parse_overrides(["batch_sise=3"], fields)
    with pytest.raises(CardError, match="expected KEY=VALUE"):
        parse_overrides(["batch_size"], fields)
    assert parse_overrides(["hidden_sizes=[8, 8]"], fields).method == {"hidden_sizes": [8, 8]}


def test_an_override_of_the_wrong_type_names_the_field(tmp_path):
    request = RunRequest(method=get_method("mtsac"), protocol=load_protocol("mtrl"),
                         budget="smoke", seed=0, out=tmp_path, device="cpu",
                         vector_mode="sync", overrides=("batch_size=big",))
    with pytest.raises(CardError, match=r"--set: batch_size: expected an integer"):
        run_protocol(request)


# -- the resume hint: an --out that holds shell syntax ------------------------------------------
def test_the_resume_hint_after_a_ctrl_c_is_shell_quoted(tmp_path, monkeypatch, capsys):
    """The stop's ``continue with:`` line, pasted into bash, gives the run folder back as
    one word and runs nothing of it (``$(touch X)`` in the --out makes no X)."""
    from taco_bench.runner import stages

    build = stages.make_vector_env

    def ctrl_c_as_the_envs_start(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGINT)  # handled by the clean stop (loop/stopping.py)
        return build(*args, **kwargs)

    monkeypatch.setattr(stages, "make_vector_env", ctrl_c_as_the_envs_start)
    out = tmp_path / "my runs $(touch X) `touch Y`; touch Z 'q\""
    assert evaluate_main([*RANDOM, "--out", str(out)]) == 130
    run = out.joinpath(*RUN).resolve()
    (line,) = [text for text in capsys.readouterr().err.splitlines() if "continue with: " in text]
    hint = line.split("continue with: ", 1)[1]
    assert shlex.split(hint) == ["python", "-m", "taco_bench.evaluate", "--resume", str(run)]
    words = hint.removeprefix("python -m taco_bench.evaluate --resume ")
    done = subprocess.run(["bash", "-c", f"printf '%s\\n' {words}"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=30)
    assert done.returncode == 0 and done.stdout == f"{run}\n", done
    assert not any((tmp_path / name).exists() for name in "XYZ")  # nothing was run


# -- a finished run's record that evaluate reads again ------------------------------------------
def test_evaluate_refuses_a_finished_runs_result_json_nested_100000_deep_in_one_line(
        smoke_runs, tmp_path, capsys):
    """The same command again finds the run finished and reads its record: a
    RecursionError traceback before."""
    run_dir = copy_run(smoke_runs, tmp_path / "runs")
    (run_dir / RESULT_FILE).write_text(NESTED)
    assert evaluate_main([*RANDOM, "--out", str(tmp_path / "runs")]) == EXIT_RUN
    line = one_error_line(no_traceback(capsys.readouterr().err))
    assert f"{run_dir / RESULT_FILE}: : {DEEP}" in line and "it was left untouched" in line
    assert (run_dir / RESULT_FILE).read_text() == NESTED


# -- paths that are not ASCII ---------------------------------------------------------------------
def test_an_out_that_is_not_ascii_runs_and_its_files_are_where_the_readme_says(tmp_path,
                                                                              capsys):
    out = tmp_path / "résultats 実験 Ω"
    assert evaluate_main([*RANDOM, "--out", str(out)]) == 0
    run = out / "mtrl-mt10" / "random" / "smoke" / "seed-0"  # <protocol>/<method>/<budget>/
    for name in ("run.json", "metrics.jsonl", "policy.pt", "result.json"):
        assert (run / name).is_file(), sorted(p.name for p in run.iterdir())
    assert f"result record: {run / RESULT_FILE}" in capsys.readouterr().out
    assert evaluate_main(["--resume", str(run)]) == 0  # read back from there too

"""The battery's cards surface (issue 35, items 5 and 6): card folders and files a user
breaks, and card values given on the command line.

Each case fails on the code before the issue: two cards that claim one alias (the
later won, silently), a card file that is not UTF-8 (a UnicodeDecodeError traceback in
every command), a ``TACO_BENCH_CARDS`` folder that does not exist (reported as "reference
method 'anil' has no card", or as every protocol unknown), and ``--set task_weights``
naming a task the run does not train (it ran, with P silently uniform). Each is now one
line naming the files, the folder and the variable, or the tasks and the valid ones.
"""

from __future__ import annotations

import subprocess
import sys

import pytest
from battery import copy_run, one_error_line

from taco_bench import leaderboard
from taco_bench.cards.protocols import load_protocol
from taco_bench.cards.schema import CardError
from taco_bench.cards.tasksets import load_task_set
from taco_bench.cli import EXIT_USAGE
from taco_bench.evaluate import main as evaluate_main
from taco_bench.submit import main as submit_main

SMOKE = ["--budget", "smoke", "--vector-mode", "sync", "--device", "cpu"]


def evaluate_refusal(capsys, out, *args: str) -> str:
    """evaluate's refusal of ``args``: exit 2, one line, nothing written."""
    assert evaluate_main([*args, *SMOKE, "--out", str(out)]) == EXIT_USAGE
    assert not out.exists()
    return one_error_line(capsys.readouterr().err)


# -- aliases ---------------------------------------------------------------------------------------
def test_two_cards_that_claim_one_alias_are_refused_naming_both(card_root, tmp_path, capsys):
    protocols = card_root / "protocols"
    path = protocols / "transfer-mt10.toml"
    path.write_text(path.read_text().replace('aliases = ["transfer"]',
                                             'aliases = ["transfer", "mtrl"]'))
    line = evaluate_refusal(capsys, tmp_path / "runs", "--method", "random",
                            "--protocol", "mtrl")
    assert (f"{path}: aliases: 'mtrl' is claimed also by {protocols / 'mtrl-mt10.toml'}: "
            "an alias names one protocol; remove it from one of the two cards") in line
    with pytest.raises(CardError, match="is claimed also by"):  # every load, not only aliases
        load_protocol("mtrl-mt50", card_root)


def test_an_alias_that_is_another_cards_name_is_refused(card_root):
    path = card_root / "protocols" / "transfer-mt10.toml"
    path.write_text(path.read_text().replace('aliases = ["transfer"]',
                                             'aliases = ["transfer", "mtrl-mt50"]'))
    with pytest.raises(CardError) as info:
        load_protocol("mtrl-mt50", card_root)
    assert str(info.value) == (
        f"{path}: aliases: 'mtrl-mt50' is the name of the card "
        f"{card_root / 'protocols' / 'mtrl-mt50.toml'}: remove the alias")


# -- card files and folders that cannot be read ---------------------------------------------------
def test_a_card_that_is_not_utf8_is_one_line_naming_it(card_root, tmp_path, capsys):
    path = card_root / "protocols" / "mtrl-mt50.toml"
    path.write_bytes(path.read_bytes() + "# caf\xe9\n".encode("latin-1"))
    line = evaluate_refusal(capsys, tmp_path / "runs", "--method", "random",
                            "--protocol", "mtrl")
    assert f"{path}: is not UTF-8 text (byte " in line and "save it as UTF-8" in line
    assert submit_main([str(tmp_path), "--dry-run"]) == 1  # no records: its own problem
    capsys.readouterr()
    results = tmp_path / "results"
    results.mkdir()
    assert leaderboard.main(["--results", str(results), "--out", str(tmp_path / "lb.md"),
                             "--check"]) == EXIT_USAGE
    assert f"{path}: is not UTF-8 text" in one_error_line(capsys.readouterr().err)


def test_a_task_set_card_that_is_not_utf8_is_one_line_naming_it(card_root):
    path = card_root / "envs" / "mt10.toml"
    path.write_bytes(b"\xff\xfe" + path.read_bytes())
    with pytest.raises(CardError, match=f"^{path}: is not UTF-8 text"):
        load_task_set("mt10", card_root)


def test_a_cards_folder_that_does_not_exist_is_one_line_naming_it_and_the_variable(
        tmp_path, monkeypatch, capsys):
    missing = tmp_path / "no-such-cards"
    monkeypatch.setenv("TACO_BENCH_CARDS", str(missing))
    line = evaluate_refusal(capsys, tmp_path / "runs", "--method", "random",
                            "--protocol", "mtrl")
    assert line == (f"error: {missing}: does not exist, and TACO_BENCH_CARDS names it as the "
                    "folder of the cards: point TACO_BENCH_CARDS at a folder holding envs/, "
                    "protocols/ and baselines/, or unset it to use the cards taco-bench ships")


@pytest.mark.parametrize("tool", ["evaluate", "submit", "leaderboard", "smoke"])
def test_a_cards_folder_that_does_not_exist_is_one_line_from_the_start(tool, tmp_path,
                                                                       smoke_runs):
    """As a user meets it: a new process, whose import registers the envs from the cards
    (that warned in two more lines before the tool's own)."""
    runs = tmp_path / "runs"
    copy_run(smoke_runs, runs)  # a record, whose checks need the cards
    args = {"evaluate": ["--method", "random", "--protocol", "mtrl", *SMOKE],
            "submit": [str(runs), "--dry-run"],
            "leaderboard": ["--results", str(tmp_path), "--check"],
            "smoke": ["--list"]}[tool]
    missing = tmp_path / "no-such-cards"
    env = {"PATH": "/usr/bin:/bin", "TACO_BENCH_CARDS": str(missing)}
    done = subprocess.run([sys.executable, "-m", f"taco_bench.{tool}", *args], env=env,
                          cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert done.returncode == EXIT_USAGE, done.stderr
    line = one_error_line(done.stderr)
    assert f"{missing}: does not exist, and TACO_BENCH_CARDS names it" in line


# -- card values on the command line ---------------------------------------------------------------
def test_task_weights_naming_a_task_the_run_does_not_train_are_refused(tmp_path, capsys):
    line = evaluate_refusal(capsys, tmp_path / "runs", "--method", "taco",
                            "--protocol", "mtrl", "--set", "task_weights={nosuch=1.0}")
    tasks = ", ".join(load_task_set("mt10").tasks)
    assert line == ("error: --set: task_weights: names 'nosuch', which is not among the tasks "
                    "of mtrl-mt10 (a weight of a task the run does not train is never "
                    f"applied): use the valid tasks, {tasks}")


def test_task_weights_of_a_task_of_another_task_set_are_refused(tmp_path, capsys):
    line = evaluate_refusal(capsys, tmp_path / "runs", "--method", "taco", "--protocol",
                            "mtrl", "--set", "task_weights={reach=2.0,sweep=2.0,nosuch=3.0}")
    assert "task_weights: names 'sweep', 'nosuch', which are not among the tasks" in line


def test_task_weights_in_a_card_must_name_metaworld_tasks(card_root, tmp_path, capsys):
    path = card_root / "baselines" / "taco.toml"
    text = path.read_text()
    assert "\npick-place = 2.0\n" in text  # in [config.task_weights]
    path.write_text(text.replace("\npick-place = 2.0\n", "\npick-plaec = 2.0\n"))
    line = evaluate_refusal(capsys, tmp_path / "runs", "--method", "taco",
                            "--protocol", "mtrl")
    assert f"{path}: task_weights: names 'pick-plaec', which is not among the Meta-World " \
           "tasks" in line

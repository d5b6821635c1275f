"""Issue 26, items 7 and 6 (the leaderboard's part): one-line errors in every CLI.

plot, export and leaderboard refuse an output path they cannot write (a file where a
folder goes, a folder where a file goes, a path under a file) in one line on stderr,
before anything is written; export names a metrics line that is JSON but not an
object; leaderboard --verify names the record and the tensor of a policy that does
not fit its network, refuses the records of a method that is not installed, skips
(and lists, with why) those of a protocol it has no card for, as the build does
(--check fails on them). A method whose update raises or whose actions are NaN stops its
run with one line naming the method and the env step, exit status 4 (not an OS error's
1), its checkpoints kept. (The Ctrl-C cases, of verify, submit --verify, the env workers'
start and an evaluation's, are the battery's signals surface: test_battery_signals.py;
the verify fixtures are conftest's.)
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from battery import verifiable_run

from taco_bench import leaderboard
from taco_bench.cli import EXIT_METHOD, EXIT_OS
from taco_bench.evaluate import main as evaluate_main
from taco_bench.export import main as export_main
from taco_bench.plot import main as plot_main
from taco_bench.records.evidence_files import file_sha256
from taco_bench.store.checkpoint import load_checkpoint, save_checkpoint


def one_error_line(text: str) -> str:
    lines = text.strip().splitlines()
    assert len(lines) == 1, f"not one line:\n{text}"
    assert lines[0].startswith("error: "), lines[0]
    return lines[0]


def tree(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


@pytest.fixture
def random_run(smoke_runs) -> Path:
    """The folder of random's smoke run of mtrl-mt10 (a record and a metrics file)."""
    smoke_runs.get("random", "mtrl-mt10")
    return smoke_runs.out / "mtrl-mt10" / "random"


# -- output paths that cannot be written ------------------------------------------------------
@pytest.mark.parametrize("under", [False, True], ids=["a-file", "under-a-file"])
def test_plot_out_that_is_or_is_under_a_file_is_one_line(random_run, tmp_path, capsys, under):
    taken = tmp_path / "taken"
    taken.write_text("mine")
    out = taken / "plots" if under else taken
    assert plot_main([str(random_run), "--out", str(out)]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert f"--out {out}" in line and ("is a file" in line)
    assert taken.read_text() == "mine" and tree(tmp_path) == ["taken"]


@pytest.mark.parametrize("case", ["a-folder", "under-a-file"])
def test_export_csv_that_is_a_folder_or_under_a_file_is_one_line(random_run, tmp_path, capsys,
                                                                case):
    (tmp_path / "folder").mkdir()
    (tmp_path / "taken").write_text("mine")
    csv = tmp_path / "folder" if case == "a-folder" else tmp_path / "taken" / "t.csv"
    assert export_main([str(random_run), "--csv", str(csv)]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert f"--csv {csv}" in line
    assert ("is a folder: name the file" if case == "a-folder" else "taken is a file") in line
    assert tree(tmp_path) == ["folder", "taken"]  # no temporary file left


def test_export_to_a_place_the_os_refuses_is_one_line_with_its_own_status(random_run, capsys):
    assert export_main([str(random_run), "--csv", "/proc/taco-bench.csv"]) == EXIT_OS
    assert "cannot write /proc/taco-bench.csv" in one_error_line(capsys.readouterr().err)


def test_export_names_a_json_line_that_is_not_an_object(random_run, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(random_run, run)
    path = next(run.rglob("metrics.jsonl"))
    lines = path.read_text().splitlines(keepends=True)
    path.write_text("".join([lines[0], "[1, 2]\n", *lines[1:]]))
    assert export_main([str(run), "--csv", str(tmp_path / "t.csv")]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert f"{path}:2: a JSON list" in line
    assert not (tmp_path / "t.csv").exists()


@pytest.mark.parametrize("case", ["under-a-file", "a-folder", "figures-a-file"])
def test_leaderboard_out_it_cannot_write_is_one_line(tmp_path, capsys, case):
    results = tmp_path / "results"
    results.mkdir()
    (tmp_path / "taken").write_text("mine")
    out = {"under-a-file": tmp_path / "taken" / "leaderboard.md",
           "a-folder": results,
           "figures-a-file": tmp_path / "lb.md"}[case]
    if case == "figures-a-file":
        (tmp_path / "leaderboard").write_text("mine")  # where the page's figures go
    assert leaderboard.main(["--results", str(results), "--out", str(out)]) == 2
    assert f"--out {out}" in one_error_line(capsys.readouterr().err)
    assert (tmp_path / "taken").read_text() == "mine" and not (tmp_path / "lb.md").exists()


# -- leaderboard --verify ---------------------------------------------------------------------
def put(results: Path, protocol: str, folder: str, record: dict) -> Path:
    path = results / protocol / folder / f"seed-{record['seed']}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record))
    return path


def verify(results: Path, policies: Path) -> int:
    return leaderboard.main(["--results", str(results), "--verify", str(policies)])


def test_verify_names_the_record_and_tensor_of_a_policy_of_the_wrong_shape(submitted, capsys):
    """A policy whose hash the record carries (a forger recomputes it) but whose actor
    layer is of another width: a traceback from torch before."""
    results, policies = submitted
    assert verify(results, policies) == 0  # the real one passes
    path = policies / "mtrl-mt10" / "mtsac" / "seed-0" / "final.pt"
    state = load_checkpoint(path)
    state["policy"]["actor"]["layers.1.weight"] = torch.zeros(64, 32)
    save_checkpoint(path, state)
    record_path = results / "mtrl-mt10" / "mtsac" / "seed-0.json"
    record = json.loads(record_path.read_text())
    record["evidence"]["final"]["policy"] = file_sha256(path)
    record_path.write_text(json.dumps(record))
    capsys.readouterr()
    assert verify(results, policies) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert (f"mtrl-mt10/mtsac/seed-0: policy (final): {path} does not fit the network" in err)
    assert "tensor actor.layers.1.weight is [64, 32] in the file, [32, 32] in the network" in err


def test_records_it_cannot_check_are_refused_or_skipped_with_why_and_listed_by_the_build(
        submitted, tmp_path, capsys):
    """A plugin that is not installed: its row is on the page, so verify refuses it (it
    cannot be evaluated). A protocol with no card: no page shows it; verify, the build and
    --check list it as skipped, with why (verify stopped in a traceback before, and the
    build left it out silently)."""
    results, policies = submitted
    record = json.loads((results / "mtrl-mt10" / "mtsac" / "seed-0.json").read_text())
    plugin = json.loads(json.dumps(record))
    plugin["method"]["name"] = "gone_plugin:m"
    put(results, "mtrl-mt10", "gone_plugin__m", plugin)
    unknown = json.loads(json.dumps(record))
    unknown["protocol"]["name"] = "mtrl-mt99"
    unknown_path = put(results, "mtrl-mt99", "mtsac", unknown)

    assert verify(results, policies) == 1
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err
    plugin_path = results / "mtrl-mt10" / "gone_plugin__m" / "seed-0.json"
    gone = f"refused {plugin_path}: method.name: "  # its card cannot be checked
    why = f"refused {unknown_path}: protocol.name: "  # no card: none of its checks can run
    assert gone in captured.err and "gone_plugin:m" in captured.err and why in captured.err
    assert "verifying mtrl-mt10/mtsac/seed-0" in captured.out  # the others are checked
    assert "verified 1 record(s)" in captured.err and "refusal(s)" in captured.err

    page = tmp_path / "leaderboard.md"
    assert leaderboard.main(["--results", str(results), "--out", str(page)]) == 1
    assert why in capsys.readouterr().err
    # --check fails on them, naming them (issue 35: a build shows only what it checked)
    assert leaderboard.main(["--results", str(results), "--out", str(page), "--check"]) == 1
    err = capsys.readouterr().err
    assert f"  - {why}" in err and f"  - {gone}" in err


def test_submit_verify_names_the_file_and_tensor_of_a_policy_of_the_wrong_shape(
        tiny_cards, tmp_path, monkeypatch, capsys):
    """As leaderboard --verify does: a traceback from torch before."""
    from taco_bench import submit

    runs = verifiable_run(tiny_cards, tmp_path, monkeypatch)
    run = runs / "mtrl-mt10" / "mtsac" / "full" / "seed-0"
    path = run / "policy.pt"
    state = load_checkpoint(path)
    state["policy"]["actor"]["layers.1.weight"] = torch.zeros(64, 32)
    save_checkpoint(path, state)
    record = json.loads((run / "result.json").read_text())
    record["evidence"]["final"]["policy"] = file_sha256(path)  # as a forger would
    (run / "result.json").write_text(json.dumps(record))
    capsys.readouterr()
    assert submit.main([str(runs), "--verify", "--results", str(tmp_path / "results"),
                        "--policies", str(tmp_path / "policies")]) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err and not (tmp_path / "results").exists()
    assert f"policy (final): {path} does not fit the network" in err
    assert "tensor actor.layers.1.weight is [64, 32] in the file, [32, 32] in the network" in err


# -- a method that fails during training ------------------------------------------------------
FAULTY = '''
from taco_bench.methods.mtsac import MTSAC
from taco_bench.methods.random_agent import RandomMethod


class RaisingUpdate(MTSAC):
    """MT-SAC whose update raises."""

    name = "taco_bench_faulty:raising"

    def update(self, batch):
        raise ZeroDivisionError("the plugin's bug")


class NaNActions(MTSAC):
    """MT-SAC whose training actions are NaN."""

    name = "taco_bench_faulty:nan"

    def act(self, obs, task_ids, deterministic):
        actions = super().act(obs, task_ids, deterministic)
        return actions if deterministic else actions * float("nan")


class RaisingLosses(MTSAC):
    """MT-SAC whose losses raise: a lone update and a stacked one alike."""

    name = "taco_bench_faulty:losses"

    def losses(self, batch, noise):
        raise ZeroDivisionError("the plugin's loss bug")


class NaNRandom(RandomMethod):
    """A method that never learns (scored once) and acts NaN."""

    name = "taco_bench_faulty:nan-random"

    def act(self, obs, task_ids, deterministic):
        return super().act(obs, task_ids, deterministic) * float("nan")
'''


@pytest.fixture
def faulty_plugin(tmp_path, monkeypatch):
    """An installed plugin of two broken methods (as tests/test_plugins.py installs one)."""
    site = tmp_path / "site"
    (site / "taco_bench_faulty").mkdir(parents=True)
    (site / "taco_bench_faulty" / "__init__.py").write_text(FAULTY)
    info = site / "taco_bench_faulty-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: taco_bench_faulty\n"
                                   "Version: 0.1\n")
    (info / "entry_points.txt").write_text(
        "[taco_bench.methods]\nraising = taco_bench_faulty:RaisingUpdate\n"
        "nan = taco_bench_faulty:NaNActions\nlosses = taco_bench_faulty:RaisingLosses\n"
        "nan-random = taco_bench_faulty:NaNRandom\n")
    monkeypatch.syspath_prepend(str(site))


@pytest.mark.parametrize(("method", "what"), [
    ("raising", "its update raised ZeroDivisionError: the plugin's bug"),
    ("nan", "it gave non-finite actions (training), e.g. [nan, nan, nan, nan]"),
])
def test_a_method_that_fails_stops_in_one_line_with_its_checkpoint_kept(
        faulty_plugin, tmp_path, capsys, method, what):
    """Its updates and its own actions start at env step 200, just after the smoke card's
    checkpoint there (exploration stretched to it); a traceback before (and, for NaN, the
    env's ValueError, from a worker process with async envs)."""
    out = tmp_path / "runs"
    status = evaluate_main(["--method", f"taco_bench_faulty:{method}", "--protocol", "mtrl",
                            "--budget", "smoke", "--vector-mode", "sync", "--out", str(out),
                            "--set", "exploration_env_steps=200"])
    assert status == EXIT_METHOD and EXIT_METHOD != EXIT_OS
    run = out / "mtrl-mt10" / f"taco_bench_faulty__{method}" / "smoke" / "seed-0"
    line = one_error_line(capsys.readouterr().err)
    assert f"method 'taco_bench_faulty:{method}' failed at env step 200 of {run}: {what}" in line
    assert f"--resume {run.resolve()}" in line
    assert load_checkpoint(run / "checkpoint.pt")["vstep"] * 2 == 200  # kept, loads
    assert not (run / "result.json").exists()


def test_a_method_that_never_learns_and_acts_nan_stops_in_one_line(faulty_plugin, tmp_path,
                                                                    capsys):
    """Scored once, at env step 0 (stages.evaluate_only): the env's ValueError and a
    traceback before."""
    out = tmp_path / "runs"
    status = evaluate_main(["--method", "taco_bench_faulty:nan-random", "--protocol", "mtrl",
                            "--budget", "smoke", "--vector-mode", "sync", "--out", str(out)])
    assert status == EXIT_METHOD
    run = out / "mtrl-mt10" / "taco_bench_faulty__nan-random" / "smoke" / "seed-0"
    line = one_error_line(capsys.readouterr().err)
    assert (f"method 'taco_bench_faulty:nan-random' failed at env step 0 of {run}: it gave "
            "non-finite actions (evaluation)") in line
    assert not (run / "result.json").exists()


def test_a_stacked_update_that_raises_stops_in_one_line(faulty_plugin, tmp_path, capsys):
    """Seeds stacked into one update (loop/stack.py): a traceback before."""
    out = tmp_path / "runs"
    status = evaluate_main(["--method", "taco_bench_faulty:losses", "--protocol", "mtrl",
                            "--budget", "smoke", "--vector-mode", "sync", "--out", str(out),
                            "--seeds", "0-1", "--stack", "--set", "exploration_env_steps=200"])
    assert status == EXIT_METHOD
    run = out / "mtrl-mt10" / "taco_bench_faulty__losses" / "smoke" / "seed-0"
    line = one_error_line(capsys.readouterr().err)
    assert (f"method 'taco_bench_faulty:losses' failed at env step 200 of {run}: the stacked "
            "update of 2 seeds raised ZeroDivisionError: the plugin's loss bug") in line
    for seed in (0, 1):
        kept = out / "mtrl-mt10" / "taco_bench_faulty__losses" / "smoke" / f"seed-{seed}"
        assert load_checkpoint(kept / "checkpoint.pt")["vstep"] * 2 == 200

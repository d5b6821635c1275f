"""The battery's signals surface (issue 35, items 5 and 6): a Ctrl-C (SIGINT) or a kill
(SIGKILL) at any moment of a command.

A Ctrl-C ends in exit status 130 and one line saying what it stopped, never a
traceback: while Python imports the package, while the env workers start, while an
evaluation or --verify runs, and while a training run sets up its first stage (with only
run.json written, the line said "stopped at a checkpoint" of a checkpoint never made; it
says the stage had not begun, and the --resume it names runs). A SIGKILL of the
leaderboard while it writes leaves the page and its leaderboard/ folder as they were or
a journal the next build plays to the end, and no temporary file after that build (the
figures were drawn in place, a kill left half a PNG and every build's orphans stayed).

Kept where their fixtures are: a SIGKILL or SIGINT/SIGTERM of a training run and its
resume to the same numbers (test_runner.py, whose module fixture holds the uninterrupted
run), a killed sweep's lock (test_concurrency.py), a SIGKILL while a submit commits
(test_battery_transactions.py). Not tested: a run folder deleted while its run runs (the
run must be caught between two writes of a real process: not cheap enough here).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from battery import verifiable_run

from taco_bench import leaderboard
from taco_bench.evaluate import main as evaluate_main
from taco_bench.store.transaction import pending


def tree(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


def as_from_a_terminal() -> None:
    """In the child, before it runs: SIGINT handled by default and not blocked, as a
    command typed in a terminal starts. A test run started in the background of a
    shell without job control (`nox ... &` in a script) inherits SIGINT ignored, and
    an ignored signal survives exec: Python then never raises KeyboardInterrupt, and
    the test would check nothing (seen: exit 0 after a fresh-clone CI run started so)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


def ctrl_c_after_first_line(command: list[str], cwd: Path):
    """Run ``command`` as from a terminal and send it SIGINT once it prints its first
    line (it evaluates from then on): (that line, the exit status, stderr, the tree of
    ``cwd`` before)."""
    before = tree(cwd)
    process = subprocess.Popen([sys.executable, "-m", *command], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, cwd=cwd,
                               preexec_fn=as_from_a_terminal)
    try:
        first = process.stdout.readline()  # evaluating a policy now
        process.send_signal(signal.SIGINT)
        _, err = process.communicate(timeout=60)
    finally:
        process.kill()
    return first, process.returncode, err, before


# -- Ctrl-C while Python imports the package -------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("delay", [0.15, 0.4, 0.8, 1.5, 3.0])
def test_ctrl_c_at_any_moment_exits_130_without_a_traceback(tmp_path, delay):
    """A real SIGINT, from while Python imports the package to once the run has begun."""
    command = [sys.executable, "-m", "taco_bench.evaluate", "--method", "mtsac", "--protocol",
               "mtrl", "--budget", "smoke", "--vector-mode", "sync", "--out",
               str(tmp_path / "runs")]
    # as from a terminal: SIGINT at its default, whatever the test runner's is
    child = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    time.sleep(delay)
    child.send_signal(signal.SIGINT)
    try:
        out, err = child.communicate(timeout=180)
    except subprocess.TimeoutExpired:
        child.kill()
        raise
    if child.returncode == 0:
        pytest.skip(f"the run ended before the signal at {delay} s")
    assert child.returncode == 130, (out, err)
    assert "Traceback" not in err, err
    assert err.strip(), "a Ctrl-C says what it stopped"


def test_an_interrupt_that_class_creation_wrapped_is_still_an_interrupt():
    """Seen at 0.15 s under load: Ctrl-C inside a cached_property's __set_name__ (the
    ipaddress module's import) reached the hook as a RuntimeError caused by it."""
    from taco_bench._startup import _is_interrupt

    try:
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as err:
            raise RuntimeError("Error calling __set_name__") from err
    except RuntimeError as wrapped:
        assert _is_interrupt(wrapped)
    assert not _is_interrupt(RuntimeError("a bug")) and not _is_interrupt(None)


# -- Ctrl-C while a command evaluates ------------------------------------------------------------
def test_ctrl_c_during_verify_exits_130_in_one_line(submitted, tiny_cards, tmp_path):
    results, policies = submitted
    first, returncode, err, before = ctrl_c_after_first_line(
        ["taco_bench.leaderboard", "--results", str(results), "--verify", str(policies)],
        tmp_path)
    assert first.startswith("verifying mtrl-mt10/mtsac/seed-0")
    assert returncode == 130, err
    assert err.strip().splitlines() == [
        "stopped by Ctrl-C before anything was written: run the same command again"]
    assert tree(tmp_path) == before


def test_ctrl_c_during_submit_verify_exits_130_in_one_line(tiny_cards, tmp_path,
                                                          monkeypatch):
    runs = verifiable_run(tiny_cards, tmp_path, monkeypatch)
    first, returncode, err, before = ctrl_c_after_first_line(
        ["taco_bench.submit", str(runs), "--verify", "--results", str(tmp_path / "results"),
         "--policies", str(tmp_path / "policies")], tmp_path)
    assert first.startswith("verifying ") and "result.json" in first
    assert returncode == 130, err
    assert err.strip().splitlines() == [
        "stopped by Ctrl-C before anything was written: run the same command again"]
    assert tree(tmp_path) == before


# -- Ctrl-C while the env workers start (issue 26 item 6) -------------------------------------
# A process in a session of its own (so that its Ctrl-C reaches no other) that starts the
# async env workers under the runs' clean stop and, once the forkserver they fork from is
# started (seconds of importing its preload follow), sends SIGINT to its whole group, as a
# terminal's Ctrl-C does.
CTRL_C_AS_WORKERS_START = """
import os, signal, threading, time
from taco_bench.envs.sharded import ShardedVectorEnv
from taco_bench.loop.stopping import requested, stop_on_signals

def forkserver_started():
    me = os.getpid()
    for tid in os.listdir(f"/proc/{me}/task"):
        for pid in open(f"/proc/{me}/task/{tid}/children").read().split():
            try:
                if b"multiprocessing.forkserver" in open(f"/proc/{pid}/cmdline", "rb").read():
                    return True
            except OSError:  # the child ended between the listing and the read
                continue
    return False

def ctrl_c_once_the_forkserver_starts():
    while not forkserver_started():
        time.sleep(0.005)
    os.killpg(0, signal.SIGINT)

threading.Thread(target=ctrl_c_once_the_forkserver_starts, daemon=True).start()
with stop_on_signals():
    envs = ShardedVectorEnv("TaCoBench/reach-v0", 2, workers=2)
    envs.close()
    print("stop asked:", requested())
"""


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="reads /proc (Linux)")
def test_ctrl_c_while_env_workers_start_kills_no_process_and_asks_the_stop():
    """The forkserver died of it (a traceback of its own, or none) and the parent's
    start ended in an EOFError traceback; now the workers start, no process prints a
    traceback, and the parent's handler heard the signal (the run's clean stop)."""
    done = subprocess.run([sys.executable, "-c", CTRL_C_AS_WORKERS_START], capture_output=True,
                          text=True, timeout=120, start_new_session=True)
    assert "Traceback" not in done.stderr, done.stderr
    assert done.returncode == 0 and done.stdout.strip() == f"stop asked: {signal.SIGINT.value}"


def test_ctrl_c_while_an_evaluation_starts_exits_130_and_its_resume_runs(tmp_path, monkeypatch,
                                                                         capsys):
    """A method that does not learn is scored once (stages.evaluate_only), and ran its
    evaluation to the end with exit 0 after a Ctrl-C; now it stops before the next wave
    of episodes, with one line naming the --resume command, which then runs, and so does
    the same command again (it refused: "already holds a run")."""
    from taco_bench.runner import stages

    build = stages.make_vector_env

    def ctrl_c_as_the_envs_start(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGINT)  # handled by the clean stop (loop/stopping.py)
        return build(*args, **kwargs)

    monkeypatch.setattr(stages, "make_vector_env", ctrl_c_as_the_envs_start)
    command = ["--method", "random", "--protocol", "mtrl", "--budget", "smoke",
               "--vector-mode", "sync", "--out", str(tmp_path)]
    assert evaluate_main(command) == 130
    run = tmp_path / "mtrl-mt10" / "random" / "smoke" / "seed-0"
    err = capsys.readouterr().err.strip().splitlines()
    assert err[0].startswith("SIGINT: stopping") and len(err) == 2, err
    assert err[1].startswith("stopped by SIGINT before its evaluation ended")
    assert err[1].endswith(f"continue with: python -m taco_bench.evaluate --resume {run}")
    assert tree(run) == ["run.json"]  # nothing half-written
    monkeypatch.undo()
    shutil.copytree(tmp_path, tmp_path.parent / "again")
    assert evaluate_main(["--resume", str(run)]) == 0
    assert (run / "result.json").exists()
    capsys.readouterr()
    copy = tmp_path.parent / "again"  # the stopped run as it was left, in another --out
    assert evaluate_main([*command[:-1], str(copy)]) == 0  # the same command, not --resume
    assert "holds this run, unfinished: continuing it" in capsys.readouterr().out
    resumed = json.loads((run / "result.json").read_text())
    again = json.loads((copy / run.relative_to(tmp_path) / "result.json").read_text())
    assert again["metrics"] == resumed["metrics"]


# -- Ctrl-C while a training run sets up its first stage --------------------------------------
# The smoke run, exploring its whole (shortened) budget: no update, so that the resume is
# seconds; the stop is the training loop's all the same.
SHORT = ["--set", "total_env_steps=40", "--set", "exploration_env_steps=40",
         "--set", "eval_interval=40", "--set", "checkpoint_interval=40"]


def test_ctrl_c_once_a_training_runs_request_is_written_says_no_checkpoint_and_resumes(
        tmp_path, capsys):
    """SIGINT as run.json appears (the agent and the envs still to build): the line
    said "stopped by SIGINT at a checkpoint" where none was written; it says the stage
    had not begun, and the --resume it names runs the stage from its start."""
    out = tmp_path / "runs"
    run = out.joinpath("mtrl-mt10", "mtsac", "smoke", "seed-0")
    child = subprocess.Popen(
        [sys.executable, "-m", "taco_bench.evaluate", "--method", "mtsac", "--protocol",
         "mtrl", "--budget", "smoke", "--seeds", "0", "--vector-mode", "sync", *SHORT,
         "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        preexec_fn=as_from_a_terminal)
    try:
        deadline = time.monotonic() + 120
        while not (run / "run.json").exists() and child.poll() is None:
            assert time.monotonic() < deadline, "no run.json after 120 s"
            time.sleep(0.005)
        child.send_signal(signal.SIGINT)
        _, err = child.communicate(timeout=120)
    finally:
        child.kill()
    assert child.returncode == 130, err
    assert "Traceback" not in err, err
    (line,) = [text for text in err.splitlines() if text.startswith("stopped by SIGINT")]
    assert not (run / "checkpoint.pt").exists(), tree(run)
    assert "at a checkpoint" not in line
    assert line == ("stopped by SIGINT before this stage began (nothing of it to keep); "
                    f"continue with: python -m taco_bench.evaluate --resume {run.resolve()}")
    assert tree(run) == [".lock", "run.json"]  # the request, and the stage's lock file
    assert evaluate_main(["--resume", str(run)]) == 0
    assert json.loads((run / "result.json").read_text())["overrides"]["total_env_steps"] == 40


# -- SIGKILL of the leaderboard while it writes ---------------------------------------------------
# A child that builds the page and SIGKILLs itself at its Nth rename (os.replace: each
# atomic write's, then each move of the transaction), counted from the build's writes on.
KILLER = textwrap.dedent("""
    import os, signal, sys
    from taco_bench import leaderboard
    n, count, real = int(sys.argv[1]), [0], os.replace
    def dies(*args, **kwargs):
        count[0] += 1
        if count[0] == n:
            os.kill(os.getpid(), signal.SIGKILL)
        return real(*args, **kwargs)
    finish = leaderboard.finish_killed_build
    def armed(*args):
        os.replace = dies
        return finish(*args)
    leaderboard.finish_killed_build = armed
    sys.exit(leaderboard.main(sys.argv[2:]))
""")


def site_files(site: Path) -> dict[str, bytes]:
    return {str(p.relative_to(site)): p.read_bytes() for p in sorted(site.rglob("*"))
            if p.is_file() and not p.name.startswith(".")}


@pytest.fixture(scope="module")
def built(tiny_results, tiny_cards, tmp_path_factory):
    """(what a build of tiny_results puts beside its page, its count of renames)."""
    site = tmp_path_factory.mktemp("built")
    renames, real = [0], os.replace

    def counted(*args, **kwargs):
        renames[0] += 1
        return real(*args, **kwargs)

    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("TACO_BENCH_CARDS", str(tiny_cards))
        patch.setattr(os, "replace", counted)
        assert leaderboard.main(["--results", str(tiny_results), "--out",
                                 str(site / "leaderboard.md")]) == 0
    return site_files(site), renames[0]


@pytest.mark.parametrize("when", ["before-the-commit", "after-the-commit"])
def test_a_sigkill_of_the_leaderboard_leaves_its_pages_whole_and_the_next_build_complete(
        board, built, tmp_path, capsys, when):
    complete, renames = built
    writes = (renames - 2) // 2  # each staged (one rename), the journal, each moved, tidy
    kill_at = writes + 1 if when == "before-the-commit" else writes + 2 + writes // 2
    site = tmp_path / "site"
    (site / "leaderboard").mkdir(parents=True)
    (site / "leaderboard.md").write_text("an older page\n")
    (site / "leaderboard" / "mtrl-mt10.png").write_bytes(b"an older figure")
    (site / "leaderboard" / "gone.png").write_bytes(b"a figure no longer made")
    (site / "leaderboard" / leaderboard.MANIFEST).write_text(
        json.dumps({"made": ["gone.png", "mtrl-mt10.png"]}))
    before = site_files(site)
    args = ["--results", str(board), "--out", str(site / "leaderboard.md")]
    done = subprocess.run([sys.executable, "-c", KILLER, str(kill_at), *args],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == -signal.SIGKILL, done.stderr
    now = site_files(site)
    for name in {*before, *complete}:  # each file as it was or as the build makes it
        assert now.get(name) in (before.get(name), complete.get(name)), name
    if when == "before-the-commit":
        assert now == before and pending(site / "leaderboard") is None
        assert [p.name for p in site.rglob(".*")]  # staged files and a killed write's
    else:
        assert pending(site / "leaderboard") is not None and now != before
    assert leaderboard.main(args) == 0
    assert site_files(site) == complete  # gone.png, no longer made, removed
    assert sorted(site.rglob(".*")) == []  # nothing staged or temporary is left
    err = capsys.readouterr().err
    assert ("completed an interrupted leaderboard build" if when == "after-the-commit"
            else "left by a write that was killed") in err  # the journal's, half-written
    assert leaderboard.main([*args, "--check"]) == 0

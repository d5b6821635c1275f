"""Processes beside each other and stopped under each other (issue 26, items 4 to 6):
one sweep a --out, orphan clean-up that spares a live writer, submits that serialise,
a Ray sweep on a cluster of its own, a corrupt file that fails its node alone, and
Ctrl-C on a sweep's driver. Every process here is a real one, stopped by its PID."""

from __future__ import annotations

import json
import os
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import TINY_FULL, tiny_stage
from ray_logs import diagnosis

from taco_bench.store.atomic import folder_lock, remove_orphans
from taco_bench.sweep.__main__ import LOCK, build_parser
from taco_bench.sweep.__main__ import main as sweep_main

SMOKE = ["--protocols", "mtrl", "--seeds", "0", "--budget", "smoke", "--engine", "local",
         "--vector-mode", "sync"]


def sweep_cli(out: Path, methods: str, *extra: str) -> list[str]:
    return [sys.executable, "-m", "taco_bench.sweep", "--methods", methods, *SMOKE,
            "--out", str(out), *extra]


def wait_for(condition, what: str, seconds: float = 120) -> None:
    deadline = time.time() + seconds
    while not condition():
        assert time.time() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def run_dir(out: Path, method: str) -> Path:
    return out / "mtrl-mt10" / method / "smoke" / "seed-0"


def error_lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.startswith("error:")]


# -- one sweep a --out -----------------------------------------------------------------------
@pytest.mark.slow
def test_a_second_sweep_on_one_out_is_refused_and_a_killed_one_leaves_no_lock(tmp_path,
                                                                              capsys):
    out = tmp_path / "runs"
    first = subprocess.Popen(sweep_cli(out, "mtsac"), stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        lock = out / LOCK
        wait_for(lambda: lock.exists() and f"process {first.pid} " in lock.read_text(),
                 "the first sweep to hold its --out")
        assert sweep_main(["--methods", "random", *SMOKE, "--out", str(out)]) == 3
        captured = capsys.readouterr()
        (line,) = captured.err.splitlines()  # one line: the folder, who holds it, the fix
        assert str(out) in line and f"process {first.pid} " in line
        assert "choose another --out" in line and "run this command again" in line
        assert "[1/1]" not in captured.out  # nothing of the second one ran
        assert not run_dir(out, "random").exists()
    finally:
        os.killpg(first.pid, signal.SIGKILL)  # a driver killed: no stale lock after it
        first.wait()
    assert sweep_main(["--methods", "random", *SMOKE, "--out", str(out)]) == 0
    assert (run_dir(out, "random") / "result.json").exists()


# -- orphan clean-up -------------------------------------------------------------------------
WRITER = """
import sys
from pathlib import Path
from taco_bench.store.atomic import atomic_writer
with atomic_writer(Path(sys.argv[1])) as handle:
    handle.write(b"the new content")
    print("writing", flush=True)
    sys.stdin.readline()  # the write goes on until the test says
"""


def start_writer(target: Path) -> subprocess.Popen:
    writer = subprocess.Popen([sys.executable, "-c", WRITER, str(target)],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert writer.stdout.readline() == "writing\n"
    return writer


def test_orphan_clean_up_spares_a_live_writers_file_and_removes_a_killed_ones(tmp_path):
    live_target, killed_target = tmp_path / "live.json", tmp_path / "killed.json"
    live, killed = start_writer(live_target), start_writer(killed_target)
    (live_tmp,) = tmp_path.glob(".live.json.*.tmp")
    (killed_tmp,) = tmp_path.glob(".killed.json.*.tmp")
    assert f"pid{live.pid}@" in live_tmp.name  # the writer is named in its file
    killed.kill()  # SIGKILL mid-write: its temporary file is an orphan now
    killed.wait()
    assert remove_orphans(tmp_path) == [killed_tmp]
    assert live_tmp.exists() and not killed_tmp.exists()
    live.communicate("go on\n", timeout=30)  # the live write completes, untouched
    assert live.returncode == 0
    assert live_target.read_bytes() == b"the new content" and not live_tmp.exists()
    assert not killed_target.exists()


# -- two submits into one results/ -----------------------------------------------------------
@pytest.mark.slow
def test_two_submits_at_once_serialise_and_the_second_sees_the_first(card_root, tmp_path):
    """Two runs of one seed (their records differ in their clocks), full budget on a tiny
    card of one seed, submitted at once into one results/: one lands, the other is
    refused as the replacement it would be."""
    from taco_bench.evaluate import main as evaluate_main

    path = card_root / "protocols" / "mtrl-mt10.toml"
    text = path.read_text().replace("seeds = 10", "seeds = 1")
    path.write_text(text[:text.index("[full.train]")] + TINY_FULL + "\n"
                    + text[text.index("[smoke.train]"):])
    for name in ("a", "b"):
        # a record's clock is its creation second (random's wall time is 0: it does not
        # train), so the second run starts in a later second than the first ended in
        time.sleep(1 - time.time() % 1 + 0.01)
        assert evaluate_main(["--method", "random", "--protocol", "mtrl", "--budget", "full",
                              "--seeds", "0", "--vector-mode", "sync", "--out",
                              str(tmp_path / name)]) == 0
    results = tmp_path / "results"
    submits = {}
    with folder_lock(results):  # as a third submit would hold it, while both start
        for name in ("a", "b"):
            submits[name] = subprocess.Popen(
                [sys.executable, "-m", "taco_bench.submit", str(tmp_path / name), "--results",
                 str(results), "--policies", str(tmp_path / f"policies-{name}")],
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                env={**os.environ, "TACO_BENCH_CARDS": str(card_root)})
        for submit in submits.values():  # each checks its records, then waits its turn
            assert "is in use by another submit: waiting" in submit.stderr.readline()
        assert not list(results.rglob("*.json"))  # neither wrote while the lock was held
    done = {name: (submit.wait(timeout=120), submit.stdout.read(), submit.stderr.read())
            for name, submit in submits.items()}
    statuses = sorted(status for status, _, _ in done.values())
    assert statuses == [0, 1], done
    (winner,) = [name for name, (status, _, _) in done.items() if status == 0]
    (loser,) = [name for name, (status, _, _) in done.items() if status == 1]
    assert "results already hold" in done[loser][2] and "--replace" in done[loser][2]
    assert not (tmp_path / f"policies-{loser}").exists()  # refused: nothing written
    landed = json.loads((results / "mtrl-mt10" / "random" / "seed-0.json").read_text())
    made = json.loads((tmp_path / winner / "mtrl-mt10" / "random" / "full" / "seed-0"
                       / "result.json").read_text())
    assert landed == made  # the first's record, not silently replaced


@pytest.mark.slow
def test_two_evaluates_of_one_run_at_one_instant_leave_one_whole_record(tmp_path):
    """The battery's "two evaluates at one instant": one smoke pair started twice at once
    on one --out (random: seconds). The stage's lock makes them take turns: both exit 0
    and the folder holds one whole record and no temporary file."""
    out = tmp_path / "runs"
    command = [sys.executable, "-m", "taco_bench.evaluate", "--method", "random",
               "--protocol", "mtrl", "--budget", "smoke", "--seeds", "0", "--vector-mode",
               "sync", "--out", str(out)]
    runs = [subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True) for _ in range(2)]
    done = [(run.wait(timeout=300), run.stdout.read(), run.stderr.read()) for run in runs]
    assert [status for status, _, _ in done] == [0, 0], done
    folder = run_dir(out, "random")
    record = json.loads((folder / "result.json").read_text())
    assert record["method"]["name"] == "random" and record["curve"]
    assert sorted(p.name for p in folder.iterdir()) == [
        "metrics.jsonl", "policy.pt", "result.json", "run.json"]  # no temporary file


# -- Ray: a cluster of the sweep's own -------------------------------------------------------
@pytest.mark.slow
def test_a_ray_sweep_without_address_starts_its_own_cluster(tmp_path):
    """RAY_ADDRESS names a cluster (none listens there): a sweep without --address must
    not try to join it, as ray.init(address=None) would."""
    out = tmp_path / "runs"
    command = sweep_cli(out, "random")
    command[command.index("local")] = "ray"
    try:
        done = subprocess.run(command, capture_output=True, text=True, timeout=180,
                              env={**os.environ, "RAY_ADDRESS": "127.0.0.1:1"})
    except subprocess.TimeoutExpired as timeout:
        pytest.fail(f"the Ray sweep did not end in 180 s; it printed {timeout.stdout!r} "
                    f"{timeout.stderr!r}; the sweep and Ray logged:\n{diagnosis(out)}")
    assert done.returncode == 0, done.stdout + done.stderr
    assert (run_dir(out, "random") / "result.json").exists()


def test_a_ray_temp_dir_inside_the_virtualenv_is_refused_before_anything_runs(
        tmp_path, monkeypatch, capsys):
    """Ray's workers refuse a temp dir inside the active virtualenv and the tasks then
    wait forever (nox's TMPDIR once did that to the Ray tests): said, with the fix."""
    pytest.importorskip("ray")
    venv = tmp_path / "venv"
    (venv / "tmp").mkdir(parents=True)
    monkeypatch.setenv("VIRTUAL_ENV", str(venv))
    monkeypatch.setenv("TMPDIR", str(venv / "tmp"))
    monkeypatch.delenv("RAY_TMPDIR", raising=False)
    monkeypatch.setattr("tempfile.tempdir", None)  # gettempdir() reads TMPDIR again
    out = tmp_path / "runs"
    command = sweep_cli(out, "random")[3:]  # the sweep's arguments
    command[command.index("local")] = "ray"
    assert sweep_main(command) == 2
    err = capsys.readouterr().err
    assert f"is inside the virtualenv {venv}" in err and "RAY_TMPDIR" in err
    assert not out.exists()  # refused before --out was touched
    monkeypatch.setenv("RAY_TMPDIR", str(tmp_path))  # the fix it names
    from taco_bench.sweep.engines import ray_temp_dir_problem

    assert ray_temp_dir_problem() is None


def test_address_auto_is_what_joins_a_running_cluster():
    text = " ".join(build_parser().format_help().split())
    assert "'auto' to join the one this machine runs" in text
    assert "start a cluster of this sweep's own, never another process's" in text


# -- one corrupt file fails one node ---------------------------------------------------------
def test_a_corrupt_run_json_or_result_json_fails_its_node_alone(tmp_path, capsys):
    out = tmp_path / "runs"
    broken = run_dir(out, "mtsac")
    broken.mkdir(parents=True)
    (broken / "run.json").write_text('{"method": "mtsac", ')  # cut short
    unreadable = run_dir(out, "mhsac")
    unreadable.mkdir(parents=True)
    (unreadable / "run.json").write_text(json.dumps({  # a whole run request: its record
        "method": "mhsac", "protocol": "mtrl-mt10", "budget": "smoke", "seed": 0,  # is bad
        "device": "auto", "vector_mode": "sync", "overrides": [], "source": None}))
    (unreadable / "result.json").write_text("\0" * 64)
    grid = ["--methods", "mtsac,mhsac,random", *SMOKE, "--out", str(out)]

    assert sweep_main([*grid, "--dry-run"]) == 0  # the plan says which nodes fail, and why
    plan = capsys.readouterr().out
    assert f"[fails: {broken / 'run.json'} is corrupt" in plan
    assert f"[fails: {unreadable / 'result.json'}: : not valid JSON" in plan
    assert "mtrl-mt10-random-smoke-s0: run random on mtrl-mt10, seeds 0" in plan
    assert plan.count("[fails:") == 2 and "[new]" in plan

    assert sweep_main(grid) == 1
    printed = capsys.readouterr().out
    assert "| mtrl-mt10-mtsac-smoke-s0 | failed |" in printed and "run.json is corrupt" in printed
    assert "| mtrl-mt10-mhsac-smoke-s0 | failed |" in printed and "not valid JSON" in printed
    assert "| mtrl-mt10-random-smoke-s0 | ran |" in printed
    assert (run_dir(out, "random") / "result.json").exists()
    assert (broken / "run.json").read_text() == '{"method": "mtsac", '  # left as found
    assert (unreadable / "result.json").read_text() == "\0" * 64


# -- --out that cannot be one ----------------------------------------------------------------
@pytest.mark.parametrize(("where", "status", "said"), [
    ("file", 2, "is a file: choose a folder"),
    ("under-file", 2, "a file: choose a folder"),
    ("proc", 1, "choose a folder you can write to")])
def test_a_sweep_out_that_cannot_be_a_folder_is_one_line(tmp_path, capsys, where, status,
                                                         said):
    a_file = tmp_path / "a-file"
    a_file.write_text("not a folder")
    out = {"file": a_file, "under-file": a_file / "runs",
           "proc": Path("/proc") / f"taco-bench-{os.getpid()}"}[where]
    assert sweep_main(["--methods", "random", *SMOKE, "--out", str(out)]) == status
    captured = capsys.readouterr()
    (line,) = error_lines(captured.err)
    assert said in line and str(out) in line
    assert "Traceback" not in captured.err and "[1/1]" not in captured.out
    assert a_file.read_text() == "not a folder"


# -- Ctrl-C on a sweep's driver --------------------------------------------------------------
# mtrl-mt10's smoke stage, longer in exploration (no updates) so that a stop is cheap to
# reach: a checkpoint every 40 env steps (one episode of the two envs), updates after 100.
STOPPABLE = tiny_stage("smoke", total_env_steps=120, exploration_env_steps=100,
                       eval_interval=120, checkpoint_interval=40)


@pytest.mark.slow
def test_ctrl_c_stops_a_sweep_cleanly_and_its_command_continues_it(card_root, tmp_path,
                                                                   monkeypatch, capsys):
    from taco_bench.store.checkpoint import load_checkpoint

    path = card_root / "protocols" / "mtrl-mt10.toml"
    text = path.read_text()
    path.write_text(text[:text.index("[smoke.train]")] + STOPPABLE)
    out = tmp_path / "runs"
    env = {**os.environ, "TACO_BENCH_CARDS": str(card_root)}
    driver = subprocess.Popen(sweep_cli(out, "mtsac,random"), stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, env=env,
                              start_new_session=True)
    checkpoint = run_dir(out, "mtsac") / "checkpoint.pt"
    try:
        wait_for(checkpoint.exists, "the first node's first checkpoint")
        os.killpg(driver.pid, signal.SIGINT)  # the whole group, as a terminal's Ctrl-C
        printed, err = driver.communicate(timeout=120)
    finally:
        if driver.poll() is None:
            os.killpg(driver.pid, signal.SIGKILL)
    assert driver.returncode == 130, printed + err
    assert "Traceback" not in err + printed
    (line,) = [text for text in err.splitlines() if "continue with:" in text]
    assert "the sweep stopped cleanly" in line
    progress = json.loads((out / "sweep.json").read_text())
    assert progress["states"] == {"mtrl-mt10-mtsac-smoke-s0": "stopped",
                                  "mtrl-mt10-random-smoke-s0": "waiting"}
    state = load_checkpoint(checkpoint)
    assert not state["finished"] and 0 < state["vstep"] < 60  # stopped mid-stage
    assert not run_dir(out, "random").exists()  # the node after it never started

    command = shlex.split(line.split("continue with: ", 1)[1])
    assert command[:3] == ["python", "-m", "taco_bench.sweep"]
    monkeypatch.chdir(tmp_path)  # from another folder too (in this process: its cards)
    assert sweep_main(command[3:]) == 0
    assert "mtrl-mt10-mtsac-smoke-s0: resumed" in capsys.readouterr().out
    assert load_checkpoint(checkpoint)["finished"]
    assert (run_dir(out, "random") / "result.json").exists()
    log = (out / "sweep-logs" / "mtrl-mt10-mtsac-smoke-s0.log").read_text()
    assert "stopped by SIGINT at a checkpoint" in log and "(started)" in log

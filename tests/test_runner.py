"""The runner end to end at smoke size: determinism, kill-and-resume, overrides, errors."""

from __future__ import annotations

import copy
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path, PurePosixPath

import pytest
import torch
from conftest import compiles_on_cpu

from taco_bench.cards.protocols import load_protocol
from taco_bench.evaluate import main as evaluate_main
from taco_bench.logs.metrics_file import read_metrics
from taco_bench.loop.stage_loop import checkpoint_due, still_finished
from taco_bench.methods.registry import get_method
from taco_bench.runner.protocol import RunRequest, run_dir_for, run_protocol
from taco_bench.store.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from taco_bench.store.run_files import RunDirError

pytestmark = pytest.mark.slow
CLOCK_FIELDS = {"wall_time", "env_steps_per_s", "updates_per_s", "seconds"}


def comparable_metrics(run_dir: Path) -> list[dict]:
    """The metrics lines, without what depends on the clock (or the machine)."""
    lines = []
    for line in read_metrics(run_dir / "metrics.jsonl"):
        line = {k: v for k, v in line.items() if k not in CLOCK_FIELDS}
        if line["kind"] == "header":
            line = {k: v for k, v in line.items() if k not in ("git",)}
        lines.append(line)
    return lines


def agent_tensors(run_dir: Path) -> dict:
    modules = load_checkpoint(run_dir / "checkpoint.pt")["agent"]["modules"]
    return {f"{m}.{k}": v for m, state in modules.items() for k, v in state.items()}


# Pristine smoke runs of this process, by request: most tests here damage, resume or
# re-request a finished smoke run, and each gets a copy of one trained once (same seed,
# same numbers: test_same_seed_same_numbers, whose second runs are fresh).
_TRAINED: dict[tuple, tuple[Path, dict]] = {}
_TRAINED_ROOT = Path()  # this module's folder of them (set by the fixture below)


@pytest.fixture(scope="module", autouse=True)
def _trained_here(tmp_path_factory):
    global _TRAINED_ROOT
    _TRAINED_ROOT = tmp_path_factory.mktemp("trained")
    yield
    _TRAINED.clear()


def smoke(method, protocol, out, seed=0, mode="sync", overrides=(), compile=None,
          fresh=False):
    """A finished smoke run in ``out`` (its run folder and record): a copy of the one this
    module trained for the same request, or (``fresh``) trained here and now."""
    def request_in(folder: Path) -> RunRequest:
        return RunRequest(method=get_method(method), protocol=load_protocol(protocol),
                          budget="smoke", seed=seed, out=folder, device="cpu",
                          vector_mode=mode, overrides=tuple(overrides), compile=compile)
    if fresh:
        return run_dir_for(request_in(out)), run_protocol(request_in(out)).to_json()
    key = (method, protocol, seed, mode, tuple(overrides), compile)
    if key not in _TRAINED:
        folder = _TRAINED_ROOT / f"run-{len(_TRAINED)}"
        _TRAINED[key] = folder, run_protocol(request_in(folder)).to_json()
    folder, record = _TRAINED[key]
    shutil.copytree(folder, out, dirs_exist_ok=True)
    return run_dir_for(request_in(out)), copy.deepcopy(record)


# A compiled run's same numbers twice: test_a_killed_run_resumes_to_the_same_metrics
# [compiled] (an uninterrupted compiled run against a killed and resumed one, bit for bit).
@pytest.mark.parametrize(("method", "protocol", "compile"), [
    ("mtsac", "mtrl", None), ("mhsac", "mtrl", None), ("sac", "transfer-mt10", None),
    ("paco", "mtrl", None)])
def test_same_seed_same_numbers(method, protocol, compile, tmp_path):
    first, record_a = smoke(method, protocol, tmp_path / "a", compile=compile)
    second, _ = smoke(method, protocol, tmp_path / "b", compile=compile, fresh=True)
    if protocol == "transfer-mt10":
        target = record_a["targets"][0]["task"]
        first, second = first / target, second / target
    assert comparable_metrics(first) == comparable_metrics(second)
    a, b = agent_tensors(first), agent_tensors(second)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    if method == "mtsac":  # the seed reaches the run: a property of the runner, not the method
        other, _ = smoke(method, protocol, tmp_path / "c", seed=1, compile=compile)
        assert comparable_metrics(other) != comparable_metrics(first)


def test_async_and_sync_envs_give_the_same_numbers(tmp_path):
    sync_dir, _ = smoke("mtsac", "mtrl", tmp_path / "sync", mode="sync")
    async_dir, _ = smoke("mtsac", "mtrl", tmp_path / "async", mode="async", fresh=True)
    assert comparable_metrics(sync_dir) == comparable_metrics(async_dir)


# Long enough to be stopped between its second checkpoint and its end (200 vector
# steps, checkpoints every 40), with an evaluation before and after the stop.
LONGER = ["--set", "total_env_steps=400", "--set", "checkpoint_interval=80",
          "--set", "eval_interval=200"]


def evaluate_args(out, *extra):
    return ["--method", "mtsac", "--protocol", "mtrl", "--budget", "smoke", "--out", str(out),
            *LONGER, *extra]


def cli(out, *extra):
    return [sys.executable, "-m", "taco_bench.evaluate", *evaluate_args(out, *extra)]


def resume_in_process(run_dir: Path) -> None:
    """``evaluate --resume``, in this process: what is tested is the checkpoint a killed
    or stopped process left, not a process start (which costs ~8 s of imports)."""
    assert evaluate_main(["--resume", str(run_dir)]) == 0


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    """extra flags -> the run folder of the LONGER run, uninterrupted (made once, in this
    process: the killed runs' subprocesses get the same torch threads, OMP_NUM_THREADS
    from conftest, so the numbers are comparable)."""
    made: dict[tuple[str, ...], Path] = {}

    def run(*extra: str) -> Path:
        if extra not in made:
            out = tmp_path_factory.mktemp("uninterrupted")
            assert evaluate_main(evaluate_args(out, *extra)) == 0
            made[extra] = out / "mtrl-mt10" / "mtsac" / "smoke" / "seed-0"
        return made[extra]
    return run


# eager: env workers killed with the run (its process group); compiled: the compiled
# update resumed from a checkpoint, envs in process (the workers are the eager case's)
@pytest.mark.parametrize("extra", [
    pytest.param([], id="eager"),
    pytest.param(["--compile", "--vector-mode", "sync"], id="compiled", marks=compiles_on_cpu)])
def test_a_killed_run_resumes_to_the_same_metrics(tmp_path, extra, uninterrupted):
    ref_dir = uninterrupted(*extra)
    victim = subprocess.Popen(cli(tmp_path / "killed", *extra), stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, start_new_session=True)
    run_dir = tmp_path / "killed" / "mtrl-mt10" / "mtsac" / "smoke" / "seed-0"
    deadline = time.time() + 300
    while time.time() < deadline:  # kill it after its second checkpoint, mid-run
        checkpoint = run_dir / "checkpoint.pt"
        if checkpoint.exists() and load_checkpoint(checkpoint)["vstep"] >= 80:
            break
        time.sleep(0.2)
    os.killpg(victim.pid, signal.SIGKILL)
    victim.wait()
    state = load_checkpoint(run_dir / "checkpoint.pt")
    assert not state["finished"] and 0 < state["vstep"] < 200
    resume_in_process(run_dir)
    assert comparable_metrics(run_dir) == comparable_metrics(ref_dir)
    ref_result = json.loads((ref_dir / "result.json").read_text())
    new_result = json.loads((run_dir / "result.json").read_text())
    assert ref_result["curve"] == new_result["curve"]
    assert ref_result["metrics"] == new_result["metrics"]


def test_a_corrupt_checkpoint_stops_with_a_clear_error(tmp_path, capsys):
    run_dir, _ = smoke("mhsac", "mtrl", tmp_path)
    path = run_dir / "checkpoint.pt"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    assert evaluate_main(["--resume", str(run_dir)]) == 3
    assert "corrupt" in capsys.readouterr().err
    assert path.read_bytes() == bytes(data)  # left untouched, never replaced
    path.write_bytes(bytes(data[: len(data) // 3]))  # truncated
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        load_checkpoint(path)


def test_a_run_folder_is_never_overwritten(tmp_path, capsys):
    run_dir, _ = smoke("random", "mtrl", tmp_path)
    saved = (run_dir / "result.json").read_bytes()
    args = ["--method", "random", "--protocol", "mtrl", "--budget", "smoke", "--out",
            str(tmp_path), "--vector-mode", "sync"]
    assert evaluate_main(args) == 0  # the same request, finished: reported as it is
    assert "already holds this finished run" in capsys.readouterr().out
    assert evaluate_main([*args, "--set", "eval_episodes_per_task=2"]) == 3
    assert "already holds a run" in capsys.readouterr().err
    assert (run_dir / "result.json").read_bytes() == saved


def test_a_run_folder_is_not_resumed_by_another_request(tmp_path):
    """A caller that resumes a folder with its own request (the transfer's SAC-scratch
    baseline does) must not continue a run started with other settings."""
    run_dir, _ = smoke("random", "mtrl", tmp_path)
    saved = (run_dir / "result.json").read_bytes()
    other = RunRequest(method=get_method("random"), protocol=load_protocol("mtrl"),
                       budget="smoke", seed=0, out=tmp_path, device="cpu", vector_mode="sync",
                       overrides=("eval_episodes_per_task=2",))
    with pytest.raises(RunDirError, match="other settings"):
        run_protocol(other, resume=True)
    assert (run_dir / "result.json").read_bytes() == saved


def test_overrides_are_validated_applied_and_recorded(tmp_path):
    run_dir, record = smoke("mtsac", "mtrl", tmp_path,
                            overrides=("batch_size=20", "num_envs=1", "train.eval_interval=100"))
    header = read_metrics(run_dir / "metrics.jsonl", "header")[0]
    assert header["overridden"] is True and record["overridden"] is True
    assert record["overrides"] == {"method.batch_size": 20, "num_envs": 1,
                                   "train.eval_interval": 100}
    assert header["method"]["card"]["config"]["batch_size"] == 20
    assert header["stage"]["num_envs"] == 1
    evals = [line["env_steps"] for line in read_metrics(run_dir / "metrics.jsonl", "eval")]
    assert evals == [0, 100, 200, 300, 400]


def test_checkpoints_refuse_pickled_objects(tmp_path):
    path = tmp_path / "evil.pt"
    save_checkpoint(path, {"payload": PurePosixPath("an arbitrary Python object")})
    with pytest.raises(CheckpointError, match="could not be read"):
        load_checkpoint(path)


def test_a_finished_run_under_an_older_card_is_not_reported_as_current(tmp_path, capsys):
    run_dir, record = smoke("random", "mtrl", tmp_path)
    record["protocol"]["hash"] = "0" * 12  # as if the card changed since
    (run_dir / "result.json").write_text(json.dumps(record))
    args = ["--method", "random", "--protocol", "mtrl", "--budget", "smoke", "--out",
            str(tmp_path)]
    assert evaluate_main(args) == 3
    assert "older mtrl-mt10 card" in capsys.readouterr().err


def test_checkpoints_keep_their_schedule_when_episode_boundaries_shift():
    """Aligned boundaries checkpoint on the multiples of the interval only; shifted ones
    (a run continued past a mid-episode end) once per interval, at the first boundary
    past each multiple, never zero times and never twice."""
    boundary, interval = 1500, 6000
    aligned = [s for s in range(boundary, 60_001, boundary)
               if checkpoint_due(s, boundary, interval)]
    assert aligned == list(range(interval, 60_001, interval))
    shifted = [s for s in range(200_000 + boundary, 260_001, boundary)
               if checkpoint_due(s, boundary, interval)]
    multiples = range(204_000, 260_001, interval)
    assert len(shifted) == len(multiples)
    assert all(0 <= s - m < boundary for s, m in zip(shifted, multiples))


def test_a_finished_run_trains_on_only_when_asked_for_more_steps_and_allowed_to():
    saved = {"finished": True, "vstep": 200}
    for asked_vector_steps, finished in ((400, False), (200, True), (100, True)):
        assert still_finished(saved, asked_vector_steps, continue_finished=True) is finished
        # protocol runs: a transfer stage stopped at its threshold stays finished
        assert still_finished(saved, asked_vector_steps, continue_finished=False) is True
    assert still_finished({"finished": False, "vstep": 200}, 400, True) is False


def test_resume_continues_the_folder_it_is_given_wherever_it_is(tmp_path, monkeypatch):
    run_dir, _ = smoke("random", "mtrl", tmp_path / "a")
    original = (run_dir / "result.json").read_bytes()
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    copy = tmp_path / "b" / run_dir.relative_to(tmp_path / "a")
    (copy / "result.json").unlink()
    monkeypatch.chdir(tmp_path / "b")  # and from another current directory
    assert evaluate_main(["--resume", str(copy.relative_to(tmp_path / "b"))]) == 0
    assert (copy / "result.json").exists()
    assert (run_dir / "result.json").read_bytes() == original  # the original untouched


def test_a_run_folder_out_of_its_layout_is_refused(tmp_path, capsys):
    run_dir, _ = smoke("random", "mtrl", tmp_path / "a")
    shutil.copytree(run_dir, tmp_path / "loose")
    assert evaluate_main(["--resume", str(tmp_path / "loose")]) == 3
    assert "move it back" in capsys.readouterr().err


def test_resume_without_a_checkpoint_is_an_error_unless_restart(tmp_path, capsys):
    run_dir, record = smoke("mtsac", "mtrl", tmp_path)
    (run_dir / "checkpoint.pt").unlink()
    (run_dir / "result.json").unlink()
    before = (run_dir / "metrics.jsonl").read_bytes()
    assert evaluate_main(["--resume", str(run_dir)]) == 3
    err = capsys.readouterr().err
    assert "holds no checkpoint.pt" in err and f"--resume {run_dir} --restart" in err
    assert (run_dir / "metrics.jsonl").read_bytes() == before  # nothing lost or redone
    assert evaluate_main(["--resume", str(run_dir), "--restart"]) == 0
    again = json.loads((run_dir / "result.json").read_text())
    assert again["metrics"] == record["metrics"]  # the same run, from its start
    assert (run_dir / "metrics.jsonl.abandoned").read_bytes() == before


def _cut_mid_line(path):
    path.write_bytes(path.read_bytes()[:-7])


def _cut_whole_lines(path):
    path.write_bytes(b"".join(path.read_bytes().splitlines(keepends=True)[:2]))


@pytest.mark.parametrize("damage", [_cut_mid_line, _cut_whole_lines, lambda p: p.unlink()],
                         ids=["cut-mid-line", "cut-short-of-the-checkpoint", "deleted"])
def test_a_resume_never_writes_past_what_its_metrics_file_holds(tmp_path, capsys, damage):
    """A metrics.jsonl cut or deleted after its checkpoint: the resume refuses in one line
    naming the file and --restart (it padded the file with NUL bytes, and its record
    hashed that), leaves the file as it is, and --restart then runs the stage again."""
    run_dir, record = smoke("mtsac", "mtrl", tmp_path)
    (run_dir / "result.json").unlink()
    metrics = run_dir / "metrics.jsonl"
    damage(metrics)
    before = metrics.read_bytes() if metrics.exists() else None
    assert evaluate_main(["--resume", str(run_dir)]) == 3
    err = capsys.readouterr().err
    assert f"{metrics}: " in err and "adding --restart to the --resume command" in err
    assert len(err.strip().splitlines()) == 1
    after = metrics.read_bytes() if metrics.exists() else None
    assert after == before or (before is None and after == b"")  # as it was, not padded
    assert not (run_dir / "result.json").exists()
    assert evaluate_main(["--resume", str(run_dir), "--restart"]) == 0
    assert b"\x00" not in metrics.read_bytes()
    again = json.loads((run_dir / "result.json").read_text())
    assert again["metrics"] == record["metrics"]  # the same run, from its start
    assert (run_dir / "checkpoint.pt.abandoned").exists()


BASE = ["--method", "mtsac", "--protocol", "mtrl", "--budget", "smoke", "--vector-mode", "sync"]


def test_bad_values_are_refused_before_anything_is_written(tmp_path, capsys):
    out = tmp_path / "runs"
    assert evaluate_main([*BASE, "--out", str(out), "--set", "batch_size=0"]) == 2
    assert "batch_size: must be positive" in capsys.readouterr().err
    assert evaluate_main([*BASE, "--out", str(out), "--set", "num_envs=0"]) == 2
    with pytest.raises(SystemExit) as exit_info:
        evaluate_main([*BASE, "--out", str(out), "--seeds", str(2**32)])
    assert exit_info.value.code == 2
    assert "out of range" in capsys.readouterr().err
    assert not out.exists()  # nothing left behind...
    assert evaluate_main([*BASE, "--out", str(out), "--set", "total_env_steps=200"]) == 0


def test_an_out_that_is_a_file_is_a_clear_error(tmp_path, capsys):
    (tmp_path / "taken").write_text("not a folder")
    assert evaluate_main([*BASE, "--out", str(tmp_path / "taken")]) == 3
    assert "is a file" in capsys.readouterr().err
    assert (tmp_path / "taken").read_text() == "not a folder"


@pytest.mark.parametrize(("value", "message"), [
    ("batch_sise = 40", "did you mean 'batch_size'"),
    ('batch_size = "big"', "expected an integer"),
])
def test_a_cards_method_overrides_are_checked_naming_the_file(card_root, tmp_path, capsys,
                                                            value, message):
    path = card_root / "protocols" / "mtrl-mt10.toml"
    text = path.read_text().replace("batch_size = 40", value)
    path.write_text(text)
    assert evaluate_main([*BASE, "--out", str(tmp_path / "runs")]) == 2
    err = capsys.readouterr().err
    assert message in err and "mtrl-mt10.toml [smoke.train]" in err
    assert not (tmp_path / "runs").exists()


def test_a_source_of_another_method_is_refused_before_the_transfer_starts(tmp_path, capsys):
    source, _ = smoke("mtsac", "mtrl", tmp_path / "sources")
    out = tmp_path / "runs"
    assert evaluate_main(["--method", "taco", "--protocol", "transfer-mt10", "--budget",
                          "smoke", "--source", str(source), "--out", str(out)]) == 3
    err = capsys.readouterr().err
    assert "was trained with 'mtsac'" in err and "method taco" in err
    assert not out.exists()


# One signal a test (Ctrl-C, a scheduler's SIGTERM), so that the two run side by side.
@pytest.mark.parametrize(("signum", "status"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)],
                         ids=["SIGINT", "SIGTERM"])
def test_a_signal_stops_a_run_cleanly_and_it_resumes_to_the_same_numbers(tmp_path, signum,
                                                                          status,
                                                                          uninterrupted):
    ref_dir = uninterrupted()
    out = tmp_path / signal.Signals(signum).name
    victim = subprocess.Popen(cli(out), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, start_new_session=True)
    run_dir = out / "mtrl-mt10" / "mtsac" / "smoke" / "seed-0"
    deadline = time.time() + 300
    while time.time() < deadline and not (run_dir / "checkpoint.pt").exists():
        time.sleep(0.1)
    os.killpg(victim.pid, signum)  # the whole group, as a terminal's Ctrl-C does
    _, err = victim.communicate(timeout=300)
    assert victim.returncode == status, err
    assert "Traceback" not in err  # neither the parent nor a worker
    resume_line = [line for line in err.splitlines() if "continue with:" in line]
    assert len(resume_line) == 1 and str(run_dir.resolve()) in resume_line[0]
    assert not load_checkpoint(run_dir / "checkpoint.pt")["finished"]
    resume_in_process(run_dir)
    assert comparable_metrics(run_dir) == comparable_metrics(ref_dir)


def test_a_refused_checkpoint_never_advises_unsafe_loading(tmp_path):
    path = tmp_path / "evil.pt"
    save_checkpoint(path, {"payload": PurePosixPath("an arbitrary Python object")})
    with pytest.raises(CheckpointError) as refused:
        load_checkpoint(path)
    message = str(refused.value)
    assert "refused without running it" in message and "weights_only=False" not in message


def test_orphans_of_killed_writes_are_cleaned_at_the_next_start(tmp_path):
    run_dir, _ = smoke("mtsac", "mtrl", tmp_path, overrides=("total_env_steps=200",))
    orphan = run_dir / ".checkpoint.pt.abc123.tmp"
    orphan.write_bytes(b"half a checkpoint")
    assert evaluate_main(["--resume", str(run_dir)]) == 0
    assert not orphan.exists()


def test_a_disk_that_fills_up_is_one_line_and_loses_nothing(tmp_path):
    """A real write failure: the file-size limit (RLIMIT_FSIZE) makes the first
    checkpoint's write fail as a full disk would."""
    script = ("import resource, signal, sys; signal.signal(signal.SIGXFSZ, signal.SIG_IGN); "
              "resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, 200_000)); "
              "from taco_bench.evaluate import main; sys.exit(main(sys.argv[1:]))")
    done = subprocess.run([sys.executable, "-c", script, *BASE[:-2], "--vector-mode", "sync",
                           "--out", str(tmp_path)], capture_output=True, text=True, timeout=600)
    assert done.returncode == 1, done.stderr
    assert "Traceback" not in done.stderr
    (line,) = [text for text in done.stderr.splitlines() if text.startswith("error:")]
    assert "File too large" in line and "checkpoint.pt" in line
    run_dir = tmp_path / "mtrl-mt10" / "mtsac" / "smoke" / "seed-0"
    assert not list(run_dir.glob(".*.tmp"))  # the failed write left nothing behind


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write anywhere")
def test_an_out_that_is_not_writable_is_a_clear_error(tmp_path, capsys):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        assert evaluate_main([*BASE, "--out", str(locked / "runs")]) == 3
        assert "is not writable" in capsys.readouterr().err
    finally:
        locked.chmod(0o700)

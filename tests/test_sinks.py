"""TensorBoard and W&B logs hold exactly the metrics lines, across a kill and a resume;
the CSV export holds them too; a missing extra is named."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from taco_bench.export import main as export_main
from taco_bench.logs.metrics_file import MetricsFileError, MetricsLog, cover_problem, read_metrics
from taco_bench.logs.scalars import line_scalars, line_step
from taco_bench.logs.sinks import SinkError, TensorBoardSink, check_sinks
from taco_bench.logs.wandb_log import history_rows, run_logs
from taco_bench.store.checkpoint import load_checkpoint

# A smoke MTRL run long enough to be killed between two checkpoints with lines written
# after the first: checkpoints at 320, 640, 960 env steps, evaluations at 400 and 800.
LONGER = ["--set", "total_env_steps=1200", "--set", "checkpoint_interval=320",
          "--set", "eval_interval=400"]


def expected_series(lines: list[dict]) -> dict[str, list[tuple[int, float]]]:
    series: dict[str, list[tuple[int, float]]] = {}
    step = 0
    for line in lines:
        step = line_step(line, step)
        for tag, value in line_scalars(line).items():
            series.setdefault(tag, []).append((step, value))
    return series


def tensorboard_series(log_dir: Path) -> dict[str, list[tuple[int, float]]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    # TensorBoard's own reader, which honours purge_step as TensorBoard shows it
    events = EventAccumulator(str(log_dir), size_guidance={"scalars": 0})
    events.Reload()
    return {tag: [(e.step, e.value) for e in events.Scalars(tag)]
            for tag in events.Tags()["scalars"]}


def assert_same_series(got, want):
    assert got.keys() == want.keys()
    for tag in want:
        assert [s for s, _ in got[tag]] == [s for s, _ in want[tag]], tag  # no step twice
        assert [v for _, v in got[tag]] == pytest.approx([v for _, v in want[tag]],
                                                         rel=1e-6, abs=1e-6), tag


@pytest.mark.slow
def test_sinks_hold_exactly_the_metrics_lines_across_a_kill(tmp_path):
    env = {**os.environ, "WANDB_MODE": "offline", "WANDB_SILENT": "true"}
    command = [sys.executable, "-m", "taco_bench.evaluate", "--method", "mtsac", "--protocol",
               "mtrl", "--budget", "smoke", "--out", str(tmp_path), "--vector-mode", "sync",
               "--log", "tensorboard,wandb", *LONGER]
    victim = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              start_new_session=True, env=env)
    run_dir = tmp_path / "mtrl-mt10" / "mtsac" / "smoke" / "seed-0"
    metrics, checkpoint = run_dir / "metrics.jsonl", run_dir / "checkpoint.pt"
    deadline = time.time() + 300
    while time.time() < deadline and victim.poll() is None:
        # kill it (W&B's process too) once lines past its first checkpoint are written
        if checkpoint.exists() and metrics.stat().st_size > load_checkpoint(
                checkpoint)["metrics_size"]:
            break
        time.sleep(0.05)
    assert victim.poll() is None, "the run ended before it could be killed half-way"
    os.killpg(victim.pid, signal.SIGKILL)
    victim.wait()
    assert not load_checkpoint(checkpoint)["finished"]
    resumed = subprocess.run([sys.executable, "-m", "taco_bench.evaluate", "--resume",
                              str(run_dir)], capture_output=True, text=True, timeout=600,
                             env=env)
    assert resumed.returncode == 0, resumed.stderr
    lines = read_metrics(metrics)
    want = expected_series(lines)
    assert want["eval/success/reach"][-1][0] == 1200

    # TensorBoard: two event files (before and after the kill), every scalar once
    log_dir = run_dir / "tensorboard"
    assert len(list(log_dir.glob("events.out.tfevents.*"))) == 2
    assert_same_series(tensorboard_series(log_dir), want)

    # W&B: the same run id resumed offline; row n of its history is line n of the file
    (run_id,) = {p.stem.removeprefix("run-") for p in (run_dir / "wandb").glob("*/*.wandb")}
    logs = run_logs(run_dir / "wandb", run_id)
    assert len(logs) == 2
    rows = [row for log in logs for row in history_rows(log)]
    assert [row["_step"] for row in rows] == [
        n for n, line in enumerate(lines) if line_scalars(line)]
    for row in rows:
        line = lines[row["_step"]]
        assert row["env_steps"] == line_step(line, 0) or "env_steps" not in line
        logged = {k: v for k, v in row.items() if k not in ("_step", "env_steps")}
        logged = {k: v for k, v in logged.items() if not k.startswith("_")}
        assert logged == pytest.approx(line_scalars(line))

    # the CSV export: one row per number of the file
    table = tmp_path / "metrics.csv"
    assert export_main([str(run_dir), "--csv", str(table)]) == 0
    with open(table, newline="") as handle:
        exported = list(csv.DictReader(handle))
    assert len(exported) == sum(len(v) for v in want.values())
    reach = [r for r in exported if r["task"] == "reach" and r["metric"] == "eval/success"]
    assert [(int(r["env_steps"]), float(r["value"])) for r in reach] == want[
        "eval/success/reach"]
    assert {r["method"] for r in exported} == {"mtsac"} and {r["seed"] for r in exported} == {
        "0"}


@pytest.mark.parametrize("bad", ["[1, 2]", "{not json"])
def test_a_malformed_metrics_line_is_named_and_no_sink_starts_from_it(tmp_path, bad):
    """A line edited into JSON that is not an object, or into no JSON: a resume's check
    of the checkpoint's lines names it (train.py's refusal adds the file and --restart),
    every reader names the file and line, and the refused resume's close starts no sink
    from the file (TensorBoard's sink died on it in a traceback)."""
    path = tmp_path / "metrics.jsonl"
    path.write_text(f'{{"kind": "header"}}\n{bad}\n{{"kind": "eval", "env_steps": 0}}\n')
    assert cover_problem(path, path.stat().st_size).startswith("line 2 is ")
    with pytest.raises(MetricsFileError, match=rf"{path}:2: .*--restart"):
        read_metrics(path)
    log = MetricsLog(path, [TensorBoardSink(tmp_path)])
    log.close()  # what a resume refused at its check does
    assert not (tmp_path / "tensorboard").exists()


def test_a_missing_extra_names_its_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "wandb", None)  # import wandb now raises ImportError
    with pytest.raises(SinkError, match=r"pip install 'taco-bench\[wandb\]'"):
        check_sinks(("wandb",))
    with pytest.raises(SinkError, match="the sinks are: tensorboard, wandb"):
        check_sinks(("mlflow",))


def test_scalars_are_named_by_kind_and_path():
    line = {"kind": "eval", "env_steps": 400, "success": {"reach": 1.0, "push": None},
            "mean_success": 0.5, "note": "text", "flag": True, "sizes": [2, 3]}
    assert line_scalars(line) == {"eval/success/reach": 1.0, "eval/mean_success": 0.5,
                                  "eval/flag": 1.0, "eval/sizes/0": 2.0, "eval/sizes/1": 3.0}
    assert line_scalars({"kind": "header", "seed": 0}) == {}
    assert line_step({"kind": "task_groups"}, 800) == 800

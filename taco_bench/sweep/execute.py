"""Running one node of a plan, wherever an engine puts it: in this process, a Ray
worker or a Slurm job. Idempotent: a finished node is reported, a started one resumed
from its checkpoints (a retry after a lost worker continues where it stopped)."""

from __future__ import annotations

import contextlib
import os
import threading
import time
import traceback
from pathlib import Path
from typing import Any

from taco_bench.envs.cores import CPUS_GRANTED
from taco_bench.store.reading import InputFileError, load_json
from taco_bench.store.run_files import CHECKPOINT, RESULT_FILE

LOG_DIR = "sweep-logs"  # under the sweep's --out: one log per node


def _requests(node: dict[str, Any], spec: dict[str, Any]):
    from taco_bench.cards.protocols import load_protocol
    from taco_bench.methods.registry import get_method
    from taco_bench.runner.request import RunRequest

    seeds = tuple(node["seeds"])
    protocol = load_protocol(node["protocol"])
    return [RunRequest(method=get_method(node["method"]), protocol=protocol,
                       budget=spec["budget"], seed=seed, out=Path(spec["out"]),
                       device=spec["device"], vector_mode=spec["vector_mode"],
                       compile=spec["compile"], stack=seeds if len(seeds) > 1 else (),
                       log=tuple(spec.get("log", ())))
            for seed in seeds]


def node_state(node: dict[str, Any], spec: dict[str, Any]) -> str:
    """'finished', 'started' (a folder with a checkpoint or a run.json) or 'new'; raises
    (RunDirError, ResultError, CheckpointError) where a folder's run.json, result.json
    or checkpoint cannot be read."""
    from taco_bench.runner.request import finished_record, run_dir_for
    from taco_bench.store.run_files import REQUEST_FILE

    requests = _requests(node, spec)
    if node["kind"] == "run":
        started = [r for r in requests if (run_dir_for(r) / REQUEST_FILE).exists()]
        for request in started:  # a run.json that does not parse fails here, not later
            _check_request_file(run_dir_for(request) / REQUEST_FILE)
        if all(finished_record(r) is not None for r in requests):
            return "finished"
        return "started" if started else "new"
    from taco_bench.store.checkpoint import load_checkpoint

    folders = _source_folders(node, spec)
    states = [load_checkpoint(f / CHECKPOINT).get("finished", False)
              if (f / CHECKPOINT).exists() else None for f in folders]
    if all(states):
        return "finished"
    return "started" if any(s is not None for s in states) else "new"


def _check_request_file(path: Path) -> None:
    """RunDirError unless ``path`` (a run folder's run.json) holds a JSON object."""
    from taco_bench.store.run_files import RunDirError

    try:
        saved = load_json(path, "run request")
    except InputFileError as err:  # not JSON, not UTF-8, a FIFO, nested too deep, ...
        reason = err.reason
    else:
        if isinstance(saved, dict):
            return
        reason = f"a JSON {type(saved).__name__}, not an object"
    raise RunDirError(f"{path} is corrupt: {reason}; it was left untouched (move its run "
                      "folder away to run that run afresh)")


def _source_folders(node: dict[str, Any], spec: dict[str, Any]) -> list[Path]:
    from taco_bench.store.run_files import folder_name

    root = (Path(spec["out"]) / "sources" / folder_name(node["method"]) / node["source_set"]
            / spec["budget"])
    return [root / f"seed-{seed}-{node['source_key']}" for seed in node["seeds"]]


def _finished_records(node: dict[str, Any], spec: dict[str, Any]) -> list[str]:
    from taco_bench.runner.request import run_dir_for

    if node["kind"] == "run":
        return [str(run_dir_for(r) / RESULT_FILE) for r in _requests(node, spec)]
    return [str(folder) for folder in _source_folders(node, spec)]


FINISHED = ("ran", "resumed", "finished")  # the states of a node that got to its end


def execute(node: dict[str, Any], spec: dict[str, Any], *needed: dict[str, Any],
            own_signals: bool = True) -> dict[str, Any]:
    """Run ``node`` (a plan node as a dict) of ``spec``; ``needed`` are the outcomes of
    the nodes it needs (an engine passes them, so that it waits for them). Output goes
    to ``<out>/sweep-logs/<name>.log``; returns the node's outcome, never raises but
    on a second signal (KeyboardInterrupt). SIGINT and SIGTERM stop its runs at their
    next checkpoint (state ``stopped``): ``own_signals`` installs that here (a Ray
    worker's or a Slurm job's main thread); the local engine's driver holds them."""
    from taco_bench.loop import stopping

    held = stopping.stop_on_signals() if (
        own_signals and threading.current_thread() is threading.main_thread()) \
        else contextlib.nullcontext()
    with held:
        return _execute(node, spec, needed)


def _execute(node: dict[str, Any], spec: dict[str, Any], needed: tuple[dict[str, Any], ...]
             ) -> dict[str, Any]:
    from taco_bench.loop.stopping import Stopped

    start = time.perf_counter()
    outcome: dict[str, Any] = {"name": node["name"], "pid": os.getpid(), "records": []}
    failed = [n["name"] for n in needed if n["state"] not in FINISHED]
    if failed:
        return {**outcome, "state": "skipped", "wall_s": 0.0,
                "error": f"needs {', '.join(failed)}, which did not finish"}
    log = Path(spec["out"]) / LOG_DIR / f"{node['name']}.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    os.environ[CPUS_GRANTED] = str(node["cpus"])  # the env workers size to the grant
    (log.parent / f"{node['name']}.pid").write_text(str(os.getpid()))
    try:
        before = node_state(node, spec)
        with open(log, "a", encoding="utf-8") as handle, \
                contextlib.redirect_stdout(handle), contextlib.redirect_stderr(handle):
            print(f"== {node['name']} ({before}) in process {os.getpid()}", flush=True)
            if before == "finished":  # reported, never run again nor its record rewritten
                outcome["records"] = _finished_records(node, spec)
            elif node["kind"] == "run":
                from taco_bench.runner.protocol import run_protocols
                from taco_bench.runner.request import run_dir_for
                from taco_bench.store.run_files import REQUEST_FILE

                requests = _requests(node, spec)
                resumes = [(run_dir_for(r) / REQUEST_FILE).exists() for r in requests]
                # restart: a retried run has no one to ask whether to redo a stage that
                # was stopped before its first checkpoint
                run_protocols(requests, resumes, restart=True)
                outcome["records"] = [str(run_dir_for(r) / RESULT_FILE) for r in requests]
            else:
                from taco_bench.runner.protocol import train_sources

                outcome["records"] = train_sources(_requests(node, spec), restart=True)
        state = "finished" if before == "finished" else ("resumed" if before == "started"
                                                          else "ran")
        outcome.update(state=state)
    except Stopped as stop:  # at a checkpoint: the next sweep resumes it
        with open(log, "a", encoding="utf-8") as handle:
            handle.write(f"{stop} at a checkpoint\n")
        outcome.update(state="stopped", error=f"{stop} at a checkpoint")
    except Exception as err:  # a run that fails for a reason of its own fails alone
        with open(log, "a", encoding="utf-8") as handle:
            handle.write(traceback.format_exc())
        outcome.update(state="failed", error=f"{type(err).__name__}: {err} (log: {log})")
    outcome["wall_s"] = time.perf_counter() - start
    return outcome

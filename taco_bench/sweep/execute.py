"""Running one node of a plan, wherever an engine puts it: in this process, a Ray
worker or a Slurm job. Idempotent: a finished node is reported, a started one resumed
from its checkpoints (a retry after a lost worker continues where it stopped)."""

from __future__ import annotations

import contextlib
import os
import threading
import time
import traceback
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from taco_bench.envs.cores import CPUS_GRANTED
from taco_bench.store.reading import InputFileError, load_json
from taco_bench.store.run_files import CHECKPOINT, RESULT_FILE
from taco_bench.sweep.plan import Node, SweepSpec

LOG_DIR = "sweep-logs"  # under the sweep's --out: one log per node


@dataclass(frozen=True)
class NodeOutcome:
    """How a node ended, as every engine reports it (and the sweep's progress file)."""

    name: str
    state: str  # ran, resumed, finished, stopped, failed or skipped
    wall_s: float = 0.0
    records: tuple[str, ...] = ()  # its result records (a source node: its run folders)
    error: str | None = None  # why it stopped, failed or was skipped
    pid: int | None = None  # the process it ran in (None: it never started)

    def to_json(self) -> dict[str, object]:
        """Its JSON object, without the fields it does not have."""
        return {key: list(value) if key == "records" else value
                for key, value in asdict(self).items() if value is not None}


def _requests(node: Node, spec: SweepSpec):
    from taco_bench.cards.protocols import load_protocol
    from taco_bench.methods.registry import get_method
    from taco_bench.runner.request import RunRequest

    seeds = node.seeds
    protocol = load_protocol(node.protocol)
    return [RunRequest(method=get_method(node.method), protocol=protocol,
                       budget=spec.budget, seed=seed, out=Path(spec.out),
                       device=spec.device, vector_mode=spec.vector_mode,
                       compile=spec.compile, stack=seeds if len(seeds) > 1 else (),
                       log=spec.log)
            for seed in seeds]


def node_state(node: Node, spec: SweepSpec) -> str:
    """'finished', 'started' (a folder with a checkpoint or a run.json) or 'new'; raises
    (RunDirError, ResultError, CheckpointError) where a folder's run.json, result.json
    or checkpoint cannot be read."""
    from taco_bench.runner.request import finished_record, run_dir_for
    from taco_bench.store.run_files import REQUEST_FILE

    requests = _requests(node, spec)
    if node.kind == "run":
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


def _source_folders(node: Node, spec: SweepSpec) -> list[Path]:
    from taco_bench.store.run_files import folder_name

    root = (Path(spec.out) / "sources" / folder_name(node.method) / node.source_set
            / spec.budget)
    return [root / f"seed-{seed}-{node.source_key}" for seed in node.seeds]


def _finished_records(node: Node, spec: SweepSpec) -> tuple[str, ...]:
    from taco_bench.runner.request import run_dir_for

    if node.kind == "run":
        return tuple(str(run_dir_for(r) / RESULT_FILE) for r in _requests(node, spec))
    return tuple(str(folder) for folder in _source_folders(node, spec))


FINISHED = ("ran", "resumed", "finished")  # the states of a node that got to its end


def execute(node: Node, spec: SweepSpec, *needed: NodeOutcome,
            own_signals: bool = True) -> NodeOutcome:
    """Run ``node`` (a plan node) of ``spec``; ``needed`` are the outcomes of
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


def _execute(node: Node, spec: SweepSpec, needed: tuple[NodeOutcome, ...]) -> NodeOutcome:
    from taco_bench.loop.stopping import Stopped

    start = time.perf_counter()
    failed = [n.name for n in needed if n.state not in FINISHED]
    if failed:
        return NodeOutcome(node.name, "skipped", pid=os.getpid(),
                           error=f"needs {', '.join(failed)}, which did not finish")
    outcome = NodeOutcome(node.name, "failed", pid=os.getpid())
    log = Path(spec.out) / LOG_DIR / f"{node.name}.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    os.environ[CPUS_GRANTED] = str(node.cpus)  # the env workers size to the grant
    (log.parent / f"{node.name}.pid").write_text(str(os.getpid()))
    try:
        before = node_state(node, spec)
        with open(log, "a", encoding="utf-8") as handle, \
                contextlib.redirect_stdout(handle), contextlib.redirect_stderr(handle):
            print(f"== {node.name} ({before}) in process {os.getpid()}", flush=True)
            if before == "finished":  # reported, never run again nor its record rewritten
                records = _finished_records(node, spec)
            elif node.kind == "run":
                from taco_bench.runner.protocol import run_protocols
                from taco_bench.runner.request import run_dir_for
                from taco_bench.store.run_files import REQUEST_FILE

                requests = _requests(node, spec)
                resumes = [(run_dir_for(r) / REQUEST_FILE).exists() for r in requests]
                # restart: a retried run has no one to ask whether to redo a stage that
                # was stopped before its first checkpoint
                run_protocols(requests, resumes, restart=True)
                records = tuple(str(run_dir_for(r) / RESULT_FILE) for r in requests)
            else:
                from taco_bench.runner.protocol import run_sources

                records = tuple(run_sources(_requests(node, spec), restart=True))
        state = "finished" if before == "finished" else ("resumed" if before == "started"
                                                          else "ran")
        outcome = replace(outcome, state=state, records=records)
    except Stopped as stop:  # at a checkpoint: the next sweep resumes it
        with open(log, "a", encoding="utf-8") as handle:
            handle.write(f"{stop} at a checkpoint\n")
        outcome = replace(outcome, state="stopped", error=f"{stop} at a checkpoint")
    except Exception as err:  # a run that fails for a reason of its own fails alone
        with open(log, "a", encoding="utf-8") as handle:
            handle.write(traceback.format_exc())
        outcome = replace(outcome, error=f"{type(err).__name__}: {err} (log: {log})")
    return replace(outcome, wall_s=time.perf_counter() - start)

"""``python -m taco_bench.sweep``: a grid of methods x protocols x seeds on one engine.

    python -m taco_bench.sweep --methods taco,paco,mtsac --protocols mtrl,transfer \\
        --seeds 0-9 --out runs/ --engine ray [--address HEAD:6379] [--stack] [--device cuda]

The plan (every run, what it needs first, the resources it asks for) is printed
before anything runs, and ``--dry-run`` stops there. Finished runs are reported, not
rerun; stopped ones resume; a run that fails fails alone. ``<out>/sweep.json`` says
how far the sweep is; each node logs to ``<out>/sweep-logs/<node>.log``; the run
folders are those ``evaluate`` writes, so ``submit`` and ``plot`` take ``<out>`` as it is.

One sweep at a time in an ``--out``: a sweep holds ``<out>/.sweep.lock`` (an advisory
lock that ends with its process, however it ends), and a second one is refused in one
line naming the process that holds it. A folder of ``--out`` that cannot be read (a
corrupt ``run.json`` or ``result.json``) fails its node, said why in the plan; the others
run. Ctrl-C (SIGINT) or SIGTERM stops the sweep cleanly: the nodes in flight stop at
their next checkpoint, ``sweep.json`` is written, and the same command continues it.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import shlex
import socket
import sys
import time
from pathlib import Path

from taco_bench.cards.files import UnknownNameError
from taco_bench.cards.protocols import BUDGETS, FULL_BUDGET, load_protocol
from taco_bench.cards.schema import CardError
from taco_bench.cli import (
    EXIT_INTERRUPTED,
    EXIT_OS,
    EXIT_RUN,
    EXIT_USAGE,
    OneLineParser,
    one_line,
    parse_seeds,
    parse_sinks,
)
from taco_bench.logs.sinks import SinkError
from taco_bench.loop import stopping
from taco_bench.records.types import ResultError
from taco_bench.runner.request import COMPILE_MODES
from taco_bench.store.atomic import atomic_write_text
from taco_bench.store.checkpoint import CheckpointError
from taco_bench.store.run_files import RunDirError
from taco_bench.sweep.engines import (
    ENGINES,
    EngineMissing,
    EngineUnusable,
    engine_module,
    ray_temp_dir_problem,
)
from taco_bench.sweep.execute import FINISHED, NodeOutcome, node_state
from taco_bench.sweep.plan import Node, SweepSpec, build_plan, describe, env_steps, misfits

PROGRESS = "sweep.json"
LOCK = ".sweep.lock"  # held (flock) by the sweep running in this --out


class OutInUse(RuntimeError):
    """Another sweep is running in this --out."""


def check_out(out: Path) -> None:
    """--out is a folder, or a path where one can be made (not under a file)."""
    for path in (out, *out.parents):
        if path.exists():
            if not path.is_dir():
                where = "is a file" if path == out else f"is under {path}, a file"
                raise ValueError(f"--out {out} {where}: choose a folder for the run folders")
            return


@contextlib.contextmanager
def hold_out(out: Path):
    """Hold ``out`` for this sweep (made if need be): OutInUse while another process
    holds it. The lock ends with the process, so a killed sweep leaves none behind."""
    out.mkdir(parents=True, exist_ok=True)
    with open(os.open(out / LOCK, os.O_RDWR | os.O_CREAT, 0o644), "r+") as handle:
        try:
            import fcntl
        except ImportError:  # no advisory locks (Windows): unguarded
            yield
            return
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = handle.read().strip() or "another process"
            raise OutInUse(f"{out} is in use by another sweep ({holder}): wait for it to end "
                           "or stop it (Ctrl-C, or kill -INT its PID), then run this command "
                           "again; or choose another --out") from None
        handle.truncate(0)
        handle.write(f"process {os.getpid()} on {socket.gethostname()}, since "
                     f"{time.strftime('%Y-%m-%d %H:%M:%S')}\n")
        handle.flush()
        yield


def continue_command(argv: list[str], out: str) -> str:
    """The command line that continues this sweep, from any folder (--out absolute)."""
    words, given, index = [], False, 0
    while index < len(argv):
        word = argv[index]
        if word == "--out" and index + 1 < len(argv):
            words += ["--out", out]
            given, index = True, index + 2
            continue
        if word.startswith("--out="):
            word, given = f"--out={out}", True
        words.append(word)
        index += 1
    return shlex.join(["python", "-m", "taco_bench.sweep", *words,
                       *([] if given else ["--out", out])])


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="python -m taco_bench.sweep", description=__doc__,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--methods", required=True, help="comma-separated method names")
    parser.add_argument("--protocols", required=True, help="comma-separated protocols")
    parser.add_argument("--seeds", type=parse_seeds, default=None,
                        help="e.g. 0-9 (default: as evaluate takes them, each protocol's "
                        "seed count at --budget full, seed 0 at smoke)")
    parser.add_argument("--budget", default=FULL_BUDGET, choices=BUDGETS)
    parser.add_argument("--out", default="runs", help="the run folders (shared storage)")
    parser.add_argument("--engine", default="local", choices=list(ENGINES))
    parser.add_argument("--address", default=None,
                        help="ray: a running cluster's address, or 'auto' to join the one "
                        "this machine runs (RAY_ADDRESS, else the latest started) (default: "
                        "start a cluster of this sweep's own, never another process's)")
    parser.add_argument("--stack", action="store_true", help="each grid cell's seeds as one stack")
    parser.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    parser.add_argument("--vector-mode", default="async", choices=["async", "sync"])
    parser.add_argument("--compile", nargs="?", const="auto", default=None,
                        choices=COMPILE_MODES, metavar="MODE")
    parser.add_argument("--log", action="append", default=[], metavar="SINK[,SINK]",
                        help="tensorboard and/or wandb beside every run's metrics (as evaluate)")
    parser.add_argument("--cpus-per-run", type=float, default=None,
                        help="CPUs a run asks for (default: its envs + 1 for the learner)")
    parser.add_argument("--gpus-per-run", type=float, default=None,
                        help="GPUs a run asks for (default on CUDA: 1 a stack, 0.25 a seed)")
    parser.add_argument("--slurm-partition", default=None)
    parser.add_argument("--slurm-time-min", type=int, default=24 * 60)
    parser.add_argument("--slurm-cluster", default=None,
                        help="submitit's cluster: slurm (default where there is one) or local")
    parser.add_argument("--dry-run", action="store_true", help="print the plan and stop")
    return parser


def _estimate(plan: list[Node], states: dict[str, str], budget: str) -> str:
    """Hours of training left, from the speed this machine last measured (bench accel
    writes it), or 'unknown'."""
    from taco_bench.bench.accel import last_speed

    speed = last_speed()
    if speed is None:
        return "unknown (no speed measured on this machine: python -m taco_bench.bench accel)"
    steps = sum(env_steps(node, budget) for node in plan if states[node.name] != "finished")
    return (f"at most {steps / speed / 3600:.1f} h of runs at {speed:.0f} env steps/s "
            "(bench accel)")


def summary(outcomes: list[NodeOutcome]) -> str:
    lines = ["| node | state | wall | records |", "|---|---|---|---|"]
    for o in outcomes:
        where = ", ".join(o.records) or o.error or ""
        lines.append(f"| {o.name} | {o.state} | {o.wall_s:.0f} s | {where} |")
    return "\n".join(lines)


def check_resources(args: argparse.Namespace) -> None:
    """What a run asks its engine for is a size a scheduler can grant: checked before
    the plan, so a refused sweep leaves nothing in --out."""
    cpus, gpus = args.cpus_per_run, args.gpus_per_run
    if cpus is not None and not (cpus > 0 and math.isfinite(cpus)):  # nan fails both
        raise ValueError(f"--cpus-per-run must be a positive number (a run needs a CPU), "
                         f"got {cpus:g}; leave it out for the stage's envs + 1")
    if gpus is not None and not (gpus >= 0 and math.isfinite(gpus)):
        raise ValueError(f"--gpus-per-run must be 0 or a positive number, got {gpus:g}")
    if args.slurm_time_min <= 0:
        raise ValueError(f"--slurm-time-min must be positive (minutes a job may run), got "
                         f"{args.slurm_time_min}; the default is {24 * 60}")


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    try:
        return _main(args, argv)
    except KeyboardInterrupt:  # before the sweep began: nothing ran
        print("stopped before the sweep began; nothing ran", file=sys.stderr)
        return EXIT_INTERRUPTED


def _main(args: argparse.Namespace, argv: list[str]) -> int:
    try:
        check_resources(args)
        check_out(Path(args.out).resolve())
        methods, protocols = args.methods.split(","), args.protocols.split(",")
        protocols = [load_protocol(name).name for name in protocols]
        seeds = None if args.seeds is None else tuple(args.seeds)  # None: each its own
        spec = SweepSpec(methods=tuple(methods), protocols=tuple(protocols),
                         seeds=seeds, out=str(Path(args.out).resolve()),
                         budget=args.budget, stack=args.stack, device=args.device,
                         vector_mode=args.vector_mode, compile=args.compile,
                         log=parse_sinks(args.log), cpus_per_run=args.cpus_per_run,
                         gpus_per_run=args.gpus_per_run)
        plan = build_plan(spec)
    except (UnknownNameError, CardError, ValueError, SinkError) as err:
        print(f"error: {one_line(err)}", file=sys.stderr)
        return EXIT_USAGE
    for reason in misfits(spec):
        print(f"left out: {reason}")
    if not plan:
        print("error: nothing in this grid can run", file=sys.stderr)
        return EXIT_USAGE
    if args.dry_run:  # reads only: beside a running sweep too
        print(_describe(plan, spec), flush=True)
        try:
            engine_module(args.engine)
        except EngineMissing as err:  # the plan is fine; its engine would refuse
            print(f"note: {err}")
        return 0
    try:
        engine_module(args.engine)  # a missing package refused before --out is touched
        if args.engine == "ray" and args.address is None and ray_temp_dir_problem():
            raise EngineUnusable(ray_temp_dir_problem())  # as is a cluster that would hang
        with hold_out(Path(spec.out)), stopping.stop_on_signals():
            return _sweep(args, spec, plan, argv)
    except OutInUse as err:
        print(f"error: {err}", file=sys.stderr)
        return EXIT_RUN
    except (EngineMissing, EngineUnusable) as err:
        print(f"error: {err}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as err:  # --out not writable, under /proc, a full disk
        print(f"error: {one_line(err)} (--out {spec.out}: choose a folder you can write "
              "to, or free space there)", file=sys.stderr)
        return EXIT_OS
    except KeyboardInterrupt:  # a second signal, or one before the handlers were held
        print(f"stopped at once; continue with: {continue_command(argv, spec.out)}",
              file=sys.stderr)
        return EXIT_INTERRUPTED


def node_states(plan: list[Node], spec: SweepSpec) -> dict[str, str]:
    """Each node's state; a node whose folder cannot be read (a corrupt run.json,
    result.json or checkpoint) 'fails: <why>': that node fails, the others run."""
    states = {}
    for node in plan:
        try:
            states[node.name] = node_state(node, spec)
        except ResultError as err:
            states[node.name] = (f"fails: {one_line(err)} (move its run folder away to "
                                 "run that run again)")
        except (RunDirError, CheckpointError, OSError) as err:
            states[node.name] = f"fails: {one_line(err)}"
        except Exception as err:  # e.g. a run.json of JSON that is not an object
            states[node.name] = f"fails: {type(err).__name__}: {one_line(err)}"
    return states


def _describe(plan: list[Node], spec: SweepSpec) -> str:
    states = node_states(plan, spec)
    return describe(plan, states, _estimate(plan, states, spec.budget), spec.budget)


def _sweep(args: argparse.Namespace, spec: SweepSpec, plan: list[Node],
           argv: list[str]) -> int:
    """The sweep itself, with --out held and the signals asking for a clean stop."""
    print(_describe(plan, spec), flush=True)
    progress = Path(spec.out) / PROGRESS
    outcomes: dict[str, NodeOutcome] = {}
    started = time.perf_counter()

    def write_progress() -> None:
        atomic_write_text(progress, json.dumps({
            "spec": dataclasses.asdict(spec), "nodes": len(plan), "done": len(outcomes),
            "elapsed_s": time.perf_counter() - started,
            "states": {n.name: outcomes[n.name].state if n.name in outcomes else "waiting"
                       for n in plan},
            "outcomes": [o.to_json() for o in outcomes.values()]}, indent=2) + "\n")

    def on_outcome(outcome: NodeOutcome) -> None:
        outcomes[outcome.name] = outcome
        print(f"[{len(outcomes)}/{len(plan)}] {outcome.name}: {outcome.state}"
              + (f" ({outcome.error})" if outcome.error else ""), flush=True)
        write_progress()

    try:
        results = ENGINES[args.engine].run(plan, spec, on_outcome, args)
    except KeyboardInterrupt:  # the second signal: at once, from the last checkpoints
        write_progress()
        raise
    signum = stopping.requested()
    if signum is not None:
        write_progress()
        finished = sum(o.state in FINISHED for o in outcomes.values())
        print(f"{stopping.Stopped(signum)}: the sweep stopped cleanly, {finished} of "
              f"{len(plan)} node(s) done, those in flight at a checkpoint; continue with: "
              f"{continue_command(argv, spec.out)}", file=sys.stderr)
        return stopping.Stopped(signum).exit_status
    print(summary(results))
    return 0 if all(o.state in FINISHED for o in results) else 1


if __name__ == "__main__":
    sys.exit(main())

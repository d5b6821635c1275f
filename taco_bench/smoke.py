"""``python -m taco_bench.smoke``: every method through every protocol it fits, tiny budget.

This is CI's guard against rot: each (method, protocol) pair runs every stage of the
protocol (exploration, updates, evaluation, checkpoints, each transfer stage) at the
protocol's ``smoke`` budget. Failures are collected, printed and make the exit
status 1; nothing is skipped silently.

Some pairs run only for a few methods, so that CI's smoke stays under ten minutes on
two cores; ``--all`` runs every pair, and what was left out is printed with the reason:

* a protocol whose smoke run is another's (same kind, task sets, transfer settings
  and smoke budget; only their full budgets or headline statistic differ): every
  method already ran that very smoke stage under the first of them, so only
  ``DUPLICATE_RUNNER`` runs it again, to show that the card itself loads and runs;
* a task set of more than ``LARGE_TASK_SET`` tasks (MT50): one smoke pair builds a
  MuJoCo model for each of its tasks in every env, several seconds each pair, so only
  ``REPRESENTATIVES`` run it.

The first pair of each kind of protocol (MTRL, transfer) steps its envs in worker
processes (``--vector-mode async``, what a user's run does); the others step them in
this process (``sync``), which gives the same numbers (tests/test_runner.py checks
that) in a fraction of the time at this size: worker processes start, and build every
task's MuJoCo model, for each stage, where this process builds them once for all its
pairs (envs/pool.py). A pair took 2-5 s in process, 8-33 s with workers (measured).

``--jobs N`` runs the pairs in N worker processes. Pairs that would write the same run
folder never run at once: a transfer protocol's SAC-scratch runs (which the others'
transfer costs read) go first, with the MTRL pairs, and then each method's transfer
pairs in one job, since they share that method's source runs.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import multiprocessing
import os
import sys
import time
import traceback
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

from taco_bench.cards.protocols import SMOKE_BUDGET, ProtocolCard, load_protocol, protocol_names
from taco_bench.cards.schema import to_plain
from taco_bench.envs.cores import usable_core_count
from taco_bench.evaluate import main as evaluate_main
from taco_bench.methods.registry import available_methods, check_fit

REPRESENTATIVES = ("mtsac", "mhsac", "taco")  # the baselines and the paper's method
DUPLICATE_RUNNER = "taco"
LARGE_TASK_SET = 20


def smoke_run_key(protocol: ProtocolCard) -> str:
    """What decides a protocol's smoke run: equal keys, the same run."""
    return repr((protocol.kind, protocol.task_set, to_plain(protocol.transfers),
                 protocol.transfer_mode, protocol.scratch_method, protocol.success_threshold,
                 to_plain(protocol.smoke)))


def limited_protocols(protocols: list[ProtocolCard]) -> dict[str, tuple[str, tuple[str, ...]]]:
    """protocol name -> (why, the methods that smoke it); absent: every method."""
    limited, first_of = {}, {}
    for protocol in protocols:
        key = smoke_run_key(protocol)
        largest = max(len(card.tasks) for card in protocol.task_sets())
        if key in first_of:
            limited[protocol.name] = (f"the same smoke run as {first_of[key]}",
                                      (DUPLICATE_RUNNER,))
        elif largest > LARGE_TASK_SET:
            limited[protocol.name] = (f"{largest} tasks", REPRESENTATIVES)
        first_of.setdefault(key, protocol.name)
    return limited


def smoke_pairs(every_pair: bool = False) -> tuple[list[tuple[str, str]], dict[str, list[str]]]:
    """The (method, protocol) pairs to run, and the methods left out per protocol."""
    protocols = [load_protocol(name) for name in protocol_names()]
    limited = {} if every_pair else limited_protocols(protocols)
    pairs, left_out = [], {}
    for method_name, entry in sorted(available_methods().items()):
        cls = entry.load()
        for protocol in protocols:
            if check_fit(cls, protocol) is not None:
                continue
            if protocol.name in limited and method_name not in limited[protocol.name][1]:
                left_out.setdefault(protocol.name, []).append(method_name)
            else:
                pairs.append((method_name, protocol.name))
    return pairs, {name: left_out[name] for name in sorted(left_out)}


def vector_modes(pairs: list[tuple[str, str]], choice: str) -> list[str]:
    """The --vector-mode of each pair: with ``first-async``, async for the first pair
    of each kind of protocol and sync for the rest."""
    if choice != "first-async":
        return [choice] * len(pairs)
    seen: set[str] = set()
    modes = []
    for _, protocol in pairs:
        kind = load_protocol(protocol).kind
        modes.append("sync" if kind in seen else "async")
        seen.add(kind)
    return modes


Pair = tuple[str, str, str]  # (method, protocol, vector mode)


def smoke_phases(pairs: Sequence[tuple[str, str]], modes: Sequence[str]
                 ) -> list[list[list[Pair]]]:
    """The pairs as phases of jobs: the jobs of a phase may run at once (none writes a run
    folder another reads or writes), each job's pairs in order, a phase after the one
    before. Phase 1: every MTRL pair alone, and one job of the transfer protocols'
    scratch-method pairs (each other transfer run reads its protocol's); phase 2: each
    method's other transfer pairs, one job (they share the method's source runs)."""
    scratch_job: list[Pair] = []
    singles: list[list[Pair]] = []
    by_method: dict[str, list[Pair]] = {}
    for (method, protocol), mode in zip(pairs, modes):
        card = load_protocol(protocol)
        if card.kind != "transfer":
            singles.append([(method, protocol, mode)])
        elif method == card.scratch_method:
            scratch_job.append((method, protocol, mode))
        else:
            by_method.setdefault(method, []).append((method, protocol, mode))
    first = ([scratch_job] if scratch_job else []) + singles
    return [phase for phase in (first, list(by_method.values())) if phase]


def run_pair(method: str, protocol: str, mode: str, out: str, capture: bool = True
             ) -> tuple[bool, str]:
    """One smoke pair in this process: (passed, what it printed, with its time), or
    printing as it goes where not ``capture``d (then the text is empty)."""
    tick, printed = time.perf_counter(), io.StringIO()
    streams = ((contextlib.redirect_stdout(printed), contextlib.redirect_stderr(printed))
               if capture else (contextlib.nullcontext(), contextlib.nullcontext()))
    with streams[0], streams[1]:
        print(f"== smoke: {method} x {protocol} ({mode} envs)")
        try:
            status = evaluate_main(["--method", method, "--protocol", protocol,
                                    "--budget", SMOKE_BUDGET, "--out", out,
                                    "--vector-mode", mode])
        except Exception:
            traceback.print_exc()
            status = 1
        print(f"   {'ok' if status == 0 else 'FAILED'} in {time.perf_counter() - tick:.1f}s")
    return status == 0, printed.getvalue()


def run_job(job: Sequence[Pair], out: str, capture: bool = True
            ) -> list[tuple[Pair, bool, str]]:
    return [(pair, *run_pair(*pair, out, capture)) for pair in job]


def _share_the_cores(threads: int) -> None:
    """A worker's torch threads (and its subprocesses'): its share of the cores. Two
    workers of two threads each on two cores made every pair several times slower
    (measured: 25-90 s against 2-20 s), OpenMP's threads spinning against each other."""
    import torch

    os.environ["OMP_NUM_THREADS"] = str(threads)
    torch.set_num_threads(threads)


def run_phases(phases: list[list[list[Pair]]], out: str, jobs: int) -> list[Pair]:
    """Every pair, ``jobs`` processes at a time (1: in this process); the failed pairs.
    With workers, each pair's output is printed whole when its job ends."""
    failures: list[Pair] = []

    def report(results: list[tuple[Pair, bool, str]]) -> None:
        for pair, passed, printed in results:
            print(printed, end="", flush=True)
            if not passed:
                failures.append(pair)

    for phase in phases:
        if jobs == 1:  # in this process, printing as it goes
            for job in phase:
                report(run_job(job, out, capture=False))
            continue
        # spawned, not forked: a fork of a process that has run torch can deadlock
        context = multiprocessing.get_context("spawn")
        threads = max(1, usable_core_count() // jobs)
        with ProcessPoolExecutor(jobs, mp_context=context, initializer=_share_the_cores,
                                 initargs=(threads,)) as pool:
            # the longest jobs first, so that the phase ends with short ones
            futures = {pool.submit(run_job, job, out): job
                       for job in sorted(phase, key=len, reverse=True)}
            for future in as_completed(futures):
                try:
                    report(future.result())
                except Exception:  # the worker died: its job's pairs did not pass
                    traceback.print_exc()
                    failures.extend(futures[future])
    return failures


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m taco_bench.smoke", description=__doc__)
    from taco_bench.cli import add_version_flag

    add_version_flag(parser)
    parser.add_argument("--out", default="runs/smoke", help="folder for the smoke runs")
    parser.add_argument("--methods", default=None, help="comma-separated subset of methods")
    parser.add_argument("--protocols", default=None, help="comma-separated subset of protocols")
    parser.add_argument("--all", action="store_true",
                        help="every pair, also those CI leaves to the representative methods")
    parser.add_argument("--list", action="store_true", help="print the pairs and stop")
    parser.add_argument("--jobs", type=int, default=1,
                        help="pairs run at once, each in its own process (default 1: one "
                             "after another in this process)")
    parser.add_argument("--vector-mode", choices=["first-async", "async", "sync"],
                        default="first-async",
                        help="how the pairs step their envs: the first pair of each kind of "
                             "protocol in worker processes and the rest in this one (default), "
                             "or all alike")
    args = parser.parse_args(argv)
    from taco_bench.cards.schema import CardError
    from taco_bench.cli import one_line

    try:  # methods named on the command line run wherever they fit: the user asked for them
        pairs, left_out = smoke_pairs(every_pair=args.all or args.methods is not None)
    except CardError as err:  # a card folder or file that cannot be read: one line
        print(f"error: {one_line(err)}", file=sys.stderr)
        return 2
    if args.protocols:
        left_out = {k: v for k, v in left_out.items() if k in args.protocols.split(",")}
    if left_out:
        # the reasons come from every card: "the same smoke run as" names another one
        limited = limited_protocols([load_protocol(name) for name in protocol_names()])
        for name, methods in left_out.items():
            why, runners = limited[name]
            print(f"smoke: {name} ({why}) runs {', '.join(runners)} only; "
                  f"not run: {', '.join(methods)} (--all runs them)")
    if args.methods:
        pairs = [p for p in pairs if p[0] in args.methods.split(",")]
    if args.protocols:
        pairs = [p for p in pairs if p[1] in args.protocols.split(",")]
    if not pairs:
        print("no (method, protocol) pair selected", file=sys.stderr)
        return 2
    modes = vector_modes(pairs, args.vector_mode)
    if args.list:
        for (method, protocol), mode in zip(pairs, modes):
            print(f"{method} x {protocol} ({mode})")
        return 0
    if args.jobs < 1:
        print(f"--jobs {args.jobs}: must be at least 1", file=sys.stderr)
        return 2
    started = time.perf_counter()
    failures = run_phases(smoke_phases(pairs, modes), str(Path(args.out)), args.jobs)
    total = time.perf_counter() - started
    print(f"smoke: {len(pairs) - len(failures)}/{len(pairs)} pairs passed in {total:.0f}s")
    for method, protocol, _ in failures:
        print(f"  FAILED: {method} x {protocol}")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())

"""Reproduce a row: ``python -m taco_bench.evaluate --method taco --protocol transfer``.

Runs a method through a protocol (every seed asked for), writes each run's files
under ``--out``, and prints the protocol's numbers. Exit status 2 means the
command line named something that does not exist (the message lists what does), 3 a
run folder not in a state to continue, 4 a method that failed (its update or act
raised, or it acted with NaN or Inf), 1 the operating system refused a read or write,
130 a stop by Ctrl-C.
"""

from __future__ import annotations

import argparse
import dataclasses
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path

from taco_bench.cards.files import UnknownNameError
from taco_bench.cards.protocols import (
    BUDGETS,
    FULL_BUDGET,
    load_protocol,
    protocol_aliases,
    protocol_names,
)
from taco_bench.cards.schema import CardError
from taco_bench.cli import (
    EXIT_INTERRUPTED,
    EXIT_METHOD,
    EXIT_OS,
    EXIT_RUN,
    EXIT_USAGE,
    OneLineParser,
    one_line,
    parse_seeds,
    parse_sinks,
    parse_video,
)
from taco_bench.logs.sinks import SinkError
from taco_bench.loop.video import VideoError
from taco_bench.methods.registry import available_methods, check_fit, get_method
from taco_bench.runner.request import COMPILE_MODES, DeviceError
from taco_bench.store.checkpoint import CheckpointError
from taco_bench.store.run_files import RunDirError


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog="python -m taco_bench.evaluate",
        description="Run a method through a protocol and print its result.",
    )
    parser.add_argument("--method", help="method name (see --list)")
    parser.add_argument("--protocol", help="protocol name or alias (see --list)")
    parser.add_argument("--budget", default=FULL_BUDGET, choices=BUDGETS,
                        help="full (the default): the paper's budget, e.g. 20M env steps for "
                        "MTRL, hours to days; smoke: every stage at a tiny size, a minute or "
                        "two on a CPU")
    parser.add_argument("--seeds", type=parse_seeds, default=None,
                        help="e.g. 0,1,2 or 0-9 (default: the protocol's seed count for "
                        "--budget full, seed 0 for smoke)")
    parser.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"],
                        help="torch device; auto (the default) takes cuda when available")
    parser.add_argument("--out", default="runs",
                        help="folder for run directories (default: runs, in the current "
                        "folder)")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="KEY=VALUE",
                        help="override a card value (method hyper-parameter or stage field), "
                        "e.g. --set batch_size=256 --set num_envs=1; repeatable (default: "
                        "none, the cards as they are)")
    parser.add_argument("--resume", metavar="RUN_DIR", default=None,
                        help="continue a run that was stopped, from its last checkpoint")
    parser.add_argument("--restart", action="store_true",
                        help="with --resume: start over a stage that was started but has no "
                        "checkpoint (else that is an error, so no compute is redone unasked)")
    parser.add_argument("--source", metavar="RUN_DIR", default=None,
                        help="transfer: the MTRL run whose best policy to transfer from "
                        "(default: the method's own source run, trained first if absent; "
                        "where an MTRL protocol trains that very stage, e.g. mtrl-mt10 for "
                        "MT10, its run)")
    parser.add_argument("--vector-mode", default="async", choices=["async", "sync"],
                        help="async (the default): one subprocess per env; sync: in-process")
    parser.add_argument("--compile", nargs="?", const="auto", default=None,
                        choices=COMPILE_MODES, metavar="MODE",
                        help="compile each update with torch.compile (speed only: the record "
                        "notes it and submit accepts it); MODE is torch.compile's, and auto "
                        "(the default) is reduce-overhead, i.e. CUDA graphs, on CUDA")
    parser.add_argument("--stack", action="store_true",
                        help="train the --seeds together, as one batched update (speed only: "
                        "each seed writes the files and record of a lone run of it; default: "
                        "each seed on its own, one after the other)")
    parser.add_argument("--log", action="append", default=[], metavar="SINK[,SINK]",
                        help="also log every metrics line to tensorboard and/or wandb (offline "
                        "unless WANDB_MODE says otherwise), beside metrics.jsonl; extras: pip "
                        "install 'taco-bench[tensorboard]' / '[wandb]'; a resumed run keeps "
                        "its sinks; default: metrics.jsonl only)")
    parser.add_argument("--video", metavar="DIR", default=None,
                        help="record an MP4 of each task's first episode at each stage's "
                        "final evaluation, in DIR/<the stage's place in --out>/"
                        "<task>.mp4 (MuJoCo renders offscreen: MUJOCO_GL=egl unless set; "
                        "extra: pip install 'taco-bench[video]'; default: no video)")
    parser.add_argument("--list", action="store_true", help="list methods and protocols")
    return parser


def print_listing() -> None:
    print("methods:")
    for name, entry in sorted(available_methods().items()):
        kinds = "/".join(sorted(entry.protocol_kinds()))
        origin = f" [plugin: {entry.distribution}]" if entry.is_plugin else ""
        print(f"  {name:<14} {kinds:<14} {entry.description()}{origin}")
    print("protocols:")
    aliases: dict[str, list[str]] = {}
    for alias, name in protocol_aliases().items():
        aliases.setdefault(name, []).append(alias)
    for name in protocol_names():
        card = load_protocol(name)
        also = f" (alias: {', '.join(aliases[name])})" if name in aliases else ""
        print(f"  {name:<18} {card.kind:<9} {card.description}{also}")


def _run(job, run_dir: Path) -> int:
    """Run ``job`` (one run, or one stack) with a clean stop on SIGINT / SIGTERM: the
    exit status, 0 when it ran to its end."""
    from taco_bench.loop.stage_loop import MethodFailed
    from taco_bench.loop.stopping import Stopped, stop_on_signals

    # quoted for a shell: the line is meant to be pasted, and an --out may hold anything
    resume = shlex.join(["python", "-m", "taco_bench.evaluate", "--resume",
                         str(Path(run_dir).resolve())])
    try:
        with stop_on_signals():
            job()
    except MethodFailed as err:
        print(f"error: {one_line(err)}; the run's checkpoints are kept: once the method is "
              f"fixed, continue from the last one with: {resume}", file=sys.stderr)
        return EXIT_METHOD
    except Stopped as stop:
        print(f"{stop} {stop.where}; continue with: {resume}", file=sys.stderr)
        return stop.exit_status
    except KeyboardInterrupt:
        print(f"stopped at once; continue from its last checkpoint with: {resume}",
              file=sys.stderr)
        return EXIT_INTERRUPTED
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.list:
            print_listing()
            return 0
        if args.restart and args.resume is None:
            parser.error("--restart goes with --resume RUN_DIR")
        sinks = parse_sinks(args.log)
        video = parse_video(args.video)
        if args.resume is not None:
            from taco_bench.runner.protocol import request_from_run_dir, run_protocols
            from taco_bench.runner.request import stack_requests

            group = [dataclasses.replace(r, log=tuple(dict.fromkeys(r.log + sinks)),
                                         video=video or r.video)
                     for r in stack_requests(request_from_run_dir(Path(args.resume)))]
            if video is None and group[0].video is not None:  # kept from its first command
                parse_video(str(group[0].video))
            return _run(lambda: run_protocols(group, resume=True, restart=args.restart),
                        Path(args.resume))
        if args.method is None or args.protocol is None:
            parser.error("--method and --protocol are required (or --resume RUN_DIR, or --list)")
        if args.compile is not None:
            from taco_bench.methods.compiled import compile_unavailable

            unavailable = compile_unavailable(args.device)
            if unavailable:
                print(f"error: --compile: {unavailable}", file=sys.stderr)
                return EXIT_USAGE
        entry = get_method(args.method)
        protocol = load_protocol(args.protocol)
        # Names checked: from here on a run starts, and torch and Meta-World load with it.
        from taco_bench.runner.protocol import (
            RunRequest,
            checked_plan,
            run_dir_for,
            run_protocols,
        )

        reason = check_fit(entry.load(), protocol)
        if reason:
            print(f"error: {reason}", file=sys.stderr)
            return EXIT_USAGE
        seeds = list(protocol.default_seeds(args.budget)) if args.seeds is None else args.seeds
        requests = [
            RunRequest(method=entry, protocol=protocol, budget=args.budget, seed=seed,
                       out=Path(args.out), device=args.device, vector_mode=args.vector_mode,
                       overrides=tuple(args.overrides),
                       source=None if args.source is None else Path(args.source),
                       compile=args.compile, log=sinks, video=video)
            for seed in seeds
        ]
        stack = args.stack and len(requests) > 1
        if stack and not entry.load().stackable:
            print(f"method '{entry.name}' cannot stack its seeds (it is not stackable): "
                  f"running seeds {', '.join(map(str, seeds))} one after another")
            stack = False
        if stack:
            stacked = tuple(seeds)
            requests = [dataclasses.replace(r, stack=stacked) for r in requests]
        if args.source is not None and len({p.source for p in protocol.transfers}) != 1:
            print(f"error: --source names one MTRL run, and {protocol.name} transfers from "
                  f"{len({p.source for p in protocol.transfers})} source sets (or none)",
                  file=sys.stderr)
            return EXIT_USAGE
        # Every seed's checks before the first seed runs: a refusal leaves nothing behind
        # (each group is checked again as it starts, by run_protocols).
        checked_plan(requests)
        groups = [requests] if stack else [[request] for request in requests]
        for group in groups:
            status = _run(lambda group=group: run_protocols(group), run_dir_for(group[0]))
            if status:
                return status
        return 0
    except KeyboardInterrupt:  # a run's own Ctrl-C is _run's: this one came before it
        print("stopped by Ctrl-C before the run began: nothing was trained (the same "
              "command starts it)", file=sys.stderr)
        return EXIT_INTERRUPTED
    except UnknownNameError as err:
        print(f"error: {one_line(err)}", file=sys.stderr)
        return EXIT_USAGE
    except CardError as err:
        print(f"error: {one_line(err)}", file=sys.stderr)
        return EXIT_USAGE
    except (RunDirError, CheckpointError) as err:
        print(f"error: {one_line(err)}", file=sys.stderr)
        return EXIT_RUN
    except (DeviceError, SinkError, VideoError) as err:
        print(f"error: {one_line(err)}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as err:  # after the errors above, some of which are OSErrors too
        where = f"{err.filename}: " if err.filename else ""
        print(f"error: {where}{one_line(err.strerror or err)}; nothing was left half-written "
              "(files are written whole or not at all)", file=sys.stderr)
        return EXIT_OS


if __name__ == "__main__":
    sys.exit(main())

"""``python -m taco_bench.smoke``: every method through every protocol it fits, tiny budget.

This is CI's guard against rot: each (method, protocol) pair runs every stage of the
protocol (exploration, updates, evaluation, checkpoints, each transfer stage) at the
protocol's ``smoke`` budget. Failures are collected, printed and make the exit
status 1; nothing is skipped silently.
"""

from __future__ import annotations

import argparse
import sys
import time
import traceback
from pathlib import Path

from taco_bench.cards.protocols import SMOKE_BUDGET, load_protocol, protocol_names
from taco_bench.evaluate import check_fit
from taco_bench.evaluate import main as evaluate_main
from taco_bench.methods.registry import available_methods


def smoke_pairs() -> list[tuple[str, str]]:
    pairs = []
    for method_name, entry in sorted(available_methods().items()):
        cls = entry.load()
        for protocol_name in protocol_names():
            if check_fit(cls, load_protocol(protocol_name)) is None:
                pairs.append((method_name, protocol_name))
    return pairs


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m taco_bench.smoke", description=__doc__)
    parser.add_argument("--out", default="runs/smoke", help="folder for the smoke runs")
    parser.add_argument("--methods", default=None, help="comma-separated subset of methods")
    parser.add_argument("--protocols", default=None, help="comma-separated subset of protocols")
    args = parser.parse_args(argv)
    pairs = smoke_pairs()
    if args.methods:
        pairs = [p for p in pairs if p[0] in args.methods.split(",")]
    if args.protocols:
        pairs = [p for p in pairs if p[1] in args.protocols.split(",")]
    if not pairs:
        print("no (method, protocol) pair selected", file=sys.stderr)
        return 2
    failures, started = [], time.perf_counter()
    for method, protocol in pairs:
        tick = time.perf_counter()
        print(f"== smoke: {method} x {protocol}", flush=True)
        try:
            status = evaluate_main(["--method", method, "--protocol", protocol,
                                    "--budget", SMOKE_BUDGET, "--out", str(Path(args.out))])
        except Exception:
            traceback.print_exc()
            status = 1
        if status != 0:
            failures.append((method, protocol))
        print(f"   {'ok' if status == 0 else 'FAILED'} in {time.perf_counter() - tick:.1f}s",
              flush=True)
    total = time.perf_counter() - started
    print(f"smoke: {len(pairs) - len(failures)}/{len(pairs)} pairs passed in {total:.0f}s")
    for method, protocol in failures:
        print(f"  FAILED: {method} x {protocol}")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())

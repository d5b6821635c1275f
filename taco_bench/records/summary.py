"""The lines a transfer run prints at its end for each target: n, alpha and the costs."""

from __future__ import annotations

from taco_bench.records.parts import ScratchResult, TargetResult

SCRATCH_LABEL = "SAC-scratch"  # the transfer baseline, as the paper names it


def _reach(reached: bool, n: int | None, cap: int, threshold: float) -> str:
    """One side's n and alpha on a target. alpha is the fraction of seeds that reached
    the threshold; a record is one seed, so it is 1 or 0 (the leaderboard averages it)."""
    if reached:
        return f"n = {n:,} env steps, alpha 1"
    return f"did not reach {threshold} in {cap:,} env steps, alpha 0"


def _number(value: float | None) -> str:
    # None only in a record edited by hand (submit refuses it): said, not a traceback
    return "undefined" if value is None else f"{value:.3f}"


def _cost_lines(target: TargetResult, scratch: ScratchResult, method: str,
                threshold: float) -> list[str]:
    """The two costs with the numbers they come from, or in one short reason each why
    they are undefined (records/measures.py: a cost needs n, and n needs the
    threshold reached)."""
    ran, base = target.reached, scratch.reached
    if not ran and not base:
        return [f"transfer costs undefined: neither reached {threshold}"]
    relative = _number(target.relative_transfer_cost)
    if ran and base:  # n / n_scratch, and (n / alpha) / (n_scratch / alpha_scratch)
        n, n_scratch = target.n, scratch.n
        return [f"transfer cost {_number(target.transfer_cost)} = {n:,} / {n_scratch:,}",
                f"relative transfer cost {relative} = ({n:,} / 1) / ({n_scratch:,} / 1)"]
    missing, other = (method, SCRATCH_LABEL) if not ran else (SCRATCH_LABEL, method)
    return [f"transfer cost undefined: {missing} did not reach {threshold}",
            f"relative transfer cost {relative}: {missing} did not reach {threshold}, "
            f"{other} did"]


def target_lines(target: TargetResult, method: str, threshold: float) -> list[str]:
    cap = target.step_cap
    width = max(len(method), len(SCRATCH_LABEL)) + 2
    lines = [f"  {target.source} -> {target.task}: final success {target.final_success:.3f}",
             f"    {method:<{width}}{_reach(target.reached, target.n, cap, threshold)}"]
    scratch = target.scratch
    if scratch is not None:
        lines.append(f"    {SCRATCH_LABEL:<{width}}"
                     f"{_reach(scratch.reached, scratch.n, cap, threshold)}")
        lines += [f"    {line}" for line in _cost_lines(target, scratch, method, threshold)]
    return lines

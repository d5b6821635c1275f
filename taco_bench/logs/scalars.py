"""The scalars of a metrics line, named as dashboards name them.

One line of ``metrics.jsonl`` (``{"kind": "eval", "env_steps": 400, "success":
{"reach": 1.0, ...}, "mean_success": 0.4}``) becomes ``eval/mean_success`` and
``eval/success/reach``: the kind first, as SB3 and CleanRL prefix theirs (``train/``,
``eval/``), then the path into nested maps. Every sink (TensorBoard, W&B) and the CSV
export take their numbers from here, so they hold the same scalars as the file.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from taco_bench.logs.lines import MetricsLine

STEP_KEY = "env_steps"  # every sink's x axis
HEADER_KIND = "header"  # the run's cards and versions: text, not scalars


def header_of(lines: list[MetricsLine]) -> MetricsLine | None:
    """The header line of a metrics file's lines (its cards, seed, versions), or None."""
    return next((line for line in lines if line.get("kind") == HEADER_KIND), None)


def line_step(line: MetricsLine, last_step: int) -> int:
    """The env step a line belongs to (a line without one belongs to the last seen)."""
    step = line.get(STEP_KEY)
    return int(step) if isinstance(step, (int, float)) and not isinstance(step, bool) else (
        last_step)


def _leaves(value: Any, path: tuple[str, ...]) -> Iterator[tuple[tuple[str, ...], float]]:
    if isinstance(value, bool):
        yield path, float(value)
    elif isinstance(value, (int, float)):
        if math.isfinite(value):
            yield path, float(value)
    elif isinstance(value, dict):
        for key, item in value.items():
            yield from _leaves(item, (*path, str(key)))
    elif isinstance(value, list) and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        for i, item in enumerate(value):
            yield from _leaves(item, (*path, str(i)))
    # strings, None (a task with no finished episode yet), lists of records: not scalars


def line_scalars(line: MetricsLine) -> dict[str, float]:
    """``{"<kind>/<path>": value}`` for every finite number in the line but its step."""
    kind = str(line.get("kind", "metrics"))
    if kind == HEADER_KIND:
        return {}
    fields = {k: v for k, v in line.items() if k not in ("kind", STEP_KEY)}
    return {"/".join(path): value for path, value in _leaves(fields, (kind,))}

"""The metrics JSONL of a run: one JSON object per line, appended and flushed.

Lines carry a ``kind`` ("header", "train", "eval", or a method's own, e.g.
"task_groups"), and each kind is a type (logs/lines.py): :meth:`MetricsLog.write` takes
one, and :func:`read_lines` reads a kind back as its type. A checkpoint remembers the
file's size, and a resumed run cuts the file back to it, so the lines after a resume are
exactly those an uninterrupted run writes. Sinks (logs/sinks.py: TensorBoard, W&B) see
each line after it is in the file, and start, at the first line written or at close,
from the lines the file holds then: after the cut of a resume, never before it.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol, TypeVar

from taco_bench.cards.schema import CardError, Table
from taco_bench.logs.lines import Line, MetricsLine
from taco_bench.store.reading import (
    METRICS_LIMIT,
    InputFileError,
    check_regular,
    parse_json,
    read_text_limited,
)

T = TypeVar("T", covariant=True)  # the type a line's kind reads as


def _plain(value: Any) -> Any:
    """JSON-ready: numpy scalars to Python, NaN/inf to None (JSON has neither)."""
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if hasattr(value, "item") and getattr(value, "ndim", 1) == 0:
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


class MetricsLog:
    def __init__(self, path: Path, sinks: Sequence[Any] = ()):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._handle = open(self.path, "a", encoding="utf-8")  # noqa: SIM115 - kept open
        self._sinks = list(sinks)
        self._sinks_started = False
        # The file is this run's once it was cut back to a checkpoint (and so checked
        # line by line) or written to; before that (a resume refused for the file it
        # found) the sinks must not start from it.
        self._ours = False

    def _start_sinks(self) -> None:
        if not self._sinks_started:
            self._sinks_started = True
            self._handle.flush()
            kept = read_metrics(self.path)
            for sink in self._sinks:
                sink.start(kept)

    def write(self, line: Line) -> None:
        """Append ``line`` (logs/lines.py: its kind first, then its fields) and hand its
        JSON object to the sinks."""
        data = {"kind": line.kind, **_plain(line.fields())}
        self._ours = True
        if self._sinks:
            self._start_sinks()
        self._handle.write(json.dumps(data) + "\n")
        self._handle.flush()
        for sink in self._sinks:
            sink.emit(data)

    def size(self) -> int:
        self._handle.flush()
        return os.path.getsize(self.path)

    def truncate(self, size: int) -> None:
        """Cut the file back to its first ``size`` bytes (a checkpoint's lines). Refused,
        with the file as it is, where those bytes are not whole JSON lines: a file
        since cut short, deleted or rewritten would otherwise be padded with NUL bytes
        or end mid-line."""
        if self._sinks_started:
            raise RuntimeError("the metrics file is cut back before its sinks start")
        self._handle.flush()
        problem = cover_problem(self.path, size)
        if problem:
            raise MetricsFileError(f"{self.path}: {problem}")
        self._handle.truncate(size)
        self._handle.seek(size)
        self._ours = True

    def close(self) -> None:
        try:
            if self._sinks and self._ours:
                self._start_sinks()  # a resumed stage that writes nothing more
            for sink in self._sinks:
                sink.close()
        finally:
            self._handle.close()


class MetricsFileError(ValueError):
    """A metrics file is not whole JSON lines, or not the lines its checkpoint says."""


class MetricsLineError(MetricsFileError):
    """A line of a metrics file is JSON, but not the fields its kind declares."""


def cover_problem(path: Path, size: int) -> str | None:
    """Why the first ``size`` bytes of ``path`` are not the whole JSON lines a checkpoint
    took them for, or None when they are."""
    held = os.path.getsize(path) if os.path.exists(path) else None
    if held is None or held < size:
        now = "is gone" if held is None else f"holds {held} bytes"
        return (f"{now}, where the checkpoint's lines take {size} (it was cut short or "
                "deleted since)")
    try:
        check_regular(path, METRICS_LIMIT, "metrics file")  # before opening: a FIFO hangs
    except InputFileError as err:
        return err.reason
    with open(path, "rb") as handle:
        head = handle.read(size)
    if size and not head.endswith(b"\n"):
        return f"its byte {size} does not end a line as at the checkpoint (rewritten since)"
    for number, line in enumerate(head.splitlines(), 1):
        if problem := _parsed(line)[1]:
            return f"line {number} is {problem} (rewritten since)"
    return None


def _parsed(text: str | bytes) -> tuple[Any, str | None]:
    """One line of a metrics file as its object, or why it is none: every reader of the
    file (a resume's check, the sinks, export, submit, --source) says it the same way."""
    try:
        value = parse_json(text, "line")
    except InputFileError as err:  # not JSON, nested too deep, a number too long
        return None, f"not a JSON line ({err.reason})"
    if not isinstance(value, dict):
        return None, f"a JSON {type(value).__name__}, not the object every metrics line is"
    return value, None


_RESTORE = ("the file was cut or edited since its run wrote it: restore it, or start its "
            "stage over (evaluate --resume RUN_DIR --restart)")


def _numbered(path: Path) -> Iterator[tuple[int, MetricsLine]]:
    """The file's lines with their numbers; a line that is not a JSON object raises
    MetricsFileError naming the file and the line."""
    try:  # a regular file within its limit: never /dev/zero, a FIFO or a file no run wrote
        text = read_text_limited(path, METRICS_LIMIT, "metrics file")
    except InputFileError as err:
        raise MetricsFileError(f"{err}; restore the file its run wrote, or start its stage "
                               "over (evaluate --resume RUN_DIR --restart)") from None
    for number, line in enumerate(text.split("\n"), 1):
        if not line.strip():
            continue
        record, problem = _parsed(line)
        if problem:
            raise MetricsFileError(f"{path}:{number}: {problem}; {_RESTORE}")
        yield number, record


def read_metrics(path: Path, kind: str | None = None) -> list[MetricsLine]:
    """The file's lines as JSON objects (of ``kind`` only, if given): what takes a line
    whole (the sinks, export). Raises MetricsFileError naming the file and the line."""
    return [line for _, line in _numbered(path) if kind is None or line.get("kind") == kind]


class LineType(Protocol[T]):
    kind: str

    def from_json(self, data: Table, source: str) -> T: ...


def read_lines(path: Path, line_type: LineType[T]) -> list[T]:
    """The file's lines of ``line_type``'s kind, as that type (logs/lines.py, or a run's
    header: records/parts.StageHeader). A line that is not a JSON object raises
    MetricsFileError; one whose fields are not its kind's, MetricsLineError naming the
    file, the line, the field and why."""
    lines = []
    for number, data in _numbered(path):
        if data.get("kind") != line_type.kind:
            continue
        try:
            lines.append(line_type.from_json(data, f"{path}:{number}"))
        except CardError as err:
            raise MetricsLineError(f"{err} (a {line_type.kind!r} line); {_RESTORE}") from None
    return lines

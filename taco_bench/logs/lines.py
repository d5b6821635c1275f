"""The lines of a stage's metrics.jsonl as types, declared once.

Each kind of line is a frozen dataclass of :mod:`taco_bench.cards.schema`: the loop and
the runner hand :meth:`MetricsLog.write <taco_bench.logs.metrics_file.MetricsLog.write>`
one of them, and the rooms that read a kind back (verification, ``--source``, the
benches) get the same type from :func:`~taco_bench.logs.metrics_file.read_lines`,
validated field by field. A line's JSON is ``{"kind": ..., **line.fields()}``, its keys
in the order of its fields, as the file has always held them.

A stage's header is the run's (``records/parts.StageHeader``, which extends the record's
``RunHeader``): this room declares only what a header must offer the loop
(:class:`Header`), so that the one declaration of a run's header stays beside its
record. What stays open JSON is said where it is: a method's diagnostics and its own
kinds of line (TaCo-online's task groups), a bench's header.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, Protocol

from taco_bench.cards.schema import CardError, Table, build, param, record_words, to_plain

# One line of a stage's metrics.jsonl as its JSON object; its "kind" says its fields.
# Open where a line is taken whole: the sinks and export carry every field, a method's
# and a plugin's included.
MetricsLine = dict[str, Any]


class LineError(CardError):
    """A metrics line is not what its kind declares; names the line, the field and why."""


LINE_WORDS = record_words(LineError)  # numbers as read, the records' short reasons


class Line(Protocol):
    """What :meth:`MetricsLog.write` takes: a line's kind and its fields, in order."""

    @property
    def kind(self) -> str: ...

    def fields(self) -> Table: ...


class Header(Line, Protocol):
    """A stage's first line. Its fingerprint (the method, cards, overrides and seed it
    ran) is what a checkpoint must match to resume the stage; None for a bench's."""

    @property
    def fingerprint(self) -> str | None: ...


def _from_json(cls: type, data: Table, source: str) -> Any:
    return build(cls, {k: v for k, v in data.items() if k != "kind"}, source,
                 words=LINE_WORDS)


@dataclass(frozen=True, kw_only=True)
class Evaluation:
    """One evaluation point of a stage, as the loop returns it: its eval line (with the
    wall time, :class:`EvalLine`) and the evaluations a checkpoint keeps."""

    env_steps: int = param(help="env steps trained when it was evaluated")
    updates: int = param(help="updates made by then")
    success: Mapping[str, float] = param(help="success rate per task")
    mean_success: float = param(help="their mean")
    # a checkpoint written before returns were kept has none
    returns: Mapping[str, float] = param(factory=dict, help="mean episode return per task")

    @classmethod
    def from_json(cls, data: Table, source: str = "an evaluation") -> Evaluation:
        return _from_json(cls, data, source)

    def to_json(self) -> MetricsLine:
        return to_plain(self)


@dataclass(frozen=True, kw_only=True)
class EvalLine(Evaluation):
    """An evaluation as its line: the point, and the stage's wall time when it was made."""

    kind: ClassVar[str] = "eval"
    wall_time: float = param(help="seconds the stage had run")

    @classmethod
    def of(cls, point: Evaluation, wall_time: float) -> EvalLine:
        return cls(wall_time=wall_time, **{f.name: getattr(point, f.name)
                                           for f in dataclasses.fields(Evaluation)})

    def fields(self) -> MetricsLine:
        point = Evaluation.to_json(self)
        point.pop("wall_time")
        return {"wall_time": self.wall_time, **point}  # the file's order: the time first


@dataclass(frozen=True, kw_only=True)
class TrainLine:
    """A window of training: its speed, losses, episodes and where the time went, and the
    method's own figures. A rate of no episode is NaN when made and null in the file."""

    kind: ClassVar[str] = "train"
    env_steps: int = param(help="env steps trained")
    updates: int = param(help="updates made")
    wall_time: float = param(help="seconds the stage had run")
    env_steps_per_s: float = param(help="env steps per second over the window")
    updates_per_s: float = param(help="updates per second over the window")
    losses: Mapping[str, float | None] = param(help="each loss, averaged over the updates")
    temperature: Mapping[str, float | None] = param(help="SAC's temperature per task")
    train_success: Mapping[str, float | None] = param(
        help="success of the window's episodes per task (null: none finished)")
    train_return: Mapping[str, float | None] = param(help="their mean return per task")
    train_mean_success: float | None = param(help="over all the window's episodes")
    train_mean_return: float | None = param(help="their mean return")
    seconds: Mapping[str, float] = param(help="wall time per part of the loop so far")
    # Open by nature: each method, a plugin's too, reports what it has (methods/base.py's
    # Diagnostics); written as fields of the line beside the fixed ones.
    diagnostics: Mapping[str, Any] = param(factory=dict, help="the method's own figures")

    def fields(self) -> MetricsLine:
        fixed = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                 if f.name != "diagnostics"}
        clash = sorted(set(fixed) & set(self.diagnostics))
        if clash:
            raise ValueError(f"a method's diagnostics may not name a train line's own "
                             f"fields: {', '.join(clash)}")
        return to_plain({**fixed, **self.diagnostics})

    @classmethod
    def from_json(cls, data: Table, source: str) -> TrainLine:
        fixed = {f.name for f in dataclasses.fields(cls)} - {"diagnostics"}
        diagnostics = {k: v for k, v in data.items() if k not in fixed and k != "kind"}
        return _from_json(cls, {**{k: v for k, v in data.items() if k in fixed},
                                "diagnostics": diagnostics}, source)


@dataclass(frozen=True, kw_only=True)
class ContinuedLine:
    """A finished stage trained on to a longer budget (``evaluate --continue``)."""

    kind: ClassVar[str] = "continued"
    env_steps: int = param(help="env steps it had trained")
    total_env_steps: int = param(help="the env steps it goes on to")

    def fields(self) -> MetricsLine:
        return to_plain(self)

    @classmethod
    def from_json(cls, data: Table, source: str) -> ContinuedLine:
        return _from_json(cls, data, source)


@dataclass(frozen=True)
class MethodLine:
    """A line of a method's own kind (TaCo-online's "task_groups"): open by nature."""

    kind: str
    env_steps: int
    record: Mapping[str, Any]

    def fields(self) -> MetricsLine:
        return {"env_steps": self.env_steps, **self.record}


@dataclass(frozen=True)
class OpenHeader:
    """The header of a stage no record is made of (a bench's, a test's): what it says is
    its own, and it has no fingerprint (its checkpoint resumes only a run with none)."""

    said: Mapping[str, Any]
    kind: ClassVar[str] = "header"
    fingerprint: ClassVar[None] = None

    def fields(self) -> MetricsLine:
        return dict(self.said)

"""Result records as types: one frozen dataclass per kind of run, declared once.

A record is one JSON object per run (a run folder's ``result.json``; once submitted,
``results/<protocol>/<method>/seed-<n>.json``). :class:`MtrlRecord` and
:class:`TransferRecord` are that object's declaration, built from their parts
(:mod:`taco_bench.records.parts`) through the cards' schema machinery: the runner
constructs one, :meth:`Record.to_json` writes it, :meth:`Record.from_json` reads and
validates it, and a record read and written again is the same bytes. Each answers
what every consumer asks of a record whatever its kind: its stages and their curves,
how to evaluate a stage's policy again, its scores for the statistics, its transfer
targets (an MTRL run has none), the multi-task runs its policies rest on, its summary,
and whether it agrees with its protocol card. A consumer asks the record and never
reads its ``kind``. A metric derived from the curves is a function here and a property
of :class:`StageResult` (:func:`success_auc` is one): a new metric touches this file
alone, and ``plot.py`` for its figure.

Validation raises :class:`ResultError` naming the field and the reason, and never uses
``assert``, so that it holds under ``python -O`` too.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, ClassVar

from taco_bench.cards.plan import EnvKwargs
from taco_bench.cards.schema import build, param, to_plain
from taco_bench.records.parts import (
    RECORD_WORDS,
    Curve,
    EvalPoint,
    MethodRef,
    MtrlEnv,
    MtrlMetrics,
    Problem,
    ResultError,
    RunHeader,
    StageFiles,
    TargetResult,
    check_version,
)
from taco_bench.records.summary import SCRATCH_LABEL, target_lines
from taco_bench.records.times import check_times
from taco_bench.store.atomic import atomic_write_bytes
from taco_bench.store.reading import InputFileError, load_json
from taco_bench.store.run_files import METRICS, MTRL_STAGE, POLICY

if TYPE_CHECKING:
    from taco_bench.cards.protocols import ProtocolCard, Stage

__all__ = ["SCRATCH_LABEL", "Curve", "EvalPoint", "MtrlRecord", "Record", "ResultError",
           "TargetResult", "TransferRecord", "load_record", "record_text", "success_auc",
           "write_record"]

# 2: records carry evidence (hashes of each stage's metrics and policy); 3: and of the
# policies of a few evenly spaced evaluation points of each stage (snapshots)
SCHEMA_VERSION = 3
STAGE_FILES = {"metrics": METRICS, "policy": POLICY}  # what a record's evidence hashes
TOLERANCE = 1e-9  # aggregates are means of a few numbers: recomputed, they agree to this


def _check_targets(targets: tuple[TargetResult, ...], source: str, path: str) -> None:
    if not targets:
        raise ResultError(source, path, "no targets")


# -- metrics derived from the curves: a function here, and a property of StageResult
# (and, where a run has one number for it, a method of Record) -------------------------
def success_auc(curve: tuple[EvalPoint, ...]) -> float:
    """The area under a curve's mean success over env steps (trapezoid rule) divided by
    the env steps it spans: the stage's average success, in [0, 1], which rewards
    learning early where the final success cannot tell. A curve of one evaluation (a
    method that does not learn) spans nothing: its value is that evaluation's."""
    steps = [point.env_steps for point in curve]
    means = [point.mean_success for point in curve]
    span = steps[-1] - steps[0]
    if span == 0:
        return means[-1]
    area = sum((right - left) * (low + high) / 2
               for left, right, low, high in zip(steps, steps[1:], means, means[1:]))
    return area / span


@dataclass(frozen=True)
class StageResult:
    """One stage of a record: an MTRL run's one stage, or one transfer target."""

    name: str  # its key in the evidence and its policy's file name: 'final' or the task
    label: str  # what a figure adds to the protocol's name for it: '' or the target's task
    curve: tuple[EvalPoint, ...]
    reached_at: int | None = None  # a target's n: its first evaluation >= the threshold

    @property
    def final_success(self) -> Mapping[str, float]:
        """Per-task success of the stage's final policy (its curve's last evaluation)."""
        return self.curve[-1].success

    @property
    def mean_curve(self) -> list[tuple[int, float]]:
        """(env steps, success averaged over the stage's tasks) at each evaluation."""
        return [(point.env_steps, point.mean_success) for point in self.curve]

    @property
    def success_auc(self) -> float:
        return success_auc(self.curve)


@dataclass(frozen=True)
class StageEnv:
    """What evaluating a stage's policy again needs: the env and tasks it was evaluated
    on, and the tasks its agent was built for."""

    env_id: str
    tasks: tuple[str, ...]
    kwargs: EnvKwargs  # the env's keyword arguments, as the run made it
    agent_tasks: tuple[str, ...]  # a target's agent from a source: its tasks, then the target
    role: str  # what the stage was in its run: "mtrl", or a transfer's "target"


@dataclass(frozen=True)
class MultitaskRun:
    """A run that trained on several tasks at once: an MTRL record's own run, or the
    source run a transfer target started from (what a figure of learned w shows)."""

    folder: Path
    tasks: tuple[str, ...]
    name: str  # how a figure names it: the protocol, or 'source <task set>'


# -- the record types -----------------------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class Record(RunHeader):
    """What every result record holds, whatever its kind: the run's header, and what its
    run made."""

    KIND: ClassVar[str]  # its "kind" in the JSON
    SCORE: ClassVar[str]  # what one score of it is (the statistics' and the figures' words)

    evidence: Mapping[str, StageFiles] | None = param(
        None, absent_at_default=True, help="each stage's files' hashes (version 2 on)")
    kind: str = param(help="'mtrl' or 'transfer'")
    method: MethodRef = param(help="the method it ran")
    wall_time: float = param(help="seconds its stages trained")
    created: str = param(help="when it was written (ISO 8601, with its UTC offset)")
    # the protocol card's stage as the run resolved it (to_plain of cards.protocols.Stage):
    # checked against the card by protocol_problems, and read as written by older cards
    stage: Mapping[str, Any] = param(help="the stage it trained")

    def validate(self, source: str) -> None:
        super().validate(source)
        if self.schema_version >= 2 and self.evidence is None:
            raise ResultError(source, "evidence", "missing")
        for stage, files in (self.evidence or {}).items():
            if self.schema_version >= 3 and files.snapshots is None:
                raise ResultError(source, f"evidence.{stage}.snapshots", "missing")
        for field, reason in check_times(self.created, self.wall_time):
            raise ResultError(source, field, reason)

    @classmethod
    def from_json(cls, data: Any, source: str | Path = "<record>") -> Record:
        """The record of the kind ``data`` says, once it is valid (else a ResultError)."""
        source = str(source)
        if not isinstance(data, Mapping):
            raise ResultError(source, "(top)", "a result record is a JSON object")
        version = data.get("schema_version")
        if isinstance(version, int) and not isinstance(version, bool):
            check_version(version, source, "schema_version")  # first: its kinds may be new
        kind = data.get("kind")
        if not isinstance(kind, str):
            raise ResultError(source, "kind", "missing" if kind is None else
                              f"expected str, got {type(kind).__name__}")
        if kind not in RECORD_TYPES:
            raise ResultError(source, "kind", f"expected {_kinds()}, got {kind!r}")
        if cls is not Record and kind != cls.KIND:
            raise ResultError(source, "kind", f"expected '{cls.KIND}', got '{kind}'")
        return build(RECORD_TYPES[kind], data, source, words=RECORD_WORDS)

    def to_json(self) -> dict[str, Any]:  # the JSON object a record is: open by nature
        """The JSON object, as a run writes it (and as it was read: the same bytes)."""
        return to_plain(self)

    def dumps(self) -> str:
        return record_text(self)

    # what every record is asked by name
    @property
    def protocol_name(self) -> str:
        return self.protocol.name

    @property
    def protocol_hash(self) -> str:
        return self.protocol.hash

    @property
    def method_name(self) -> str:
        return self.method.name

    @property
    def method_hash(self) -> str:
        return self.method.hash

    # what every kind answers its own way (and ``targets``: its transfer targets, in
    # order, a field of a transfer record; an MTRL run has none)
    def stages(self) -> dict[str, StageResult]:
        """Each stage by its name, in order."""
        raise NotImplementedError

    def stage_env(self, stage: str) -> StageEnv:
        raise NotImplementedError

    def scores(self) -> dict[str, float]:
        """One score per task (MTRL) or per target (transfer), in [0, 1]."""
        raise NotImplementedError

    def multitask_runs(self, run_dir: Path) -> list[MultitaskRun]:
        """The multi-task runs its policies rest on, for a record read from ``run_dir``."""
        raise NotImplementedError

    def protocol_problems(self, protocol: ProtocolCard, budget: str, learns: bool
                          ) -> list[Problem]:
        """The record against its protocol's ``budget`` (its stage already checked to be
        that budget's) and against its own arithmetic: the curves' schedule, the tasks it
        names, every aggregate recomputed from the per-task numbers (``learns``: whether
        its method trains; one that does not is evaluated once, at 0)."""
        raise NotImplementedError

    def _summary(self, head: str) -> list[str]:
        raise NotImplementedError

    # what follows from those
    def stage_curves(self) -> dict[str, tuple[EvalPoint, ...]]:
        return {name: stage.curve for name, stage in self.stages().items()}

    def success_auc(self) -> float:
        """:func:`success_auc` of its stages, averaged (over the targets of a transfer)."""
        areas = [stage.success_auc for stage in self.stages().values()]
        return sum(areas) / len(areas)

    def summary_lines(self, path: str | Path | None = None) -> list[str]:
        """What it found, as the lines a run prints at its end; with ``path``, a last line
        naming the record's file."""
        head = f"{self.protocol_name} / {self.method_name} / seed {self.seed}"
        return self._summary(head) + ([] if path is None else [f"result record: {path}"])


@dataclass(frozen=True, kw_only=True)
class MtrlRecord(Record):
    """A multi-task run: one stage, its curve over the task set and the final success."""

    KIND: ClassVar[str] = "mtrl"
    SCORE: ClassVar[str] = "final success per task"

    kind: str = param(KIND, help="'mtrl'")
    env: MtrlEnv = param(help="the task set's env")
    curve: Curve = param(help="its evaluations")
    metrics: MtrlMetrics = param(help="the final policy's success")

    @property
    def targets(self) -> tuple[TargetResult, ...]:
        return ()

    def stages(self) -> dict[str, StageResult]:
        return {MTRL_STAGE: StageResult(MTRL_STAGE, "", self.curve)}

    def stage_env(self, stage: str) -> StageEnv:
        tasks = self.env.tasks
        return StageEnv(self.env.id, tasks, {}, tasks, "mtrl")

    def scores(self) -> dict[str, float]:
        return {task: float(rate) for task, rate in self.metrics.success.items()}

    def multitask_runs(self, run_dir: Path) -> list[MultitaskRun]:
        return [MultitaskRun(Path(run_dir), self.env.tasks, self.protocol_name)]

    def protocol_problems(self, protocol: ProtocolCard, budget: str, learns: bool
                          ) -> list[Problem]:
        from taco_bench.cards.tasksets import load_task_set

        full = protocol.budget(budget)
        curve, metrics = self.curve, self.metrics
        problems = _schedule(curve, full.train, "curve", full.train.total_env_steps, learns)
        tasks = set(load_task_set(protocol.task_set).tasks)
        if set(metrics.success) != tasks:
            problems.append(("metrics.success", f"names other tasks than {protocol.task_set}'s"))
        if dict(metrics.success) != dict(curve[-1].success):
            problems.append(("metrics.success", "differs from the curve's last evaluation"))
        rates = list(metrics.success.values())
        mean = sum(rates) / len(rates) if rates else float("nan")
        if not abs(mean - metrics.mean_success) <= TOLERANCE:
            problems.append(("metrics.mean_success", f"is {metrics.mean_success}, and its "
                             f"per-task numbers give {mean}"))
        episodes = full.train.eval_episodes_per_task
        for i, point in enumerate(curve):
            problems += _whole_episodes(point.success, episodes, f"curve[{i}].success")
        return problems

    def _summary(self, head: str) -> list[str]:
        final = self.curve[-1]
        return [f"{head}: mean success {self.metrics.mean_success:.3f} at "
                f"{final.env_steps} env steps",
                *(f"  {task:<22} {rate:.3f}" for task, rate in self.metrics.success.items())]


@dataclass(frozen=True, kw_only=True)
class TransferRecord(Record):
    """A transfer run: one stage per target, each from its source (or from scratch),
    with n (env steps to the success threshold) and the costs against SAC-scratch."""

    KIND: ClassVar[str] = "transfer"
    SCORE: ClassVar[str] = "final success per target"

    kind: str = param(KIND, help="'transfer'")
    # the source stage as the run resolved it (a plain card form, like ``stage``)
    source_stage: Mapping[str, Any] | None = param(help="the source runs' stage, or null")
    transfer_mode: str = param(help="'finetune' or 'fixed_phi'")
    success_threshold: float = param(help="the mean success a target must reach")
    targets: Annotated[tuple[TargetResult, ...], _check_targets] = param(
        help="each target, in the protocol's order")

    def stages(self) -> dict[str, StageResult]:
        return {target.task: StageResult(target.task, target.task, target.curve, target.n)
                for target in self.targets}

    def stage_env(self, stage: str) -> StageEnv:
        target = next(target for target in self.targets if target.task == stage)
        source = target.source_run
        agent_tasks = (stage,) if source is None else (*source.tasks, stage)
        return StageEnv(target.env.id, (stage,), target.env.kwargs, agent_tasks, "target")

    def scores(self) -> dict[str, float]:
        return {target.task: float(target.final_success) for target in self.targets}

    def multitask_runs(self, run_dir: Path) -> list[MultitaskRun]:
        return [MultitaskRun(Path(source.dir), source.tasks, f"source {source.task_set}")
                for source in (target.source_run for target in self.targets) if source]

    def protocol_problems(self, protocol: ProtocolCard, budget: str, learns: bool
                          ) -> list[Problem]:
        from taco_bench.cards.tasksets import load_task_set
        from taco_bench.records.measures import seed_transfer_costs, steps_to_threshold

        full = protocol.budget(budget)
        problems: list[Problem] = []
        if to_plain(self.source_stage) != (None if full.source is None
                                           else to_plain(full.source)):
            problems.append(("source_stage", f"is not {protocol.name}'s {budget} source stage"))
        expected = {(pair.source, task) for pair in protocol.transfers
                    for task in load_task_set(pair.targets).tasks[: full.max_targets]}
        if {(target.source, target.task) for target in self.targets} != expected:
            problems.append(("targets", f"are not {protocol.name}'s {len(expected)} "
                             "(source, target) pairs"))
        mode, threshold = self.transfer_mode, self.success_threshold
        if threshold != protocol.success_threshold or mode != protocol.transfer_mode:
            problems.append(("success_threshold", "or transfer_mode is not the protocol's"))
        episodes, cap = full.train.eval_episodes_per_task, full.train.total_env_steps
        for i, target in enumerate(self.targets):
            field, curve = f"targets[{i}]", target.curve
            if target.step_cap != cap:
                problems.append((f"{field}.step_cap", f"is {target.step_cap}, the cap is {cap}"))
            means = [point.mean_success for point in curve]
            n = steps_to_threshold([p.env_steps for p in curve], means, threshold, cap)
            n = None if math.isnan(n) else int(n)
            if target.n != n or target.reached != (n is not None):
                problems.append((f"{field}.n", f"is {target.n}, and its curve gives "
                                 f"{'not reached' if n is None else n}"))
            # a finetune stops at the threshold
            end = n if (mode == "finetune" and n is not None) else cap
            problems += _schedule(curve, full.train, f"{field}.curve", end, learns)
            if not abs(means[-1] - target.final_success) <= TOLERANCE:
                problems.append((f"{field}.final_success", f"is {target.final_success}, and "
                                 f"its curve's last evaluation gives {means[-1]}"))
            for j, point in enumerate(curve):
                problems += _whole_episodes(point.success, episodes, f"{field}.curve[{j}]")
            if target.scratch is not None:
                cost, relative = seed_transfer_costs(target.n, target.scratch.n)
                for key, value in (("transfer_cost", cost), ("relative_transfer_cost", relative)):
                    if getattr(target, key) != value:
                        problems.append((f"{field}.{key}", f"is {getattr(target, key)}, and n "
                                         f"and SAC-scratch's n give {value}"))
        return problems

    def _summary(self, head: str) -> list[str]:
        threshold = self.success_threshold
        lines = [f"{head}: success threshold {threshold}"]
        for target in self.targets:
            lines += target_lines(target, self.method_name, threshold)
        return lines


RECORD_TYPES: dict[str, type[Record]] = {kind.KIND: kind for kind in (MtrlRecord, TransferRecord)}
# A record, or its JSON object (read back as the record, validated). Open: JSON from a
# file or a test, before it is a record.
RecordLike = Record | Mapping[str, Any]


def record_type(kind: str) -> type[Record]:
    """The record type of a protocol kind ('mtrl' or 'transfer')."""
    return RECORD_TYPES[kind]


def as_record(record: RecordLike, source: str | Path = "<record>") -> Record:
    """``record`` as its type: itself, or its JSON object read (and so validated)."""
    return record if isinstance(record, Record) else Record.from_json(record, source)


def _kinds() -> str:
    return " or ".join(f"'{kind}'" for kind in RECORD_TYPES)


# -- files ----------------------------------------------------------------------------------
def record_text(record: RecordLike) -> str:
    """A record's file: its JSON with sorted keys (one record, one text, whoever writes it)."""
    data = record.to_json() if isinstance(record, Record) else record
    return json.dumps(data, indent=2, sort_keys=True) + "\n"


def write_record(path: Path, record: Record) -> None:
    """Write ``record`` once it reads back as itself: what is written is what a reader
    of the file accepts (a record the runner built wrong fails here, not at submit)."""
    data = record.to_json()
    Record.from_json(data, path)
    atomic_write_bytes(Path(path), record_text(data).encode())


def load_record(path: Path) -> Record:
    """The record in a file, validated (a ResultError names the file and the field):
    read within the limits of :mod:`taco_bench.store.reading` (a regular file, its
    size, its JSON's depth and numbers)."""
    try:
        data = load_json(path, "result record")
    except InputFileError as err:
        raise ResultError(path, "", err.reason) from None
    except OSError as err:
        raise ResultError(path, "", f"cannot be read ({err.strerror or err})") from None
    return Record.from_json(data, path)


def read_record(path: Path) -> dict[str, Any]:  # the JSON object: open by nature
    """The JSON object of :func:`load_record`, for code that holds records as JSON."""
    return load_record(path).to_json()


def validate_record(record: Any, source: str = "<record>") -> None:
    """Raise a ResultError naming the first field of ``record`` that is not as the schema
    says, with the reason."""
    Record.from_json(record, source)


# -- against the protocol -------------------------------------------------------------------
def _whole_episodes(success: Mapping[str, float], episodes: int, field: str
                    ) -> list[Problem]:
    return [(f"{field}.{task}", f"{rate} is not a whole number of its {episodes} "
             "evaluation episodes") for task, rate in success.items()
            if abs(rate * episodes - round(rate * episodes)) > 1e-6]


def _schedule(curve: tuple[EvalPoint, ...], stage: Stage, field: str, end: int,
              learns: bool = True) -> list[Problem]:
    steps = [point.env_steps for point in curve]
    if not learns:
        return [] if steps == [0] else [(field, "a method that does not learn is evaluated "
                                         "once, at 0 env steps")]
    problems = []
    if steps[-1] != end:
        problems.append((field, f"ends at {steps[-1]} env steps; this stage ends at {end}"))
    off = [s for s in steps if s % stage.eval_interval and s != end]
    if off:
        problems.append((field, f"evaluates at {off[0]} env steps, off the protocol's "
                         f"schedule (every {stage.eval_interval})"))
    return problems

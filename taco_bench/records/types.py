"""Result records as types: one class per kind of run, over the JSON object it is.

A record is one JSON object per run (a run folder's ``result.json``; once submitted,
``results/<protocol>/<method>/seed-<n>.json``). :class:`MtrlRecord` and
:class:`TransferRecord` hold that object as read, untouched, so that a record read
and written again is the same bytes, and answer what every consumer asks of a record
whatever its kind: its stages and their curves, how to evaluate a stage's policy
again, its scores for the statistics, its transfer targets (an MTRL run has none),
the multi-task runs its policies rest on, its summary, and whether it agrees with its
protocol card. What differs between the kinds is written here, once: a consumer asks
the record and never reads its ``kind``. A metric derived from the curves is a
function here and a method on :class:`StageResult` or :class:`Record`
(:func:`success_auc` is one).

:meth:`Record.from_json` validates: it raises :class:`ResultError` naming the field
and the reason, and never uses ``assert``, so that it holds under ``python -O`` too.
:func:`as_record` gives the type without validating, for an object already checked or
still being built (the runner asks a record's body for its stages before it is whole).
"""

from __future__ import annotations

import copy
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

from taco_bench.cards.protocols import BUDGETS
from taco_bench.records.times import check_times
from taco_bench.store.atomic import atomic_write_bytes
from taco_bench.store.reading import InputFileError, load_json
from taco_bench.store.run_files import METRICS, MTRL_STAGE, POLICY

if TYPE_CHECKING:
    from taco_bench.cards.protocols import ProtocolCard, Stage

# 2: records carry evidence (hashes of each stage's metrics and policy); 3: and of the
# policies of a few evenly spaced evaluation points of each stage (snapshots)
SCHEMA_VERSION = 3
READABLE_VERSIONS = (1, 2, 3)  # 1 and 2 read on (the board marks them); submit needs 3
SCRATCH_LABEL = "SAC-scratch"  # the transfer baseline, as the paper names it
STAGE_FILES = {"metrics": METRICS, "policy": POLICY}  # what a record's evidence hashes
TOLERANCE = 1e-9  # aggregates are means of a few numbers: recomputed, they agree to this

Curve = list[dict[str, Any]]  # [{"env_steps": int, "success": {task: rate}}], as stored
Problem = tuple[str, str]  # (field, reason)


class ResultError(ValueError):
    """A result record is malformed; names the file, the field and the reason."""

    def __init__(self, source: str | Path, field: str, reason: str):
        self.source, self.field, self.reason = str(source), field, reason
        super().__init__(f"{source}: {field}: {reason}")


# -- curves ---------------------------------------------------------------------------------
def mean_success(point: Mapping[str, Any]) -> float:
    """An evaluation's success rate averaged over its tasks."""
    rates = list(point["success"].values())
    return sum(rates) / len(rates)


def success_auc(curve: Curve) -> float:
    """The area under a curve's mean success over env steps (trapezoid rule) divided by
    the env steps it spans: the stage's average success, in [0, 1], which rewards
    learning early where the final success cannot tell. A curve of one evaluation (a
    method that does not learn) spans nothing: its value is that evaluation's."""
    steps = [point["env_steps"] for point in curve]
    means = [mean_success(point) for point in curve]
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
    curve: Curve
    reached_at: int | None = None  # a target's n: its first evaluation >= the threshold

    @property
    def final_success(self) -> Mapping[str, float]:
        """Per-task success of the stage's final policy (its curve's last evaluation)."""
        return self.curve[-1]["success"]

    @property
    def mean_curve(self) -> list[tuple[int, float]]:
        """(env steps, success averaged over the stage's tasks) at each evaluation."""
        return [(point["env_steps"], mean_success(point)) for point in self.curve]

    @property
    def success_auc(self) -> float:
        return success_auc(self.curve)


@dataclass(frozen=True)
class StageEnv:
    """What evaluating a stage's policy again needs: the env and tasks it was evaluated
    on, and the tasks its agent was built for."""

    env: Mapping[str, Any]  # the env spec as recorded: its id, episode length, ...
    tasks: tuple[str, ...]
    kwargs: Mapping[str, Any]
    agent_tasks: tuple[str, ...]  # a target's agent from a source: its tasks, then the target
    role: str  # what the stage was in its run: "mtrl", or a transfer's "target"


@dataclass(frozen=True)
class MultitaskRun:
    """A run that trained on several tasks at once: an MTRL record's own run, or the
    source run a transfer target started from (what a figure of learned w shows)."""

    folder: Path
    tasks: tuple[str, ...]
    name: str  # how a figure names it: the protocol, or 'source <task set>'


@dataclass(frozen=True)
class TargetResult:
    """One target of a transfer record, over its JSON object."""

    data: Mapping[str, Any]

    @property
    def task(self) -> str:
        return self.data["task"]

    @property
    def source(self) -> str:
        return self.data["source"]

    @property
    def reached(self) -> bool:
        return self.data["reached"]

    @property
    def n(self) -> int | None:
        """Env steps to the success threshold; None if it was not reached."""
        return self.data["n"]

    @property
    def step_cap(self) -> int:
        return self.data["step_cap"]

    @property
    def final_success(self) -> float:
        return self.data["final_success"]

    @property
    def curve(self) -> Curve:
        return self.data["curve"]

    @property
    def source_run(self) -> Mapping[str, Any] | None:
        return self.data.get("source_run")

    @property
    def scratch(self) -> Mapping[str, Any] | None:
        """SAC-scratch's n and reached on this target (not in SAC-scratch's own record)."""
        return self.data.get("scratch")

    def stage(self) -> StageResult:
        return StageResult(self.task, self.task, self.curve, self.n)


# -- the record types -----------------------------------------------------------------------
@dataclass(frozen=True)
class Record:
    """A result record of either kind, over its JSON object (never changed)."""

    data: Mapping[str, Any]
    KIND: ClassVar[str]  # its "kind" in the JSON
    SCORE: ClassVar[str]  # what one score of it is (the statistics' and the figures' words)

    @classmethod
    def from_json(cls, data: Any, source: str | Path = "<record>") -> Record:
        """The record of the kind ``data`` says, once it is valid (else a ResultError)."""
        validate_record(data, str(source))
        record = as_record(data)
        if not isinstance(record, cls):
            raise ResultError(source, "kind", f"expected '{cls.KIND}', got '{record.KIND}'")
        return record

    def to_json(self) -> dict[str, Any]:
        """The JSON object, exactly as read (a copy: the record stays as it was)."""
        return copy.deepcopy(dict(self.data))

    def dumps(self) -> str:
        return record_text(self.data)

    # what every record holds
    @property
    def schema_version(self) -> int:
        return self.data["schema_version"]

    @property
    def protocol_name(self) -> str:
        return self.data["protocol"]["name"]

    @property
    def protocol_hash(self) -> str:
        return self.data["protocol"]["hash"]

    @property
    def method_name(self) -> str:
        return self.data["method"]["name"]

    @property
    def method_hash(self) -> str:
        return self.data["method"]["hash"]

    @property
    def seed(self) -> int:
        return self.data["seed"]

    @property
    def budget(self) -> str:
        return self.data["budget"]

    @property
    def device(self) -> str:
        return self.data["device"]

    @property
    def stage(self) -> Mapping[str, Any]:
        """The stage it trained, as its card gives it (each target's, for a transfer)."""
        return self.data["stage"]

    @property
    def evidence(self) -> Mapping[str, Any] | None:
        return self.data.get("evidence")

    @property
    def targets(self) -> tuple[TargetResult, ...]:
        """Its transfer targets, in order; an MTRL run has none."""
        return ()

    # what every kind answers its own way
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

    @classmethod
    def _validate_body(cls, record: Mapping[str, Any], source: str) -> None:
        raise NotImplementedError

    # what follows from those
    def stage_curves(self) -> dict[str, Curve]:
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


@dataclass(frozen=True)
class MtrlRecord(Record):
    """A multi-task run: one stage, its curve over the task set and the final success."""

    KIND: ClassVar[str] = "mtrl"
    SCORE: ClassVar[str] = "final success per task"

    def stages(self) -> dict[str, StageResult]:
        return {MTRL_STAGE: StageResult(MTRL_STAGE, "", self.data["curve"])}

    def stage_env(self, stage: str) -> StageEnv:
        env = self.data["env"]
        tasks = tuple(env["tasks"])
        return StageEnv(env, tasks, {}, tasks, "mtrl")

    def scores(self) -> dict[str, float]:
        return {task: float(rate) for task, rate in self.data["metrics"]["success"].items()}

    def multitask_runs(self, run_dir: Path) -> list[MultitaskRun]:
        return [MultitaskRun(Path(run_dir), tuple(self.data["env"]["tasks"]), self.protocol_name)]

    def protocol_problems(self, protocol: ProtocolCard, budget: str, learns: bool
                          ) -> list[Problem]:
        from taco_bench.cards.tasksets import load_task_set

        full = protocol.budget(budget)
        curve, metrics = self.data["curve"], self.data["metrics"]
        problems = _schedule(curve, full.train, "curve", full.train.total_env_steps, learns)
        tasks = set(load_task_set(protocol.task_set).tasks)
        if set(metrics["success"]) != tasks:
            problems.append(("metrics.success", f"names other tasks than {protocol.task_set}'s"))
        if metrics["success"] != curve[-1]["success"]:
            problems.append(("metrics.success", "differs from the curve's last evaluation"))
        rates = list(metrics["success"].values())
        mean = sum(rates) / len(rates) if rates else float("nan")
        if not abs(mean - metrics["mean_success"]) <= TOLERANCE:
            problems.append(("metrics.mean_success", f"is {metrics['mean_success']}, and its "
                             f"per-task numbers give {mean}"))
        episodes = full.train.eval_episodes_per_task
        for i, point in enumerate(curve):
            problems += _whole_episodes(point["success"], episodes, f"curve[{i}].success")
        return problems

    def _summary(self, head: str) -> list[str]:
        metrics = self.data["metrics"]
        final = self.data["curve"][-1]
        return [f"{head}: mean success {metrics['mean_success']:.3f} at "
                f"{final['env_steps']} env steps",
                *(f"  {task:<22} {rate:.3f}" for task, rate in metrics["success"].items())]

    @classmethod
    def _validate_body(cls, record: Mapping[str, Any], source: str) -> None:
        _require(record, "env", dict, source)
        _curve(record.get("curve"), source, "curve")
        metrics = _require(record, "metrics", dict, source)
        success = _require(metrics, "success", dict, source, "metrics.")
        if not success:
            raise ResultError(source, "metrics.success", "no tasks")
        for task, rate in success.items():
            _rate(rate, source, f"metrics.success.{task}")
        _rate(_require(metrics, "mean_success", float, source, "metrics."), source,
              "metrics.mean_success")


@dataclass(frozen=True)
class TransferRecord(Record):
    """A transfer run: one stage per target, each from its source (or from scratch),
    with n (env steps to the success threshold) and the costs against SAC-scratch."""

    KIND: ClassVar[str] = "transfer"
    SCORE: ClassVar[str] = "final success per target"

    @property
    def targets(self) -> tuple[TargetResult, ...]:
        return tuple(TargetResult(target) for target in self.data["targets"])

    @property
    def success_threshold(self) -> float:
        return self.data["success_threshold"]

    def stages(self) -> dict[str, StageResult]:
        return {target.task: target.stage() for target in self.targets}

    def stage_env(self, stage: str) -> StageEnv:
        target = next(target for target in self.targets if target.task == stage)
        source = target.source_run
        env = target.data["env"]
        agent_tasks = (stage,) if source is None else (*source["tasks"], stage)
        return StageEnv(env, (stage,), env["kwargs"], agent_tasks, "target")

    def scores(self) -> dict[str, float]:
        return {target.task: float(target.final_success) for target in self.targets}

    def multitask_runs(self, run_dir: Path) -> list[MultitaskRun]:
        return [MultitaskRun(Path(source["dir"]), tuple(source["tasks"]),
                             f"source {source['task_set']}")
                for source in (target.source_run for target in self.targets) if source]

    def protocol_problems(self, protocol: ProtocolCard, budget: str, learns: bool
                          ) -> list[Problem]:
        from taco_bench.cards.schema import to_plain
        from taco_bench.cards.tasksets import load_task_set
        from taco_bench.records.protocol_metrics import seed_transfer_costs, steps_to_threshold

        full = protocol.budget(budget)
        problems: list[Problem] = []
        if self.data.get("source_stage") != (None if full.source is None
                                             else to_plain(full.source)):
            problems.append(("source_stage", f"is not {protocol.name}'s {budget} source stage"))
        expected = {(pair.source, task) for pair in protocol.transfers
                    for task in load_task_set(pair.targets).tasks[: full.max_targets]}
        if {(target.source, target.task) for target in self.targets} != expected:
            problems.append(("targets", f"are not {protocol.name}'s {len(expected)} "
                             "(source, target) pairs"))
        mode, threshold = self.data["transfer_mode"], self.success_threshold
        if threshold != protocol.success_threshold or mode != protocol.transfer_mode:
            problems.append(("success_threshold", "or transfer_mode is not the protocol's"))
        episodes, cap = full.train.eval_episodes_per_task, full.train.total_env_steps
        for i, target in enumerate(self.targets):
            field, curve = f"targets[{i}]", target.curve
            if target.step_cap != cap:
                problems.append((f"{field}.step_cap", f"is {target.step_cap}, the cap is {cap}"))
            means = [mean_success(point) for point in curve]
            n = steps_to_threshold([p["env_steps"] for p in curve], means, threshold, cap)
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
                problems += _whole_episodes(point["success"], episodes, f"{field}.curve[{j}]")
            if target.scratch is not None:
                cost, relative = seed_transfer_costs(target.n, target.scratch["n"])
                for key, value in (("transfer_cost", cost), ("relative_transfer_cost", relative)):
                    if target.data.get(key) != value:
                        problems.append((f"{field}.{key}", f"is {target.data.get(key)}, and n "
                                         f"and SAC-scratch's n give {value}"))
        return problems

    def _summary(self, head: str) -> list[str]:
        threshold = self.success_threshold
        lines = [f"{head}: success threshold {threshold}"]
        for target in self.targets:
            lines += _target_lines(target, self.method_name, threshold)
        return lines

    @classmethod
    def _validate_body(cls, record: Mapping[str, Any], source: str) -> None:
        targets = _require(record, "targets", list, source)
        if not targets:
            raise ResultError(source, "targets", "no targets")
        for i, target in enumerate(targets):
            prefix = f"targets[{i}]."
            _require(target, "task", str, source, prefix)
            _require(target, "source", str, source, prefix)
            _require(target, "env", dict, source, prefix)
            reached = _require(target, "reached", bool, source, prefix)
            n = target.get("n")
            if reached and not (isinstance(n, int) and not isinstance(n, bool) and n >= 0):
                raise ResultError(source, f"{prefix}n", "a reached target needs n >= 0")
            if not reached and n is not None:
                raise ResultError(source, f"{prefix}n", "n must be null when not reached")
            cap = _require(target, "step_cap", int, source, prefix)
            if reached and n > cap:
                raise ResultError(source, f"{prefix}n", f"n={n} exceeds the step cap {cap}")
            _rate(_require(target, "final_success", float, source, prefix), source,
                  f"{prefix}final_success")
            _curve(target.get("curve"), source, f"{prefix}curve")


RECORD_TYPES: dict[str, type[Record]] = {kind.KIND: kind for kind in (MtrlRecord, TransferRecord)}
RecordLike = Record | Mapping[str, Any]  # a record, or its JSON object


def record_type(kind: str) -> type[Record]:
    """The record type of a protocol kind ('mtrl' or 'transfer')."""
    return RECORD_TYPES[kind]


def as_record(record: RecordLike) -> Record:
    """``record`` as its type, without validating it (see :meth:`Record.from_json`)."""
    if isinstance(record, Record):
        return record
    kind = record.get("kind")
    if kind not in RECORD_TYPES:
        raise ResultError("<record>", "kind", f"expected {_kinds()}, got {kind!r}")
    return RECORD_TYPES[kind](record)


def _kinds() -> str:
    return " or ".join(f"'{kind}'" for kind in RECORD_TYPES)


# -- files ----------------------------------------------------------------------------------
def record_text(record: RecordLike) -> str:
    """A record's file: its JSON with sorted keys (one record, one text, whoever writes it)."""
    data = record.data if isinstance(record, Record) else record
    return json.dumps(data, indent=2, sort_keys=True) + "\n"


def write_record(path: Path, record: RecordLike) -> None:
    data = record.data if isinstance(record, Record) else record
    validate_record(data, str(path))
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


def read_record(path: Path) -> dict[str, Any]:
    """The JSON object of :func:`load_record`, for code that holds records as JSON."""
    return dict(load_record(path).data)


# -- validation -----------------------------------------------------------------------------
def _require(record: Mapping[str, Any], key: str, kind: type | tuple[type, ...], source: str,
             prefix: str = "") -> Any:
    path = f"{prefix}{key}"
    if not isinstance(record, Mapping):
        raise ResultError(source, prefix.rstrip(".") or "(top)", "expected an object")
    if key not in record:
        raise ResultError(source, path, "missing")
    value = record[key]
    if kind is float:
        kind = (int, float)
    if not isinstance(value, kind) or (isinstance(value, bool) and kind in (int, (int, float))):
        names = kind.__name__ if isinstance(kind, type) else "/".join(k.__name__ for k in kind)
        raise ResultError(source, path, f"expected {names}, got {type(value).__name__}")
    return value


def _rate(value: Any, source: str, path: str) -> None:
    if value is None:
        return
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not (
            math.isfinite(value) and 0.0 <= value <= 1.0):
        raise ResultError(source, path, f"a success rate must be in [0, 1], got {value!r}")


def _curve(curve: Any, source: str, path: str) -> None:
    if not isinstance(curve, list) or not curve:
        raise ResultError(source, path, "expected a non-empty list of evaluations")
    previous = -1
    for i, point in enumerate(curve):
        steps = _require(point, "env_steps", int, source, f"{path}[{i}].")
        if steps < previous:
            raise ResultError(source, f"{path}[{i}].env_steps", "evaluations must be in order")
        previous = steps
        success = _require(point, "success", dict, source, f"{path}[{i}].")
        for task, rate in success.items():
            _rate(rate, source, f"{path}[{i}].success.{task}")


def _digest(digest: Any, source: str, field: str) -> None:
    if digest is not None and not (isinstance(digest, str) and digest.startswith("sha256:")
                                   and len(digest) == 71):
        raise ResultError(source, field, "expected sha256:<64 hex digits> or null")


def validate_record(record: Any, source: str = "<record>") -> None:
    """Raise a ResultError naming the first field of ``record`` that is not as the schema
    says, with the reason."""
    if not isinstance(record, Mapping):
        raise ResultError(source, "(top)", "a result record is a JSON object")
    version = _require(record, "schema_version", int, source)
    if version not in READABLE_VERSIONS:
        readable = " or ".join(map(str, READABLE_VERSIONS))
        raise ResultError(source, "schema_version", f"this taco-bench reads version "
                          f"{readable}, got {version}")
    if version >= 2:
        evidence = _require(record, "evidence", dict, source)
        for stage, files in evidence.items():
            for name in STAGE_FILES:
                digest = _require(files, name, (str, type(None)), source, f"evidence.{stage}.")
                _digest(digest, source, f"evidence.{stage}.{name}")
            if version >= 3:
                snapshots = _require(files, "snapshots", dict, source, f"evidence.{stage}.")
                for step, digest in snapshots.items():
                    field = f"evidence.{stage}.snapshots.{step}"
                    if not step.isdigit():
                        raise ResultError(source, field, "expected env steps as the key")
                    _digest(digest, source, field)
    kind = _require(record, "kind", str, source)
    if kind not in RECORD_TYPES:
        raise ResultError(source, "kind", f"expected {_kinds()}, got {kind!r}")
    for block, fields in (("protocol", ("name", "hash")), ("method", ("name", "hash"))):
        value = _require(record, block, dict, source)
        for name in fields:
            _require(value, name, str, source, f"{block}.")
    _require(record["protocol"], "version", int, source, "protocol.")
    _require(record["method"], "distribution", str, source, "method.")
    budget = _require(record, "budget", str, source)
    if budget not in BUDGETS:
        expected = " or ".join(f"'{name}'" for name in BUDGETS)
        raise ResultError(source, "budget", f"expected {expected}, got '{budget}'")
    seed = _require(record, "seed", int, source)
    if seed < 0:
        raise ResultError(source, "seed", "must be >= 0")
    overridden = _require(record, "overridden", bool, source)
    overrides = _require(record, "overrides", dict, source)
    if overrides and not overridden:
        raise ResultError(source, "overridden", f"is false, and overrides lists "
                          f"{', '.join(sorted(overrides))}: a run with --set values is "
                          "overridden (the record was edited)")
    versions = _require(record, "versions", dict, source)
    for package in ("taco-bench", "torch", "metaworld", "mujoco", "gymnasium", "numpy"):
        if package not in versions:
            raise ResultError(source, f"versions.{package}", "missing")
    _require(record, "git", dict, source)
    _require(record, "device", str, source)
    wall = _require(record, "wall_time", float, source)
    created = _require(record, "created", str, source)
    for field, reason in check_times(created, wall):
        raise ResultError(source, field, reason)
    RECORD_TYPES[kind]._validate_body(record, source)


# -- against the protocol -------------------------------------------------------------------
def _whole_episodes(success: Mapping[str, float], episodes: int, field: str
                    ) -> list[Problem]:
    return [(f"{field}.{task}", f"{rate} is not a whole number of its {episodes} "
             "evaluation episodes") for task, rate in success.items()
            if abs(rate * episodes - round(rate * episodes)) > 1e-6]


def _schedule(curve: Curve, stage: Stage, field: str, end: int, learns: bool = True
              ) -> list[Problem]:
    steps = [point["env_steps"] for point in curve]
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


# -- the summary a run prints -----------------------------------------------------------------
def _reach(reached: bool, n: int | None, cap: int, threshold: float) -> str:
    """One side's n and alpha on a target. alpha is the fraction of seeds that reached
    the threshold; a record is one seed, so it is 1 or 0 (the leaderboard averages it)."""
    if reached:
        return f"n = {n:,} env steps, alpha 1"
    return f"did not reach {threshold} in {cap:,} env steps, alpha 0"


def _number(value: float | None) -> str:
    # None only in a record edited by hand (submit refuses it): said, not a traceback
    return "undefined" if value is None else f"{value:.3f}"


def _cost_lines(target: TargetResult, scratch: Mapping[str, Any], method: str,
                threshold: float) -> list[str]:
    """The two costs with the numbers they come from, or in one short reason each why
    they are undefined (records/protocol_metrics.py: a cost needs n, and n needs the
    threshold reached)."""
    ran, base = target.reached, scratch["reached"]
    if not ran and not base:
        return [f"transfer costs undefined: neither reached {threshold}"]
    relative = _number(target.data["relative_transfer_cost"])
    if ran and base:  # n / n_scratch, and (n / alpha) / (n_scratch / alpha_scratch)
        n, n_scratch = target.n, scratch["n"]
        return [f"transfer cost {_number(target.data['transfer_cost'])} = {n:,} / {n_scratch:,}",
                f"relative transfer cost {relative} = ({n:,} / 1) / ({n_scratch:,} / 1)"]
    missing, other = (method, SCRATCH_LABEL) if not ran else (SCRATCH_LABEL, method)
    return [f"transfer cost undefined: {missing} did not reach {threshold}",
            f"relative transfer cost {relative}: {missing} did not reach {threshold}, "
            f"{other} did"]


def _target_lines(target: TargetResult, method: str, threshold: float) -> list[str]:
    cap = target.step_cap
    width = max(len(method), len(SCRATCH_LABEL)) + 2
    lines = [f"  {target.source} -> {target.task}: final success {target.final_success:.3f}",
             f"    {method:<{width}}{_reach(target.reached, target.n, cap, threshold)}"]
    scratch = target.scratch
    if scratch is not None:
        lines.append(f"    {SCRATCH_LABEL:<{width}}"
                     f"{_reach(scratch['reached'], scratch['n'], cap, threshold)}")
        lines += [f"    {line}" for line in _cost_lines(target, scratch, method, threshold)]
    return lines

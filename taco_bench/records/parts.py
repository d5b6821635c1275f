"""The parts of a result record, declared once: each is the writer, the reader and the
validator of its piece of a record's JSON (:mod:`taco_bench.cards.schema` builds and
writes them, in the records' words: :data:`RECORD_WORDS`).

A field's type says what the JSON holds; ``Annotated[..., check]`` adds what a type
cannot say (a rate within [0, 1], a sha256 digest, evaluations in order), and a part's
``validate`` what ties its fields together (a reached target has its n). A key a record
leaves out while it holds its default is declared ``absent_at_default`` (or
``absent_when`` a sibling says so: a target's costs beside no SAC-scratch result), so
that a record read and written again is the same bytes.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, ClassVar

from taco_bench.cards.plan import EnvKwargs, Role
from taco_bench.cards.protocols import BUDGETS
from taco_bench.cards.schema import (
    CardError,
    Table,
    build,
    content_hash,
    param,
    record_words,
    to_plain,
)
from taco_bench.records.provenance import PINNED


class ResultError(CardError):
    """A result record is malformed; names the file, the field and the reason."""

    def __init__(self, source: str | Path, field: str, reason: str):
        super().__init__(source, field, reason)
        # a record's error names its field even when the field is the whole record
        self.args = (f"{source}: {field}: {reason}",)


RECORD_WORDS = record_words(ResultError)
Problem = tuple[str, str]  # (field, reason)


# -- checks of one value (run once it has its type) ------------------------------------------
def check_rate(value: float, source: str, path: str) -> None:
    if not (math.isfinite(value) and 0.0 <= value <= 1.0):
        raise ResultError(source, path, f"a success rate must be in [0, 1], got {value!r}")


def check_digest(digest: str | None, source: str, path: str) -> None:
    if digest is not None and not (digest.startswith("sha256:") and len(digest) == 71):
        raise ResultError(source, path, "expected sha256:<64 hex digits> or null")


def check_curve(curve: tuple[EvalPoint, ...], source: str, path: str) -> None:
    if not curve:
        raise ResultError(source, path, "expected a non-empty list of evaluations")
    for i, (before, point) in enumerate(itertools.pairwise(curve), start=1):
        if point.env_steps < before.env_steps:
            raise ResultError(source, f"{path}[{i}].env_steps", "evaluations must be in order")


def check_tasks(success: Mapping[str, float], source: str, path: str) -> None:
    if not success:
        raise ResultError(source, path, "no tasks")


Rate = Annotated[float, check_rate]
Digest = Annotated[str | None, check_digest]


# -- an evaluation, and a curve of them ------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class EvalPoint:
    """One evaluation of a stage's policy, as a record keeps it."""

    env_steps: int = param(help="env steps trained when it was evaluated")
    success: Mapping[str, Rate] = param(help="success rate per task evaluated")

    @property
    def mean_success(self) -> float:
        """Its success averaged over its tasks."""
        rates = list(self.success.values())
        return sum(rates) / len(rates)


Curve = Annotated[tuple[EvalPoint, ...], check_curve]


# -- what every record names ----------------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class StageFiles:
    """The sha256 of a stage's files (None for one its folder lacked): the evidence."""

    metrics: Digest = param(help="its metrics.jsonl")
    policy: Digest = param(help="its final policy")
    snapshots: Mapping[str, Digest] | None = param(
        None, absent_at_default=True,
        help="env steps -> the policy kept at that evaluation (schema version 3 on)")

    def validate(self, source: str) -> None:
        for step in self.snapshots or {}:
            if not step.isdigit():
                raise ResultError(source, f"snapshots.{step}", "expected env steps as the key")


@dataclass(frozen=True, kw_only=True)
class ProtocolRef:
    name: str = param(help="the protocol card's name")
    version: int = param(help="its version")
    hash: str = param(help="its content hash")


@dataclass(frozen=True, kw_only=True)
class MethodRef:
    """The method a run ran: a record names it, and each stage's header with its card."""

    name: str = param(help="the method's name")
    hash: str = param(help="its card's content hash")
    distribution: str = param(help="the Python distribution it came from")
    # The card's plain form is open data here: admission checks it against the card the
    # hash names (runner/admission.py), not this declaration.
    card: Table | None = param(None, absent_at_default=True, help="its card, resolved")


@dataclass(frozen=True, kw_only=True)
class CardRef:
    card: str = param(help="the card's name")
    hash: str = param(help="its content hash")


@dataclass(frozen=True, kw_only=True)
class GitState:
    commit: str | None = param(help="the checkout's commit (null outside a checkout)")
    dirty: bool | None = param(help="whether it had uncommitted changes")


@dataclass(frozen=True, kw_only=True)
class Execution:
    """How the run was executed: speed only, never its numbers."""

    compile: str | None = param(help="torch.compile's mode, or null")
    stacked: int | None = param(help="how many seeds ran as one stack, or null for one")


# -- the envs a record's stages ran on, and what a transfer target holds ------------------
@dataclass(frozen=True, kw_only=True)
class MtrlEnv:
    id: str = param(help="the gymnasium id of the task set's env")
    tasks: tuple[str, ...] = param(help="its tasks, in order")
    episode_length: int = param(help="env steps per episode")


@dataclass(frozen=True, kw_only=True)
class StageEnv:
    """The env a stage trained and was evaluated on, as its header names it."""

    id: str = param(help="the env's gymnasium id")
    # what the env was made with: a target's, the agent's task indices
    # (runner/stages.index_kwargs)
    kwargs: EnvKwargs = param(help="the env's keyword arguments")


@dataclass(frozen=True, kw_only=True)
class TargetEnv(StageEnv):
    """A transfer target's env, as its record keeps it."""

    episode_length: int = param(help="env steps per episode")


@dataclass(frozen=True, kw_only=True)
class ScratchResult:
    """SAC-scratch's result on the same target, protocol, budget and seed."""

    n: int | None = param(help="its env steps to the threshold, or null")
    reached: bool = param(help="whether it reached the threshold")


@dataclass(frozen=True, kw_only=True)
class SourceRun:
    """The source run a target's policy started from."""

    dir: str = param(help="its folder")
    task_set: str = param(help="its task set")
    tasks: tuple[str, ...] = param(help="its tasks")
    best_env_steps: int = param(help="where its best evaluation was")
    best_mean_success: float = param(help="that evaluation's mean success")
    method: str = param(help="its method, from its own header")
    method_hash: str = param(help="its method card's hash")
    budget: str | None = param(help="its budget")
    # the stage its header names, as it resolved it (a plain card form, like a record's)
    stage: Mapping[str, Any] | None = param(help="its stage")


def _without_scratch(target: TargetResult) -> bool:
    """A target's costs are keys of its record only beside SAC-scratch's result (null
    where undefined); SAC-scratch's own record, which has none, has no cost keys."""
    return target.scratch is None


@dataclass(frozen=True, kw_only=True)
class TargetResult:
    """One target of a transfer record: its curve, its n and its costs."""

    task: str = param(help="the target task")
    source: str = param(help="the source set its policy started from")
    env: TargetEnv = param(help="the env it was trained and evaluated on")
    reached: bool = param(help="whether it reached the success threshold")
    n: int | None = param(None, help="env steps to the threshold; null if not reached")
    step_cap: int = param(help="the stage's env steps")
    final_success: Rate = param(help="its final evaluation's mean success")
    curve: Curve = param(help="its evaluations")
    source_run: SourceRun | None = param(None, help="the source run, null from scratch")
    scratch: ScratchResult | None = param(
        None, absent_at_default=True, help="SAC-scratch on it (not in SAC-scratch's own)")
    transfer_cost: float | None = param(
        None, absent_when=_without_scratch, help="n / SAC-scratch's n, where both reached")
    relative_transfer_cost: float | None = param(
        None, absent_when=_without_scratch,
        help="the cost with each n over its success fraction")

    def validate(self, source: str) -> None:
        n = self.n
        if self.reached and (n is None or n < 0):
            raise ResultError(source, "n", "a reached target needs n >= 0")
        if not self.reached and n is not None:
            raise ResultError(source, "n", "n must be null when not reached")
        if self.reached and n > self.step_cap:
            raise ResultError(source, "n", f"n={n} exceeds the step cap {self.step_cap}")


@dataclass(frozen=True, kw_only=True)
class MtrlMetrics:
    success: Annotated[Mapping[str, Rate], check_tasks] = param(
        help="the final policy's success per task")
    mean_success: Rate = param(help="their mean")


READABLE_VERSIONS = (1, 2, 3)  # 1 and 2 read on (the board marks them); submit needs 3


def check_version(version: int, source: str, path: str) -> None:
    if version not in READABLE_VERSIONS:
        readable = " or ".join(map(str, READABLE_VERSIONS))
        raise ResultError(source, path, f"this taco-bench reads version {readable}, got "
                          f"{version}")


def check_budget(budget: str, source: str, path: str) -> None:
    if budget not in BUDGETS:
        expected = " or ".join(f"'{name}'" for name in BUDGETS)
        raise ResultError(source, path, f"expected {expected}, got '{budget}'")


def check_seed(seed: int, source: str, path: str) -> None:
    if seed < 0:
        raise ResultError(source, path, "must be >= 0")


@dataclass(frozen=True, kw_only=True)
class RunHeader:
    """What a run's record shares with each of its stages' metrics headers: the record
    types extend it (records/types.py), the runner writes it into every stage's header."""

    schema_version: Annotated[int, check_version] = param(help="the record schema's version")
    protocol: ProtocolRef = param(help="the protocol card it ran")
    budget: Annotated[str, check_budget] = param(help="the protocol's budget")
    seed: Annotated[int, check_seed] = param(help="the seed")
    # a user's --set values, KEY -> value as given: open by nature
    overrides: Mapping[str, Any] = param(help="the --set values")
    overridden: bool = param(help="whether --set changed any value")
    versions: Mapping[str, str | None] = param(help="the pinned packages' versions")
    git: GitState = param(help="the checkout it ran from")
    device: str = param(help="what it ran on")
    # runs before these were kept have none (always set since)
    task_descriptions: CardRef | None = param(None, absent_at_default=True,
                                              help="the task descriptions card")
    execution: Execution | None = param(None, absent_at_default=True,
                                        help="how it was executed (speed only)")

    def validate(self, source: str) -> None:
        if self.overrides and not self.overridden:
            raise ResultError(source, "overridden", f"is false, and overrides lists "
                              f"{', '.join(sorted(self.overrides))}: a run with --set values "
                              "is overridden (the record was edited)")
        for package in PINNED:
            if package not in self.versions:
                raise ResultError(source, f"versions.{package}", "missing")

    def fields(self) -> dict[str, object]:
        """Its own fields by name, typed: what a record of the run is built with."""
        return {name: getattr(self, name) for name in RunHeader.__dataclass_fields__}


# -- a stage's metrics header: the run's header and what the stage is ---------------------
FINGERPRINTED = ("role", "stage", "method", "env", "protocol", "budget", "seed", "overrides")


@dataclass(frozen=True, kw_only=True)
class StageHeader(RunHeader):
    """A stage's first metrics line (logs/lines.Header): the run's header, which its
    record repeats, and what this stage is. Written and read back (verification,
    ``--source``) through this one declaration."""

    kind: ClassVar[str] = "header"
    role: Role = param(help="what the stage is in its run")
    stage: Table = param(help="the stage's values, resolved")  # as SourceRun keeps it
    method: MethodRef = param(help="the method it ran, its card in full")
    env: StageEnv = param(help="the env it trained and was evaluated on")
    fingerprint: str = param(help="the hash of what it ran; a checkpoint must match it")

    @classmethod
    def of(cls, run: RunHeader, *, role: Role, stage: Table,
           method: MethodRef, env: StageEnv) -> StageHeader:
        """The header of a stage of ``run``, fingerprinted: the hash of its role, stage,
        method, env, protocol, budget, seed and overrides (what a resume must match)."""
        unprinted = cls(**run.fields(), role=role, stage=stage, method=method, env=env,
                        fingerprint="")
        plain = to_plain(unprinted)
        return dataclasses.replace(unprinted, fingerprint=content_hash(
            {key: plain[key] for key in FINGERPRINTED}))

    @classmethod
    def from_json(cls, data: Table, source: str) -> StageHeader:
        return build(cls, {k: v for k, v in data.items() if k != "kind"}, source,
                     words=RECORD_WORDS)

    def fields(self) -> Table:
        return to_plain(self)

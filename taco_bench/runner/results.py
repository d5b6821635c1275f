"""From what a protocol's stages found to the seed's result record.

The stages return the loop's evaluations; a protocol (:mod:`taco_bench.runner.protocol`
for MTRL, :mod:`taco_bench.runner.transfer`) makes each seed's :class:`RecordBody` of
them, typed, and the body becomes the record once the run's header, its method and the
hashes of the stages' files (the evidence) are added.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from taco_bench.logs.lines import Evaluation
from taco_bench.records.evidence_files import now_iso, record_snapshot_steps, stage_evidence
from taco_bench.records.parts import EvalPoint, MethodRef
from taco_bench.records.types import Record
from taco_bench.store.run_files import stage_folder

if TYPE_CHECKING:
    from taco_bench.cards.methods import MethodCard
    from taco_bench.runner.stages import Context


def curve_of(evals: Sequence[Evaluation]) -> tuple[EvalPoint, ...]:
    """The record's curve of a stage's evaluations (the loop's keep more: the updates
    and returns its metrics file logs beside them)."""
    return tuple(EvalPoint(env_steps=point.env_steps, success=point.success)
                 for point in evals)


@dataclass(frozen=True)
class RecordBody:
    """One seed's result before it is a record: its kind, the method card it ran, the
    seconds its stages trained, and the fields of its kind (typed)."""

    kind: type[Record]
    card: MethodCard
    wall_time: float
    fields: Mapping[str, object]

    def record(self, ctx: Context) -> Record:
        """The record of this body in ``ctx``'s run, bound to its stages' files."""
        method = MethodRef(name=ctx.request.method.name, hash=self.card.hash,
                           distribution=ctx.request.method.distribution,
                           card=self.card.as_dict())
        record = self.kind(**ctx.common.fields(), method=method,
                           wall_time=self.wall_time, created=now_iso(), **self.fields)
        folders = {stage: stage_folder(ctx.run_dir, stage) for stage in record.stages()}
        evidence = stage_evidence(folders, record_snapshot_steps(record))
        return dataclasses.replace(record, evidence=evidence)

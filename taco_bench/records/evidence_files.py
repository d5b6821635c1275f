"""What of a run's files a result record binds: its evidence, and a submission's files.

A record (:mod:`taco_bench.records.types`: its types, JSON, validation and what each kind
answers) is a run folder's ``result.json``. Its stages keep their files in the run
folder (MTRL) or in a folder per transfer target (:mod:`taco_bench.store.run_files`
names them): each stage's metrics.jsonl, its final policy and the policies of a few
evaluation points (snapshots), whose sha256 the record's evidence holds and a
submission publishes.
"""

from __future__ import annotations

from collections.abc import Mapping
from datetime import datetime, timezone
from pathlib import Path

from taco_bench.cards.protocols import kept_points
from taco_bench.records.parts import StageFiles
from taco_bench.records.types import STAGE_FILES, Curve, RecordLike, as_record
from taco_bench.store.reading import CHECKPOINT_LIMIT, sha256_limited
from taco_bench.store.run_files import (
    metrics_file_name,
    policy_file_name,
    snapshot_file,
    snapshot_file_name,
    stage_folder,
)


def stage_curves(record: RecordLike) -> dict[str, Curve]:
    """Each stage's curve, by its name: 'final' (MTRL) or a transfer target's task."""
    return as_record(record).stage_curves()


def record_snapshot_steps(record: RecordLike) -> dict[str, list[int]]:
    """Each stage's snapshot points, from the record's stage, where its curve ends and
    where it reached its threshold (cards.protocols.kept_points)."""
    record = as_record(record)
    stage = record.stage
    return {name: kept_points(stage["total_env_steps"], stage["eval_interval"],
                              result.curve[-1].env_steps, result.reached_at)
            for name, result in record.stages().items()}


def submission_files(record: RecordLike, run_dir: Path) -> dict[str, Path]:
    """What a submission publishes of a record's run folder: each stage's final policy
    and its snapshots, by their names in the seed's policies folder."""
    files = {}
    for stage, steps in record_snapshot_steps(record).items():
        folder = stage_folder(run_dir, stage)
        files[policy_file_name(stage)] = folder / STAGE_FILES["policy"]
        for step in steps:
            files[snapshot_file_name(stage, step)] = snapshot_file(folder, step)
    return files


def published_metrics(record: RecordLike, run_dir: Path) -> dict[str, Path]:
    """What a submission publishes in results/ of a record's run folder: each stage's
    metrics.jsonl, by its name in the seed's folder there (beside ``seed-<n>.json``)."""
    return {metrics_file_name(stage): stage_folder(run_dir, stage) / STAGE_FILES["metrics"]
            for stage in as_record(record).stage_curves()}


def file_sha256(path: Path) -> str | None:
    """``sha256:<hex>`` of a file's bytes, or None if it is not there (an InputFileError
    if it is no regular file, or larger than a checkpoint can be)."""
    try:
        digest = sha256_limited(path, CHECKPOINT_LIMIT, "run file")
    except FileNotFoundError:
        return None
    return f"sha256:{digest}"


def stage_evidence(folders: Mapping[str, Path], snapshots: Mapping[str, list[int]]
                   ) -> dict[str, StageFiles]:
    """For each stage ('final' for MTRL, a target's task for a transfer) and its
    folder, the hashes of its metrics.jsonl, policy.pt and the policies of its
    ``snapshots`` points (env steps -> sha256, None for one the folder lacks): a record
    is bound to the files that produced it, and a reviewer can check them all."""
    return {stage: StageFiles(
        metrics=file_sha256(Path(folder) / STAGE_FILES["metrics"]),
        policy=file_sha256(Path(folder) / STAGE_FILES["policy"]),
        snapshots={str(step): file_sha256(snapshot_file(folder, step))
                   for step in snapshots.get(stage, [])})
        for stage, folder in folders.items()}


def now_iso() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def summary_lines(record: RecordLike, path: str | Path | None = None) -> list[str]:
    """What a (valid) record found, as the lines a run prints at its end; with ``path``,
    a last line naming the record's file."""
    return as_record(record).summary_lines(path)

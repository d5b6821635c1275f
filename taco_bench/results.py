"""Where a result record's run keeps its files, and what of them a record binds.

A record (:mod:`taco_bench.records`: its types, JSON, validation and what each kind
answers) is a run folder's ``result.json``. Its stages keep their files in the run
folder (MTRL) or in a folder per transfer target: each stage's metrics.jsonl, its
final policy and the policies of a few evaluation points (snapshots), whose sha256 the
record's evidence holds and a submission publishes. The record's names are imported
here too, for the code that reads them from this module.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

# SCHEMA_VERSION, ResultError and the record's reading and writing are imported from here
# too (by the runner, the sweep and the tests), as before records.py held them
from taco_bench.records import (  # noqa: F401
    MTRL_STAGE,
    SCHEMA_VERSION,
    STAGE_FILES,
    Curve,
    RecordLike,
    ResultError,
    as_record,
    read_record,
    validate_record,
    write_record,
)

RESULT_FILE = "result.json"
SNAPSHOTS = 5  # evaluation points per stage whose policy is kept: k/5 of it, k = 1..5
SNAPSHOT_DIR = "snapshots"  # in a stage's folder: <env_steps>.pt; the 5th is policy.pt


def folder_name(method: str) -> str:
    """A method's name as a folder name, in run folders and results/ (a plugin's name
    carries a ':')."""
    return method.replace(":", "__")


def stage_curves(record: RecordLike) -> dict[str, Curve]:
    """Each stage's curve, by its name: 'final' (MTRL) or a transfer target's task."""
    return as_record(record).stage_curves()


def stage_folder(run_dir: Path, stage: str) -> Path:
    """Where a stage's files are: the run folder itself (MTRL), or its target's folder."""
    return Path(run_dir) if stage == MTRL_STAGE else Path(run_dir) / stage


def policy_file_name(stage: str) -> str:
    """A stage's policy in a submission's policies folder: final.pt (MTRL), <task>.pt."""
    return f"{stage}.pt"


def snapshot_steps(total_env_steps: int, eval_interval: int, end: int) -> list[int]:
    """The evaluation points of a stage whose policies it keeps besides the final one:
    k/SNAPSHOTS of its ``total_env_steps`` for k = 1..SNAPSHOTS-1, each rounded down to
    the evaluation schedule (multiples of ``eval_interval``), after 0 and before ``end``
    (where the stage's curve ends: the final policy, policy.pt, is that point's)."""
    points = {total_env_steps * k // SNAPSHOTS // eval_interval * eval_interval
              for k in range(1, SNAPSHOTS)}
    return sorted(step for step in points if 0 < step < end)


def record_snapshot_steps(record: RecordLike) -> dict[str, list[int]]:
    """Each stage's snapshot points, from the record's stage and where its curve ends."""
    record = as_record(record)
    stage = record.stage
    return {name: snapshot_steps(stage["total_env_steps"], stage["eval_interval"],
                                 curve[-1]["env_steps"])
            for name, curve in record.stage_curves().items()}


def snapshot_file(stage_dir: Path, env_steps: int) -> Path:
    """A stage's policy at evaluation point ``env_steps`` (written by the training loop)."""
    return Path(stage_dir) / SNAPSHOT_DIR / f"{env_steps}.pt"


def snapshot_file_name(stage: str, env_steps: int) -> str:
    """A snapshot in a submission's policies folder, beside its stage's final policy."""
    return f"{stage}@{env_steps}.pt"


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


def file_sha256(path: Path) -> str | None:
    """``sha256:<hex>`` of a file's bytes, or None if it is not there."""
    try:
        digest = hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except FileNotFoundError:
        return None
    return f"sha256:{digest}"


def stage_evidence(folders: Mapping[str, Path], snapshots: Mapping[str, list[int]]
                   ) -> dict[str, dict[str, Any]]:
    """For each stage ('final' for MTRL, a target's task for a transfer) and its
    folder, the hashes of its metrics.jsonl, policy.pt and the policies of its
    ``snapshots`` points (env steps -> sha256, None for one the folder lacks): a record
    is bound to the files that produced it, and a reviewer can check them all."""
    evidence: dict[str, dict[str, Any]] = {}
    for stage, folder in folders.items():
        evidence[stage] = {kind: file_sha256(Path(folder) / name)
                           for kind, name in STAGE_FILES.items()}
        evidence[stage]["snapshots"] = {str(step): file_sha256(snapshot_file(folder, step))
                                        for step in snapshots.get(stage, [])}
    return evidence


def now_iso() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def summary_lines(record: RecordLike, path: str | Path | None = None) -> list[str]:
    """What a (valid) record found, as the lines a run prints at its end; with ``path``,
    a last line naming the record's file."""
    return as_record(record).summary_lines(path)

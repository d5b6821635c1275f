"""The names of what a run folder holds, in one place.

``<out>/<protocol>/<method>/<budget>/seed-<n>/`` is a run folder (runner/request.py
builds the path); it holds ``run.json`` (the request that started it) and, once the run
has finished, ``result.json``. Each stage of the run keeps its files in a stage folder:
the run folder itself for an MTRL run's one stage, ``<target>/`` for each transfer
target, ``<out>/sources/...`` for a source run:

    metrics.jsonl               every line the stage logged (the one source of truth)
    checkpoint.pt               the stage's state at its last checkpoint
    checkpoint.pt.pending       a stack's round being written (renamed once all are)
    best.pt                     the best evaluation's agent (what a transfer starts from)
    policy.pt                   the final policy alone (the record's evidence)
    snapshots/<env_steps>.pt    the policies of a few evaluation points (evidence too)
    tensorboard/, wandb/, wandb-state.json     the --log sinks' own files
    .lock                       held by the process training the stage

Everything that reads or writes one of these takes its name from here.
"""

from __future__ import annotations

from pathlib import Path

REQUEST_FILE = "run.json"
RESULT_FILE = "result.json"
METRICS = "metrics.jsonl"
CHECKPOINT = "checkpoint.pt"
PENDING = CHECKPOINT + ".pending"
BEST = "best.pt"
POLICY = "policy.pt"
SNAPSHOT_DIR = "snapshots"
STAGE_LOCK = ".lock"
ABANDONED = ".abandoned"  # the suffix of a stage's files set aside by a restart
TENSORBOARD_DIR = "tensorboard"
WANDB_DIR = "wandb"
WANDB_STATE = "wandb-state.json"

MTRL_STAGE = "final"  # an MTRL run's one stage, in evidence and in a policies folder


class RunDirError(RuntimeError):
    """A run directory is not in the state the command expects."""


def folder_name(method: str) -> str:
    """A method's name as a folder name, in run folders and results/ (a plugin's name
    carries a ':')."""
    return method.replace(":", "__")


def stage_folder(run_dir: Path, stage: str) -> Path:
    """Where a stage's files are: the run folder itself (MTRL), or its target's folder."""
    return Path(run_dir) if stage == MTRL_STAGE else Path(run_dir) / stage


def snapshot_file(stage_dir: Path, env_steps: int) -> Path:
    """A stage's policy at evaluation point ``env_steps`` (written by the training loop)."""
    return Path(stage_dir) / SNAPSHOT_DIR / f"{env_steps}.pt"


def policy_file_name(stage: str) -> str:
    """A stage's policy in a submission's policies folder: final.pt (MTRL), <task>.pt."""
    return f"{stage}.pt"


def metrics_file_name(stage: str) -> str:
    """A stage's metrics.jsonl as a submission publishes it in results/, in the seed's
    folder beside its record (``seed-<n>/final.metrics.jsonl`` or ``<task>.metrics.jsonl``):
    what the leaderboard's build checks the record's evidence and curve against."""
    return f"{stage}.{METRICS}"


def snapshot_file_name(stage: str, env_steps: int) -> str:
    """A snapshot in a submission's policies folder, beside its stage's final policy."""
    return f"{stage}@{env_steps}.pt"

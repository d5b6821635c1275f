"""Result records: one JSON file per run, with a schema version and a validator.

A record says exactly what ran (protocol and method cards with their hashes,
budget, seed, overrides, package versions, commit, device) and what came out (the
evaluation curve and the protocol's metrics). :func:`validate_record` raises
:class:`ResultError` naming the field and the reason; it never uses ``assert``,
so it holds under ``python -O`` too.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from taco_bench.atomic import atomic_write_bytes
from taco_bench.cards.protocols import BUDGETS

# 2: records carry evidence (hashes of each stage's metrics and policy); 3: and of the
# policies of a few evenly spaced evaluation points of each stage (snapshots)
SCHEMA_VERSION = 3
READABLE_VERSIONS = (1, 2, 3)  # 1 and 2 read on (the board marks them); submit needs 3
RESULT_FILE = "result.json"
STAGE_FILES = {"metrics": "metrics.jsonl", "policy": "policy.pt"}  # what evidence hashes
SNAPSHOTS = 5  # evaluation points per stage whose policy is kept: k/5 of it, k = 1..5
SNAPSHOT_DIR = "snapshots"  # in a stage's folder: <env_steps>.pt; the 5th is policy.pt


class ResultError(ValueError):
    """A result record is malformed; names the file, the field and the reason."""

    def __init__(self, source: str | Path, field: str, reason: str):
        self.source, self.field, self.reason = str(source), field, reason
        super().__init__(f"{source}: {field}: {reason}")


def folder_name(method: str) -> str:
    """A method's name as a folder name, in run folders and results/ (a plugin's name
    carries a ':')."""
    return method.replace(":", "__")


MTRL_STAGE = "final"  # an MTRL run's one stage, in evidence and in a policies folder


def stage_curves(record: Mapping[str, Any]) -> dict[str, list[dict[str, Any]]]:
    """Each stage's curve, by its name: 'final' (MTRL) or a transfer target's task."""
    if record["kind"] == "mtrl":
        return {MTRL_STAGE: record["curve"]}
    return {target["task"]: target["curve"] for target in record["targets"]}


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


def record_snapshot_steps(record: Mapping[str, Any]) -> dict[str, list[int]]:
    """Each stage's snapshot points, from the record's stage and where its curve ends."""
    stage = record["stage"]
    return {name: snapshot_steps(stage["total_env_steps"], stage["eval_interval"],
                                 curve[-1]["env_steps"])
            for name, curve in stage_curves(record).items()}


def snapshot_file(stage_dir: Path, env_steps: int) -> Path:
    """A stage's policy at evaluation point ``env_steps`` (written by the training loop)."""
    return Path(stage_dir) / SNAPSHOT_DIR / f"{env_steps}.pt"


def snapshot_file_name(stage: str, env_steps: int) -> str:
    """A snapshot in a submission's policies folder, beside its stage's final policy."""
    return f"{stage}@{env_steps}.pt"


def submission_files(record: Mapping[str, Any], run_dir: Path) -> dict[str, Path]:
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


def write_record(path: Path, record: Mapping[str, Any]) -> None:
    validate_record(record, str(path))
    text = json.dumps(record, indent=2, sort_keys=True) + "\n"
    atomic_write_bytes(Path(path), text.encode())


def read_record(path: Path) -> dict[str, Any]:
    try:
        record = json.loads(Path(path).read_text())
    except json.JSONDecodeError as err:
        raise ResultError(path, "", f"not valid JSON ({err})") from None
    except OSError as err:
        raise ResultError(path, "", f"cannot be read ({err})") from None
    validate_record(record, str(path))
    return record


# -- validation --------------------------------------------------------------------------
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
            for kind in STAGE_FILES:
                digest = _require(files, kind, (str, type(None)), source, f"evidence.{stage}.")
                _digest(digest, source, f"evidence.{stage}.{kind}")
            if version >= 3:
                snapshots = _require(files, "snapshots", dict, source, f"evidence.{stage}.")
                for step, digest in snapshots.items():
                    field = f"evidence.{stage}.snapshots.{step}"
                    if not step.isdigit():
                        raise ResultError(source, field, "expected env steps as the key")
                    _digest(digest, source, field)
    kind = _require(record, "kind", str, source)
    if kind not in ("mtrl", "transfer"):
        raise ResultError(source, "kind", f"expected 'mtrl' or 'transfer', got {kind!r}")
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
    _require(record, "overridden", bool, source)
    _require(record, "overrides", dict, source)
    versions = _require(record, "versions", dict, source)
    for package in ("taco-bench", "torch", "metaworld", "mujoco", "gymnasium", "numpy"):
        if package not in versions:
            raise ResultError(source, f"versions.{package}", "missing")
    _require(record, "git", dict, source)
    _require(record, "device", str, source)
    wall = _require(record, "wall_time", float, source)
    if wall < 0:
        raise ResultError(source, "wall_time", "must be >= 0")
    _require(record, "created", str, source)
    if kind == "mtrl":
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
    else:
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


SCRATCH_LABEL = "SAC-scratch"  # the transfer baseline, as the paper names it


def _reach(reached: bool, n: int | None, cap: int, threshold: float) -> str:
    """One side's n and alpha on a target. alpha is the fraction of seeds that reached
    the threshold; a record is one seed, so it is 1 or 0 (the leaderboard averages it)."""
    if reached:
        return f"n = {n:,} env steps, alpha 1"
    return f"did not reach {threshold} in {cap:,} env steps, alpha 0"


def _number(value: float | None) -> str:
    # None only in a record edited by hand (submit refuses it): said, not a traceback
    return "undefined" if value is None else f"{value:.3f}"


def _cost_lines(target: Mapping[str, Any], method: str, threshold: float) -> list[str]:
    """The two costs with the numbers they come from, or in one short reason each why
    they are undefined (metrics.py: a cost needs n, and n needs the threshold reached)."""
    ran, base = target["reached"], target["scratch"]["reached"]
    if not ran and not base:
        return [f"transfer costs undefined: neither reached {threshold}"]
    if ran and base:  # n / n_scratch, and (n / alpha) / (n_scratch / alpha_scratch)
        n, n_scratch = target["n"], target["scratch"]["n"]
        return [f"transfer cost {_number(target['transfer_cost'])} = {n:,} / {n_scratch:,}",
                f"relative transfer cost {_number(target['relative_transfer_cost'])} = "
                f"({n:,} / 1) / ({n_scratch:,} / 1)"]
    missing, other = (method, SCRATCH_LABEL) if not ran else (SCRATCH_LABEL, method)
    return [f"transfer cost undefined: {missing} did not reach {threshold}",
            f"relative transfer cost {_number(target['relative_transfer_cost'])}: {missing} did "
            f"not reach {threshold}, {other} did"]


def _target_lines(target: Mapping[str, Any], method: str, threshold: float) -> list[str]:
    cap = target["step_cap"]
    width = max(len(method), len(SCRATCH_LABEL)) + 2
    lines = [f"  {target['source']} -> {target['task']}: final success "
             f"{target['final_success']:.3f}",
             f"    {method:<{width}}{_reach(target['reached'], target['n'], cap, threshold)}"]
    if "scratch" in target:  # not in SAC-scratch's own record
        scratch = target["scratch"]
        lines.append(f"    {SCRATCH_LABEL:<{width}}"
                     f"{_reach(scratch['reached'], scratch['n'], cap, threshold)}")
        lines += [f"    {line}" for line in _cost_lines(target, method, threshold)]
    return lines


def summary_lines(record: Mapping[str, Any], path: str | Path | None = None) -> list[str]:
    """What a (valid) record found, as the lines a run prints at its end; with ``path``,
    a last line naming the record's file."""
    head = f"{record['protocol']['name']} / {record['method']['name']} / seed {record['seed']}"
    if record["kind"] == "mtrl":
        final = record["curve"][-1]
        lines = [f"{head}: mean success {record['metrics']['mean_success']:.3f} at "
                 f"{final['env_steps']} env steps",
                 *(f"  {task:<22} {rate:.3f}"
                   for task, rate in record["metrics"]["success"].items())]
    else:
        threshold = record["success_threshold"]
        lines = [f"{head}: success threshold {threshold}"]
        for target in record["targets"]:
            lines += _target_lines(target, record["method"]["name"], threshold)
    return lines + ([] if path is None else [f"result record: {path}"])

"""Running one seed of a method through a protocol: stages, run folders, records.

Layout of ``--out``::

    <out>/<protocol>/<method>/<budget>/seed-<n>/      run.json, result.json
        metrics.jsonl, checkpoint.pt, best.pt            (MTRL: the one stage)
        <target>/metrics.jsonl, checkpoint.pt, ...       (transfer: one stage per target)
    <out>/sources/<method>/<task-set>/<budget>/seed-<n>-<key>/   source MTRL runs

A source run is keyed by the method card, the task set and the stage it trained
with, so transfer protocols that share a source (transfer-mt10 and transfer-12)
share its run, and a changed card never reuses a stale one.
"""

from __future__ import annotations

import json
from typing import Any

from taco_bench.cards.overrides import apply_to_budget, method_card_for, parse_overrides
from taco_bench.cards.schema import to_plain
from taco_bench.cards.tasksets import load_task_set
from taco_bench.envs.registration import task_set_id
from taco_bench.methods.base import TaskSpec
from taco_bench.provenance import device_description, git_state, package_versions
from taco_bench.results import RESULT_FILE, SCHEMA_VERSION, now_iso, summary_lines, write_record
from taco_bench.runner.checkpoint import atomic_write_bytes
from taco_bench.runner.seeding import derive_seeds
from taco_bench.runner.stages import (
    ACTION_DIM,
    OBS_DIM,
    REQUEST_FILE,
    Context,
    RunRequest,
    evaluate_only,
    finished_record,
    holds_request,
    method_fields,
    request_from_run_dir,
    resolve_device,
    run_dir_for,
    say,
    train,
)
from taco_bench.runner.train import RunDirError
from taco_bench.runner.transfer import run_transfer

__all__ = ["RunRequest", "request_from_run_dir", "run_dir_for", "run_protocol"]


def _run_mtrl(ctx: Context) -> dict[str, Any]:
    protocol = ctx.request.protocol
    task_set = load_task_set(protocol.task_set)
    stage = apply_to_budget(protocol.budget(ctx.request.budget), ctx.overrides).train
    card = method_card_for(ctx.card, stage, ctx.overrides)
    seeds = derive_seeds(ctx.request.seed, stage.num_envs)
    agent = ctx.cls(card.config, TaskSpec(OBS_DIM, ACTION_DIM, task_set.tasks), ctx.device,
                    seeds.method)
    env_id, env_kwargs = task_set_id(task_set), {}
    label = f"{ctx.request.method.name} {protocol.name} s{ctx.request.seed}"
    if getattr(ctx.cls, "learns", True):
        outcome = train(ctx, agent, stage, card, ctx.run_dir, env_id, task_set.tasks,
                         env_kwargs, "mtrl", label)
        curve, wall = outcome.evals, outcome.wall_time
    else:
        curve, wall = evaluate_only(ctx, agent, stage, env_id, task_set.tasks, env_kwargs), 0.0
    final = curve[-1]
    return {
        "kind": "mtrl", "env": {"id": env_id, "tasks": list(task_set.tasks),
                                "episode_length": stage.episode_length},
        "stage": to_plain(stage), "method_card": card.as_dict(), "method_hash": card.hash,
        "curve": [{"env_steps": p["env_steps"], "success": p["success"]} for p in curve],
        "metrics": {"success": dict(final["success"]), "mean_success": final["mean_success"]},
        "wall_time": wall,
    }


def run_protocol(request: RunRequest, resume: bool = False) -> dict[str, Any]:
    """Run (or, with ``resume``, continue) one seed; returns the result record."""
    cls = request.method.load()
    overrides = parse_overrides(request.overrides, method_fields(cls))
    card = request.method.card()
    device = resolve_device(request.device)
    run_dir = run_dir_for(request)
    request_path = run_dir / REQUEST_FILE
    if resume and not request_path.exists():
        raise RunDirError(f"{run_dir} has no {REQUEST_FILE}: nothing to resume")
    if resume and not holds_request(run_dir, request):
        raise RunDirError(f"{run_dir} holds a {request.method.name} run with other settings "
                          "than this one: it cannot continue as this run; choose another --out")
    if not resume and request_path.exists():
        finished = finished_record(request)
        if finished is not None:
            say(f"{run_dir} already holds this finished run; reporting its result "
                "(choose another --out to run it again)")
            _report(finished)
            return finished
        raise RunDirError(f"{run_dir} already holds a run: continue it with --resume {run_dir}, "
                          "or choose another --out")
    if not resume:
        text = json.dumps(request.as_dict(), indent=2) + "\n"
        atomic_write_bytes(request_path, text.encode())
    ctx = Context(request, cls, card, overrides, device, run_dir)
    ctx.common = {
        "schema_version": SCHEMA_VERSION,
        "protocol": {"name": request.protocol.name, "version": request.protocol.version,
                     "hash": request.protocol.hash},
        "budget": request.budget, "seed": request.seed, "overrides": overrides.as_dict(),
        "overridden": bool(overrides), "versions": package_versions(), "git": git_state(),
        "device": device_description(device),
    }
    body = _run_mtrl(ctx) if request.protocol.kind == "mtrl" else run_transfer(ctx)
    record = {
        **{k: ctx.common[k] for k in ("schema_version", "protocol", "budget", "seed",
                                      "overrides", "overridden", "versions", "git", "device")},
        "method": {"name": request.method.name, "hash": body.pop("method_hash"),
                   "distribution": request.method.distribution,
                   "card": body.pop("method_card")},
        "created": now_iso(),
        **body,
    }
    write_record(run_dir / RESULT_FILE, record)
    _report(record)
    return record


def _report(record: dict[str, Any]) -> None:
    for line in summary_lines(record):
        say(line)

"""Running one seed of a method through a protocol: the run folder, its stages, its record.

An MTRL protocol is one stage. A transfer protocol needs two things before its
target stages can run, and this layer makes sure both exist first: each source
set's policy (the method's source run, :mod:`taco_bench.runner.sources`) and the
record of the SAC-scratch baseline of the same protocol, budget and seed (a run
of this very function, reused when it has finished). Then it hands them to
:func:`taco_bench.runner.transfer.run_transfer`. Control flows one way: protocol
-> sources / transfer -> stages -> the training loop.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any

from taco_bench.atomic import atomic_write_text
from taco_bench.cards.overrides import (
    apply_to_budget,
    method_card_for,
    parse_overrides,
    target_stage_items,
)
from taco_bench.cards.schema import to_plain
from taco_bench.cards.tasksets import load_task_set, task_descriptions_card
from taco_bench.envs.registration import task_set_id
from taco_bench.methods.registry import get_method
from taco_bench.provenance import device_description, git_state, package_versions
from taco_bench.results import RESULT_FILE, SCHEMA_VERSION, now_iso, summary_lines, write_record
from taco_bench.runner.agents import build_agent, task_spec
from taco_bench.runner.request import (
    REQUEST_FILE,
    RunDirError,
    RunRequest,
    compile_mode,
    finished_record,
    holds_request,
    method_fields,
    request_from_run_dir,
    resolve_device,
    run_dir_for,
)
from taco_bench.runner.seeding import derive_seeds
from taco_bench.runner.sources import SourcePolicy, source_policy
from taco_bench.runner.stages import Context, evaluate_only, say, train
from taco_bench.runner.transfer import run_transfer

__all__ = ["RunRequest", "request_from_run_dir", "run_dir_for", "run_protocol"]

# The fields every record shares with its stages' headers, in the record's order.
_COMMON_FIELDS = ("schema_version", "protocol", "budget", "seed", "overrides", "overridden",
                  "versions", "git", "device")


def _run_mtrl(ctx: Context) -> dict[str, Any]:
    protocol = ctx.request.protocol
    task_set = load_task_set(protocol.task_set)
    stage = apply_to_budget(protocol.budget(ctx.request.budget), ctx.overrides).train
    card = method_card_for(ctx.card, stage, ctx.overrides)
    seeds = derive_seeds(ctx.request.seed, stage.num_envs)
    agent = build_agent(card, task_spec(task_set.tasks), ctx.device, seeds.method)
    env_id, env_kwargs = task_set_id(task_set), {}
    label = f"{ctx.request.method.name} {protocol.name} s{ctx.request.seed}"
    if agent.learns:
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


def _source_policies(ctx: Context) -> dict[str, SourcePolicy]:
    """Each source set's policy, trained first where absent (methods that transfer
    from a source run only; the others start every target from scratch)."""
    if not ctx.request.method.load().needs_source:
        return {}
    protocol = ctx.request.protocol
    stage = apply_to_budget(protocol.budget(ctx.request.budget), ctx.overrides).source
    card = method_card_for(ctx.card, stage, ctx.overrides)
    sources: dict[str, SourcePolicy] = {}
    for pair in protocol.transfers:
        if pair.source not in sources:
            sources[pair.source] = source_policy(ctx, load_task_set(pair.source), stage, card,
                                                 protocol.transfer_mode)
    return sources


def _scratch_targets(ctx: Context) -> dict[str, dict[str, Any]] | None:
    """SAC-scratch's targets for this protocol, budget and seed, by task: its finished
    record, or the record of running it now. None when this run is SAC-scratch."""
    protocol = ctx.request.protocol
    scratch = protocol.scratch_method
    if ctx.request.method.name == scratch:
        return None
    # Same target stage as this run, but its own card: the method's hyper-parameter
    # overrides are not the baseline's.
    stage_items = target_stage_items(ctx.request.overrides,
                                     method_fields(ctx.request.method.load()))
    request = dataclasses.replace(ctx.request, method=get_method(scratch), source=None,
                                  overrides=stage_items)
    record = finished_record(request)
    if record is None:
        run_dir = run_dir_for(request)
        resume = (run_dir / REQUEST_FILE).exists()
        say(f"the transfer cost needs {scratch} (SAC-scratch) on {protocol.name} seed "
            f"{ctx.request.seed}: {'resuming' if resume else 'running'} it in {run_dir}")
        record = run_protocol(request, resume=resume)
    return {target["task"]: target for target in record["targets"]}


def _claim_run_dir(request: RunRequest, resume: bool) -> dict[str, Any] | None:
    """Check the run folder against the request and write its run.json; returns the
    finished record when this very run is already done (nothing to do)."""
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
            return finished
        raise RunDirError(f"{run_dir} already holds a run: continue it with --resume {run_dir}, "
                          "or choose another --out")
    if not resume:
        atomic_write_text(request_path, json.dumps(request.as_dict(), indent=2) + "\n")
    return None


def run_protocol(request: RunRequest, resume: bool = False) -> dict[str, Any]:
    """Run (or, with ``resume``, continue) one seed; returns the result record."""
    cls = request.method.load()
    overrides = parse_overrides(request.overrides, method_fields(cls))
    card = request.method.card()
    device = resolve_device(request.device)
    finished = _claim_run_dir(request, resume)
    if finished is not None:
        _report(finished)
        return finished
    run_dir = run_dir_for(request)
    ctx = Context(request, card, overrides, device, run_dir,
                  compile=compile_mode(request, device))
    ctx.common = {
        "schema_version": SCHEMA_VERSION,
        "protocol": {"name": request.protocol.name, "version": request.protocol.version,
                     "hash": request.protocol.hash},
        "budget": request.budget, "seed": request.seed, "overrides": overrides.as_dict(),
        "overridden": bool(overrides), "versions": package_versions(), "git": git_state(),
        "device": device_description(device),
        "task_descriptions": {"card": task_descriptions_card().name,
                              "hash": task_descriptions_card().hash},
        # How the run was executed: speed only, never its numbers (submit accepts it).
        "execution": {"compile": ctx.compile},
    }
    if request.protocol.kind == "mtrl":
        body = _run_mtrl(ctx)
    else:
        sources = _source_policies(ctx)
        body = run_transfer(ctx, sources, _scratch_targets(ctx))
    record = {
        **{k: ctx.common[k] for k in (*_COMMON_FIELDS, "task_descriptions", "execution")},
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

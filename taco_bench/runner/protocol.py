"""Running seeds of a method through a protocol: run folders, their stages, their records.

One seed is a lone run; several seeds of one command with ``--stack`` run as one
stack, stage by stage, each seed with the folder, files and record of a lone run.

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
import shlex
from collections.abc import Sequence
from pathlib import Path

import torch

from taco_bench.cards.overrides import parse_overrides, target_stage_items
from taco_bench.cards.plan import BudgetPlan, plan_budget
from taco_bench.cards.schema import to_plain
from taco_bench.cards.tasksets import load_task_set, task_descriptions_card
from taco_bench.cards.twins import mtrl_twin
from taco_bench.envs.registration import task_set_id
from taco_bench.methods.registry import get_method
from taco_bench.records.parts import (
    CardRef,
    Execution,
    GitState,
    MtrlEnv,
    MtrlMetrics,
    ProtocolRef,
    RunHeader,
    TargetResult,
)
from taco_bench.records.provenance import device_description, git_state, package_versions
from taco_bench.records.types import SCHEMA_VERSION, MtrlRecord, Record, write_record
from taco_bench.runner.agents import build_agent, task_spec
from taco_bench.runner.checks import check_method_overrides, check_requests
from taco_bench.runner.request import (
    RunRequest,
    compile_mode,
    finished_record,
    holds_request,
    method_fields,
    request_from_run_dir,
    resolve_device,
    run_dir_for,
)
from taco_bench.runner.results import RecordBody, curve_of
from taco_bench.runner.sources import SourcePolicy, source_dir, source_policies
from taco_bench.runner.stages import Context, StageJob, evaluate_only, run_stage_jobs, say
from taco_bench.runner.transfer import run_transfer
from taco_bench.store.atomic import atomic_write_text
from taco_bench.store.run_files import (
    CHECKPOINT,
    REQUEST_FILE,
    RESULT_FILE,
    RunDirError,
)

__all__ = ["RunRequest", "checked_plan", "request_from_run_dir", "run_dir_for", "run_protocol",
           "run_protocols"]

def _run_mtrl(ctxs: Sequence[Context]) -> list[RecordBody]:
    first = ctxs[0]
    protocol = first.request.protocol
    task_set = load_task_set(protocol.task_set)
    env_id = task_set_id(task_set)
    spec = task_spec(task_set.tasks)
    plans = [ctx.plan.train.for_seed(ctx.request.seed).on_env("mtrl", env_id, task_set.tasks)
             for ctx in ctxs]
    jobs = [StageJob(ctx, plan, build_agent(plan.card, spec, ctx.device, plan.seeds.method),
                     ctx.run_dir, f"{ctx.request.method.name} {protocol.name} s{plan.seed}")
            for ctx, plan in zip(ctxs, plans)]
    if jobs[0].agent.learns:
        runs = [(outcome.evals, outcome.wall_time) for outcome in run_stage_jobs(jobs)]
    else:
        runs = [(evaluate_only(job), 0.0) for job in jobs]
    stage, card = plans[0].stage, plans[0].card
    env = MtrlEnv(id=env_id, tasks=task_set.tasks, episode_length=stage.episode_length)
    bodies = []
    for evals, wall in runs:
        curve = curve_of(evals)
        metrics = MtrlMetrics(success=curve[-1].success, mean_success=evals[-1].mean_success)
        bodies.append(RecordBody(MtrlRecord, card, wall, dict(
            stage=to_plain(stage), env=env, curve=curve, metrics=metrics)))
    return bodies


def _source_policies(ctxs: Sequence[Context]) -> list[dict[str, SourcePolicy]]:
    """Each seed's policy of each source set, trained first where absent (methods that
    transfer from a source run only; the others start every target from scratch)."""
    if not ctxs[0].request.method.load().needs_source:
        return [{} for _ in ctxs]
    protocol = ctxs[0].request.protocol
    sources: list[dict[str, SourcePolicy]] = [{} for _ in ctxs]
    for pair in protocol.transfers:
        if pair.source in sources[0]:
            continue
        source_set = load_task_set(pair.source)
        policies = source_policies(ctxs, source_set, _twin_runs(ctxs, source_set))
        for mine, policy in zip(sources, policies):
            mine[pair.source] = policy
    return sources


def _twin_runs(ctxs: Sequence[Context], source_set) -> list[Path | None]:
    """Each seed's finished run of the MTRL protocol whose stage is this source stage
    (``cards/twins.py``), run first where it is missing: the transfer's source run. None
    for a seed that has a source run of its own already (started before twins were one
    run: it goes on as it was) or whose MTRL folder holds another run, and for every
    seed when no MTRL protocol is this stage's twin or --source names the run."""
    first = ctxs[0]
    twin = mtrl_twin(first.request.protocol, source_set.name, first.request.budget,
                     first.plan.method_card, first.plan.overrides)
    if twin is None or first.request.source is not None:
        return [None for _ in ctxs]
    folders: list[Path | None] = []
    missing: list[RunRequest] = []
    for ctx in ctxs:
        request = dataclasses.replace(ctx.request, protocol=twin, source=None, overrides=())
        folder = run_dir_for(request)
        own = source_dir(ctx, source_set) / CHECKPOINT
        taken = (folder / REQUEST_FILE).exists() and not holds_request(folder, request)
        folders.append(None if own.exists() or taken else folder)
        if folders[-1] is not None and finished_record(request) is None:
            missing.append(request)
    if missing:
        resumes = [(run_dir_for(r) / REQUEST_FILE).exists() for r in missing]
        for request, resume in zip(missing, resumes):
            say(f"the source run of {request.method.name} on {source_set.name} seed "
                f"{request.seed} is the {twin.name} run (the same stage): "
                f"{'resuming' if resume else 'running'} it in {run_dir_for(request)}")
        run_protocols(missing, resumes, first.restart)
    return folders


def _scratch_targets(ctxs: Sequence[Context]) -> list[dict[str, TargetResult] | None]:
    """SAC-scratch's targets for this protocol, budget and each seed, by task: its
    finished record, or the record of running it now (the seeds that lack one, as one
    stack when this run is one). None for each seed when this run is SAC-scratch."""
    first = ctxs[0]
    protocol = first.request.protocol
    scratch = protocol.scratch_method
    if first.request.method.name == scratch:
        return [None for _ in ctxs]
    # Same target stage as this run, but its own card: the method's hyper-parameter
    # overrides are not the baseline's.
    stage_items = target_stage_items(first.request.overrides,
                                     method_fields(first.request.method.load()))
    entry = get_method(scratch)
    requests = [dataclasses.replace(ctx.request, method=entry, source=None,
                                    overrides=stage_items) for ctx in ctxs]
    records = [finished_record(request) for request in requests]
    missing = [i for i, record in enumerate(records) if record is None]
    if missing:
        resumes = [(run_dir_for(requests[i]) / REQUEST_FILE).exists() for i in missing]
        for i, resume in zip(missing, resumes):
            say(f"the transfer cost needs {scratch} (SAC-scratch) on {protocol.name} seed "
                f"{requests[i].seed}: {'resuming' if resume else 'running'} it in "
                f"{run_dir_for(requests[i])}")
        done = run_protocols([requests[i] for i in missing], resumes, first.restart)
        for i, record in zip(missing, done):
            records[i] = record
    return [{target.task: target for target in record.targets} for record in records]


def _claim_run_dir(request: RunRequest, resume: bool) -> tuple[Record | None, bool]:
    """Check the run folder against the request and write its run.json; returns the
    finished record when this very run is already done (nothing to do), and whether
    the run goes on from the folder: with ``resume``, or when the folder holds this
    very request unfinished (the same command again, after a stop or a kill)."""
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
            return finished, False
        if holds_request(run_dir, request):
            say(f"{run_dir} holds this run, unfinished: continuing it, as "
                f"--resume {shlex.quote(str(run_dir))} does")
            return None, True
        raise RunDirError(f"{run_dir} already holds a run: continue it with --resume "
                          f"{shlex.quote(str(run_dir))}, or choose another --out")
    if not resume:
        atomic_write_text(request_path, json.dumps(request.as_dict(), indent=2) + "\n")
    return None, resume


def checked_plan(requests: Sequence[RunRequest]) -> tuple[BudgetPlan, torch.device]:
    """(budget plan, device) of a group of requests, after every check that must pass
    before anything is written."""
    first = requests[0]
    overrides = parse_overrides(first.overrides, method_fields(first.method.load()))
    card = first.method.card()
    device = resolve_device(first.device)
    check_method_overrides(first.protocol)  # the card's own keys, before this method's values
    plan = plan_budget(first.protocol, first.budget, card, overrides)
    check_requests(requests, plan)
    return plan, device


def _context(request: RunRequest, plan: BudgetPlan, device, resuming: bool, restart: bool,
             stacked: int) -> Context:
    overrides = plan.overrides
    ctx = Context(request, plan, device, run_dir_for(request),
                  compile=compile_mode(request, device), resuming=resuming, restart=restart)
    ctx.common = RunHeader(
        schema_version=SCHEMA_VERSION,
        protocol=ProtocolRef(name=request.protocol.name, version=request.protocol.version,
                             hash=request.protocol.hash),
        budget=request.budget, seed=request.seed, overrides=overrides.as_dict(),
        overridden=bool(overrides), versions=package_versions(), git=GitState(**git_state()),
        device=device_description(device),
        task_descriptions=CardRef(card=task_descriptions_card().name,
                                  hash=task_descriptions_card().hash),
        # How the run was executed: speed only, never its numbers (submit accepts it).
        execution=Execution(compile=ctx.compile, stacked=stacked if stacked > 1 else None),
    )
    return ctx


def run_sources(requests: Sequence[RunRequest], restart: bool = False) -> list[str]:
    """Train (or finish) the source runs that transfer ``requests`` (a group of seeds)
    start from, without the transfer itself: what a sweep runs first, once, for every
    protocol that shares them. Returns the source folders."""
    plan, device = checked_plan(requests)
    ctxs = [_context(request, plan, device, True, restart, len(requests))
            for request in requests]
    sources = _source_policies(ctxs)
    return [policy.run.dir for mine in sources for policy in mine.values()]


def run_protocol(request: RunRequest, resume: bool = False) -> Record:
    """Run (or, with ``resume``, continue) one seed; returns the result record."""
    return run_protocols([request], [resume])[0]


def run_protocols(requests: Sequence[RunRequest], resume: Sequence[bool] | bool = False,
                  restart: bool = False) -> list[Record]:
    """Run (or continue) seeds of one method, protocol and budget as one stack (a
    single request: a lone run); returns each seed's result record. Every seed's
    folder, files and record are those of a lone run of it, plus ``execution.stacked``."""
    resumes = [resume] * len(requests) if isinstance(resume, bool) else list(resume)
    first = requests[0]
    plan, device = checked_plan(requests)
    records: list[Record | None] = [None] * len(requests)
    ctxs = []
    for i, (request, again) in enumerate(zip(requests, resumes)):
        finished, again = _claim_run_dir(request, again)
        if finished is not None:
            _report(finished, run_dir_for(request) / RESULT_FILE)
            records[i] = finished
            continue
        ctxs.append((i, _context(request, plan, device, again, restart, len(requests))))
    if ctxs:
        group = [ctx for _, ctx in ctxs]
        if first.protocol.kind == "mtrl":
            bodies = _run_mtrl(group)
        else:
            sources = _source_policies(group)
            bodies = run_transfer(group, sources, _scratch_targets(group))
        for (i, ctx), body in zip(ctxs, bodies):
            record = body.record(ctx)
            write_record(ctx.run_dir / RESULT_FILE, record)
            _report(record, ctx.run_dir / RESULT_FILE)
            records[i] = record
    return records


def _report(record: Record, path: Path) -> None:
    for line in record.summary_lines(path):
        say(line)

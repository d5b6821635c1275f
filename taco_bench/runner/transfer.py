"""The target stages of a transfer protocol, from source policies that already exist.

For every (source set, targets) pair and every target: one stage that starts from
the pair's source policy (methods without a source start from scratch) and trains
until the success threshold or the step cap; then each target's transfer costs
against SAC-scratch's result on the same target. The protocol layer
(:mod:`taco_bench.runner.protocol`) makes the source policies and the baseline's
record exist first and hands them in.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from taco_bench.cards.plan import StagePlan
from taco_bench.cards.schema import to_plain
from taco_bench.cards.tasksets import load_task_set, task_descriptions_card
from taco_bench.envs.registration import single_task_id
from taco_bench.logs.lines import Evaluation
from taco_bench.methods.base import Method
from taco_bench.records.measures import seed_transfer_costs
from taco_bench.records.parts import ScratchResult, TargetEnv, TargetResult
from taco_bench.records.types import TransferRecord
from taco_bench.runner.agents import build_agent, task_spec
from taco_bench.runner.results import RecordBody, curve_of
from taco_bench.runner.sources import SourcePolicy
from taco_bench.runner.stages import (
    Context,
    StageJob,
    evaluate_only,
    index_kwargs,
    run_stage_jobs,
    say,
)


def _target_agent(ctx: Context, plan: StagePlan, task: str,
                  source: SourcePolicy | None) -> Method:
    if source is None:
        return build_agent(plan.card, task_spec((task,)), ctx.device, plan.seeds.method)
    spec = source.source.spec.with_task(task, task_descriptions_card().descriptions[task])
    return build_agent(plan.card, spec, ctx.device, plan.seeds.method, source=source.source)


def _target_jobs(ctxs: Sequence[Context], pair_sources: Sequence[SourcePolicy | None],
                 pair_source: str, task: str) -> list[StageJob]:
    """Each seed's stage on one target: its agent (from its source policy, if any) and
    the env that reports the target as the agent's task index."""
    jobs = []
    for ctx, source in zip(ctxs, pair_sources):
        plan = ctx.plan.train.for_seed(ctx.request.seed)
        agent = _target_agent(ctx, plan, task, source)
        kwargs = index_kwargs((task,), [agent.spec.task_names.index(task)],
                              agent.spec.num_tasks)
        jobs.append(StageJob(ctx, plan.on_env("target", single_task_id(task), (task,), kwargs),
                             agent, ctx.run_dir / task, f"{pair_source}->{task} s{plan.seed}"))
    return jobs


def run_transfer(ctxs: Sequence[Context], sources: Sequence[Mapping[str, SourcePolicy]],
                 scratch_targets: Sequence[Mapping[str, TargetResult] | None]
                 ) -> list[RecordBody]:
    """The transfer record's body of each seed (one, or a stack). ``sources[i]``: seed
    i's source policy by source set (empty for methods that start from scratch);
    ``scratch_targets[i]``: SAC-scratch's targets by task (None for SAC-scratch)."""
    first = ctxs[0]
    protocol, plan = first.request.protocol, first.plan
    targets: list[list[TargetResult]] = [[] for _ in ctxs]
    walls = [0.0 for _ in ctxs]
    for pair in protocol.transfers:
        every = load_task_set(pair.targets).tasks
        if len(every) > len(every[: plan.max_targets]):  # said: the record has fewer
            say(f"{protocol.name} {first.request.budget} budget: {plan.max_targets} of "
                f"the {len(every)} targets of {pair.source} -> {pair.targets} "
                f"(max_targets = {plan.max_targets}; the full budget runs all)")
        for task in every[: plan.max_targets]:
            pair_sources = [mine.get(pair.source) for mine in sources]
            jobs = _target_jobs(ctxs, pair_sources, pair.source, task)
            if jobs[0].agent.learns:
                outcomes = run_stage_jobs(jobs)
                curves = [outcome.evals for outcome in outcomes]
                reached = [outcome.reached_at for outcome in outcomes]
                walls = [wall + outcome.wall_time for wall, outcome in zip(walls, outcomes)]
            else:
                curves = [evaluate_only(job) for job in jobs]
                reached = [0 if protocol.reached(curve[-1].mean_success) else None
                           for curve in curves]
            for i, (curve, reached_at) in enumerate(zip(curves, reached)):
                targets[i].append(_target_result(
                    jobs[i].plan, pair.source, curve, reached_at, pair_sources[i],
                    scratch_targets[i]))
    source_stage = None if plan.source is None else to_plain(plan.source.stage)
    return [RecordBody(TransferRecord, plan.train.card, wall, dict(
        stage=to_plain(plan.train.stage), source_stage=source_stage,
        transfer_mode=protocol.transfer_mode, success_threshold=protocol.success_threshold,
        targets=tuple(seed_targets))) for seed_targets, wall in zip(targets, walls)]


def _target_result(plan: StagePlan, source_set: str, evals: Sequence[Evaluation],
                   reached_at: int | None, source: SourcePolicy | None,
                   scratch: Mapping[str, TargetResult] | None) -> TargetResult:
    task, stage = plan.tasks[0], plan.stage
    costs: dict[str, object] = {}
    if scratch is not None and task in scratch:
        base = scratch[task]
        cost, relative = seed_transfer_costs(reached_at, base.n)
        costs = dict(scratch=ScratchResult(n=base.n, reached=base.reached),
                     transfer_cost=cost, relative_transfer_cost=relative)
    return TargetResult(
        task=task, source=source_set, reached=reached_at is not None, n=reached_at,
        step_cap=stage.total_env_steps, final_success=evals[-1].mean_success,
        env=TargetEnv(id=plan.env_id, kwargs=dict(plan.env_kwargs),
                      episode_length=stage.episode_length),
        curve=curve_of(evals), source_run=None if source is None else source.run, **costs)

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
from typing import Any

from taco_bench.cards.methods import MethodCard
from taco_bench.cards.overrides import apply_to_budget, method_card_for
from taco_bench.cards.protocols import Stage
from taco_bench.cards.schema import to_plain
from taco_bench.cards.tasksets import load_task_set, task_descriptions_card
from taco_bench.envs.registration import single_task_id
from taco_bench.methods.base import Method
from taco_bench.metrics import seed_transfer_costs
from taco_bench.runner.agents import build_agent, task_spec
from taco_bench.cards.seeding import derive_seeds
from taco_bench.runner.sources import SourcePolicy
from taco_bench.runner.stages import Context, StageJob, evaluate_only, index_kwargs, say, train


def _target_agent(ctx: Context, card: MethodCard, task: str, source: SourcePolicy | None,
                  seed: int) -> Method:
    if source is None:
        return build_agent(card, task_spec((task,)), ctx.device, seed)
    spec = source.source.spec.with_task(task, task_descriptions_card().descriptions[task])
    return build_agent(card, spec, ctx.device, seed, source=source.source)


def run_transfer(ctxs: Sequence[Context], sources: Sequence[Mapping[str, SourcePolicy]],
                 scratch_targets: Sequence[Mapping[str, dict[str, Any]] | None]
                 ) -> list[dict[str, Any]]:
    """The transfer record's body of each seed (one, or a stack). ``sources[i]``: seed
    i's source policy by source set (empty for methods that start from scratch);
    ``scratch_targets[i]``: SAC-scratch's targets by task (None for SAC-scratch)."""
    first = ctxs[0]
    protocol = first.request.protocol
    budget = apply_to_budget(protocol.budget(first.request.budget), first.overrides)
    stage = budget.train
    card = method_card_for(first.card, stage, first.overrides,
                           protocol.stage_origin(first.request.budget, "train"))
    finetune = protocol.transfer_mode == "finetune"
    targets: list[list[dict[str, Any]]] = [[] for _ in ctxs]
    walls = [0.0 for _ in ctxs]
    for pair in protocol.transfers:
        every = load_task_set(pair.targets).tasks
        if len(every) > len(every[: budget.max_targets]):  # said: the record has fewer
            say(f"{protocol.name} {first.request.budget} budget: {budget.max_targets} of "
                f"the {len(every)} targets of {pair.source} -> {pair.targets} "
                f"(max_targets = {budget.max_targets}; the full budget runs all)")
        for task in every[: budget.max_targets]:
            pair_sources = [mine.get(pair.source) for mine in sources]
            agents = [_target_agent(ctx, card, task, source,
                                    derive_seeds(ctx.request.seed, stage.num_envs).method)
                      for ctx, source in zip(ctxs, pair_sources)]
            index = agents[0].spec.task_names.index(task)
            env_id = single_task_id(task)
            env_kwargs = index_kwargs((task,), [index], agents[0].spec.num_tasks)
            if agents[0].learns:
                jobs = [StageJob(ctx, agent, card, ctx.run_dir / task,
                                 f"{pair.source}->{task} s{ctx.request.seed}")
                        for ctx, agent in zip(ctxs, agents)]
                outcomes = train(jobs, stage, env_id, (task,), env_kwargs, "target",
                                 threshold=protocol.success_threshold,
                                 stop_when_reached=finetune)
                curves = [outcome.evals for outcome in outcomes]
                reached = [outcome.reached_at for outcome in outcomes]
                walls = [wall + outcome.wall_time for wall, outcome in zip(walls, outcomes)]
            else:
                curves = [evaluate_only(ctx, agent, stage, env_id, (task,), env_kwargs, card,
                                        "target", ctx.run_dir / task)
                          for ctx, agent in zip(ctxs, agents)]
                reached = [0 if curve[-1]["mean_success"] >= protocol.success_threshold
                           else None for curve in curves]
            for i, (curve, reached_at) in enumerate(zip(curves, reached)):
                targets[i].append(_target_record(
                    task, pair.source, curve, reached_at, stage, env_id, env_kwargs,
                    pair_sources[i], scratch_targets[i]))
    return [{"kind": "transfer", "stage": to_plain(stage), "source_stage": (
        None if budget.source is None else to_plain(budget.source)),
        "method_card": card.as_dict(), "method_hash": card.hash,
        "transfer_mode": protocol.transfer_mode,
        "success_threshold": protocol.success_threshold, "targets": seed_targets,
        "wall_time": wall} for seed_targets, wall in zip(targets, walls)]


def _target_record(task: str, source_set: str, curve: list[dict[str, Any]],
                   reached_at: int | None, stage: Stage, env_id: str, env_kwargs: dict,
                   source: SourcePolicy | None,
                   scratch: Mapping[str, dict[str, Any]] | None) -> dict[str, Any]:
    target = {
        "task": task, "source": source_set, "reached": reached_at is not None,
        "n": reached_at, "step_cap": stage.total_env_steps,
        "final_success": curve[-1]["mean_success"],
        "env": {"id": env_id, "kwargs": env_kwargs, "episode_length": stage.episode_length},
        "curve": [{"env_steps": p["env_steps"], "success": p["success"]} for p in curve],
        "source_run": None if source is None else source.info,
    }
    if scratch is not None and task in scratch:
        base = scratch[task]
        cost, relative = seed_transfer_costs(reached_at, base["n"])
        target.update(scratch={"n": base["n"], "reached": base["reached"]},
                      transfer_cost=cost, relative_transfer_cost=relative)
    return target

"""The target stages of a transfer protocol, from source policies that already exist.

For every (source set, targets) pair and every target: one stage that starts from
the pair's source policy (methods without a source start from scratch) and trains
until the success threshold or the step cap; then each target's transfer costs
against SAC-scratch's result on the same target. The protocol layer
(:mod:`taco_bench.runner.protocol`) makes the source policies and the baseline's
record exist first and hands them in.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from taco_bench.cards.methods import MethodCard
from taco_bench.cards.overrides import apply_to_budget, method_card_for
from taco_bench.cards.schema import to_plain
from taco_bench.cards.tasksets import load_task_set, task_descriptions_card
from taco_bench.envs.registration import single_task_id
from taco_bench.methods.base import Method
from taco_bench.metrics import seed_transfer_costs
from taco_bench.runner.agents import build_agent, task_spec
from taco_bench.runner.seeding import derive_seeds
from taco_bench.runner.sources import SourcePolicy
from taco_bench.runner.stages import Context, evaluate_only, index_kwargs, train


def _target_agent(ctx: Context, card: MethodCard, task: str, source: SourcePolicy | None,
                  seed: int) -> Method:
    if source is None:
        return build_agent(card, task_spec((task,)), ctx.device, seed)
    spec = source.source.spec.with_task(task, task_descriptions_card().descriptions[task])
    return build_agent(card, spec, ctx.device, seed, source=source.source)


def run_transfer(ctx: Context, sources: Mapping[str, SourcePolicy],
                 scratch_targets: Mapping[str, dict[str, Any]] | None) -> dict[str, Any]:
    """The transfer record's body. ``sources``: each pair's source policy by source
    set (empty for methods that start from scratch); ``scratch_targets``: SAC-scratch's
    targets by task (None when this run is SAC-scratch itself)."""
    protocol = ctx.request.protocol
    budget = apply_to_budget(protocol.budget(ctx.request.budget), ctx.overrides)
    stage = budget.train
    card = method_card_for(ctx.card, stage, ctx.overrides)
    seeds = derive_seeds(ctx.request.seed, stage.num_envs)
    finetune = protocol.transfer_mode == "finetune"
    targets, wall = [], 0.0
    for pair in protocol.transfers:
        source = sources.get(pair.source)
        for task in load_task_set(pair.targets).tasks[: budget.max_targets]:
            agent = _target_agent(ctx, card, task, source, seeds.method)
            index = agent.spec.task_names.index(task)
            env_id = single_task_id(task)
            env_kwargs = index_kwargs((task,), [index], agent.spec.num_tasks)
            if agent.learns:
                outcome = train(ctx, agent, stage, card, ctx.run_dir / task, env_id, (task,),
                                env_kwargs, "target", f"{pair.source}->{task} "
                                f"s{ctx.request.seed}", threshold=protocol.success_threshold,
                                stop_when_reached=finetune)
                curve, reached_at = outcome.evals, outcome.reached_at
                wall += outcome.wall_time
            else:
                curve = evaluate_only(ctx, agent, stage, env_id, (task,), env_kwargs)
                reached_at = 0 if curve[-1]["mean_success"] >= protocol.success_threshold else None
            target = {
                "task": task, "source": pair.source, "reached": reached_at is not None,
                "n": reached_at, "step_cap": stage.total_env_steps,
                "final_success": curve[-1]["mean_success"],
                "env": {"id": env_id, "kwargs": env_kwargs,
                        "episode_length": stage.episode_length},
                "curve": [{"env_steps": p["env_steps"], "success": p["success"]}
                          for p in curve],
                "source_run": None if source is None else source.info,
            }
            if scratch_targets is not None and task in scratch_targets:
                base = scratch_targets[task]
                cost, relative = seed_transfer_costs(reached_at, base["n"])
                target.update(scratch={"n": base["n"], "reached": base["reached"]},
                              transfer_cost=cost, relative_transfer_cost=relative)
            targets.append(target)
    return {"kind": "transfer", "stage": to_plain(stage), "source_stage": (
        None if budget.source is None else to_plain(budget.source)),
        "method_card": card.as_dict(), "method_hash": card.hash,
        "transfer_mode": protocol.transfer_mode,
        "success_threshold": protocol.success_threshold, "targets": targets,
        "wall_time": wall}

"""Transfer protocols: the source policy, each target's stage, and the transfer cost.

For every (source set, targets) pair: the method's source policy (the best
checkpoint of its MTRL run on the source set, trained first when absent), then one
stage per target starting from it (methods without a source start from scratch),
then the transfer cost of each target against SAC-scratch, which is run too when
this folder has no result of it.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from taco_bench.cards.methods import MethodCard
from taco_bench.cards.overrides import apply_to_budget, method_card_for, target_stage_items
from taco_bench.cards.protocols import Stage
from taco_bench.cards.schema import content_hash, to_plain
from taco_bench.cards.tasksets import TaskSetCard, load_task_set
from taco_bench.envs.registration import single_task_id, task_set_id
from taco_bench.methods.base import TaskSpec
from taco_bench.methods.registry import get_method
from taco_bench.metrics import relative_transfer_cost, transfer_cost
from taco_bench.runner.checkpoint import load_checkpoint
from taco_bench.runner.seeding import derive_seeds
from taco_bench.runner.stages import (
    ACTION_DIM,
    OBS_DIM,
    REQUEST_FILE,
    Context,
    evaluate_only,
    finished_record,
    index_kwargs,
    method_fields,
    run_dir_for,
    say,
    train,
)
from taco_bench.runner.train import BEST, CHECKPOINT, RunDirError


def _source_dir(ctx: Context, source_set: TaskSetCard, stage: Stage, card: MethodCard) -> Path:
    key = content_hash({"method": card.hash, "tasks": source_set.hash,
                        "stage": to_plain(stage)}).split(":")[1][:12]
    method = ctx.request.method.name.replace(":", "__")
    return (Path(ctx.request.out) / "sources" / method / source_set.name / ctx.request.budget
            / f"seed-{ctx.request.seed}-{key}")


def _source_policy(ctx: Context, source_set: TaskSetCard) -> tuple[dict, dict[str, Any]]:
    """The best checkpoint of the method's MTRL run on ``source_set``; trained if absent."""
    stage = apply_to_budget(ctx.request.protocol.budget(ctx.request.budget), ctx.overrides)
    stage = stage.source
    card = method_card_for(ctx.card, stage, ctx.overrides)
    if ctx.request.source is not None:
        return _given_source(Path(ctx.request.source), source_set)
    source_dir = _source_dir(ctx, source_set, stage, card)
    finished = False
    if (source_dir / CHECKPOINT).exists():
        finished = load_checkpoint(source_dir / CHECKPOINT).get("finished", False)
    if not finished:
        verb = "resuming" if (source_dir / CHECKPOINT).exists() else "training it first"
        say(f"no finished source policy of {ctx.request.method.name} on {source_set.name} "
               f"in {source_dir}: {verb} (MTRL, {stage.total_env_steps} env steps)")
        seeds = derive_seeds(ctx.request.seed, stage.num_envs)
        agent = ctx.cls(card.config, TaskSpec(OBS_DIM, ACTION_DIM, source_set.tasks),
                        ctx.device, seeds.method)
        train(ctx, agent, stage, card, source_dir, task_set_id(source_set), source_set.tasks,
               {}, "source", f"source {source_set.name} s{ctx.request.seed}")
    return _best_of(source_dir, source_set)


def _given_source(source_dir: Path, source_set: TaskSetCard) -> tuple[dict, dict[str, Any]]:
    """``--source RUN_DIR``: a finished MTRL run of this method on the pair's source set."""
    if not (source_dir / CHECKPOINT).exists():
        raise RunDirError(f"--source {source_dir} holds no MTRL run ({CHECKPOINT} missing)")
    if not load_checkpoint(source_dir / CHECKPOINT).get("finished", False):
        raise RunDirError(f"--source {source_dir} has not finished: resume it first "
                          f"(python -m taco_bench.evaluate --resume ...)")
    return _best_of(source_dir, source_set)


def _best_of(source_dir: Path, source_set: TaskSetCard) -> tuple[dict, dict[str, Any]]:
    best = load_checkpoint(source_dir / BEST)
    if set(best["eval"]["success"]) != set(source_set.tasks):
        raise RunDirError(f"{source_dir} was trained on {sorted(best['eval']['success'])}, "
                          f"not on the source set {source_set.name} {list(source_set.tasks)}")
    info = {"dir": str(source_dir), "task_set": source_set.name,
            "tasks": list(source_set.tasks), "best_env_steps": best["eval"]["env_steps"],
            "best_mean_success": best["eval"]["mean_success"]}
    say(f"source policy: {source_dir} (best evaluation {info['best_mean_success']:.3f} at "
           f"{info['best_env_steps']} env steps)")
    return best["agent"], info


def _target_agent(ctx: Context, card: MethodCard, task: str, source: tuple | None, seed: int):
    if source is None:
        return ctx.cls(card.config, TaskSpec(OBS_DIM, ACTION_DIM, (task,)), ctx.device, seed)
    state, info = source
    spec = TaskSpec(OBS_DIM, ACTION_DIM, tuple(info["tasks"]))
    return ctx.cls.from_source(card.config, spec, state, task,
                               ctx.request.protocol.transfer_mode, ctx.device, seed)


def run_transfer(ctx: Context) -> dict[str, Any]:
    protocol = ctx.request.protocol
    budget = apply_to_budget(protocol.budget(ctx.request.budget), ctx.overrides)
    stage = budget.train
    card = method_card_for(ctx.card, stage, ctx.overrides)
    seeds = derive_seeds(ctx.request.seed, stage.num_envs)
    finetune = protocol.transfer_mode == "finetune"
    targets, wall = [], 0.0
    for pair in protocol.transfers:
        source = None
        if getattr(ctx.cls, "needs_source", False):
            source = _source_policy(ctx, load_task_set(pair.source))
        for task in load_task_set(pair.targets).tasks[: budget.max_targets]:
            agent = _target_agent(ctx, card, task, source, seeds.method)
            index = agent.spec.task_names.index(task)
            env_id = single_task_id(task)
            env_kwargs = index_kwargs((task,), [index], agent.spec.num_tasks)
            if getattr(ctx.cls, "learns", True):
                outcome = train(ctx, agent, stage, card, ctx.run_dir / task, env_id, (task,),
                                 env_kwargs, "target", f"{pair.source}->{task} "
                                 f"s{ctx.request.seed}", threshold=protocol.success_threshold,
                                 stop_when_reached=finetune)
                curve, reached_at = outcome.evals, outcome.reached_at
                wall += outcome.wall_time
            else:
                curve = evaluate_only(ctx, agent, stage, env_id, (task,), env_kwargs)
                reached_at = 0 if curve[-1]["mean_success"] >= protocol.success_threshold else None
            final = curve[-1]["mean_success"]
            reached = reached_at is not None
            targets.append({
                "task": task, "source": pair.source, "reached": reached, "n": reached_at,
                "step_cap": stage.total_env_steps, "final_success": final,
                "env": {"id": env_id, "kwargs": env_kwargs,
                        "episode_length": stage.episode_length},
                "curve": [{"env_steps": p["env_steps"], "success": p["success"]}
                          for p in curve],
                "source_run": None if source is None else source[1],
            })
    _add_transfer_costs(ctx, targets)
    return {"kind": "transfer", "stage": to_plain(stage), "source_stage": (
        None if budget.source is None else to_plain(budget.source)),
        "method_card": card.as_dict(), "method_hash": card.hash,
        "transfer_mode": protocol.transfer_mode,
        "success_threshold": protocol.success_threshold, "targets": targets,
        "wall_time": wall}


def _scratch_targets(ctx: Context) -> dict[str, dict] | None:
    """SAC-scratch's targets for this protocol, budget and seed (run first if absent)."""
    protocol = ctx.request.protocol
    scratch = protocol.scratch_method
    if ctx.request.method.name == scratch:
        return None
    # Same target stage as this run, but its own card: the method's hyper-parameter
    # overrides are not the baseline's.
    stage_items = target_stage_items(ctx.request.overrides, method_fields(ctx.cls))
    request = dataclasses.replace(ctx.request, method=get_method(scratch), source=None,
                                  overrides=stage_items)
    record = finished_record(request)
    if record is None:
        run_dir = run_dir_for(request)
        resume = (run_dir / REQUEST_FILE).exists()
        say(f"the transfer cost needs {scratch} (SAC-scratch) on {protocol.name} seed "
            f"{ctx.request.seed}: {'resuming' if resume else 'running'} it in {run_dir}")
        from taco_bench.runner.protocol import run_protocol  # the same entry, one level down

        record = run_protocol(request, resume=resume)
    return {target["task"]: target for target in record["targets"]}


def _add_transfer_costs(ctx: Context, targets: list[dict]) -> None:
    """Each target's transfer costs against SAC-scratch's n on the same target."""
    scratch = _scratch_targets(ctx)
    for target in targets:
        if scratch is None or target["task"] not in scratch:
            continue
        base = scratch[target["task"]]
        n = float("nan") if target["n"] is None else float(target["n"])
        n_scratch = float("nan") if base["n"] is None else float(base["n"])
        cost = transfer_cost([n], [n_scratch])
        relative = relative_transfer_cost([n], [n_scratch])
        target["scratch"] = {"n": base["n"], "reached": base["reached"]}
        target["transfer_cost"] = None if np.isnan(cost) else cost
        target["relative_transfer_cost"] = None if np.isnan(relative) else relative

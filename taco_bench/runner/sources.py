"""The source policy a transfer starts from: the best checkpoint of an MTRL run.

By default it is the method's own source run under ``<out>/sources/``, trained
first when absent (or resumed when it was stopped); ``--source RUN_DIR`` names an
existing one instead, and where an MTRL protocol trains this very stage
(``cards/twins.py``) the source run is that protocol's run (``runner/protocol.py``
runs it first). A source run is keyed by the method card, the task set and the stage
it trained with, so transfer protocols that share a source (transfer-mt10 and
transfer-12) share its run, and a changed card never reuses a stale one. The seeds
of a stacked run train their missing source runs as one stack.
"""

from __future__ import annotations

import shlex
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from taco_bench.cards.plan import StagePlan
from taco_bench.cards.schema import content_hash, to_plain
from taco_bench.cards.tasksets import TaskSetCard
from taco_bench.envs.registration import task_set_id
from taco_bench.logs.metrics_file import MetricsFileError, read_lines
from taco_bench.methods.base import TransferSource
from taco_bench.records.parts import SourceRun, StageHeader
from taco_bench.runner.agents import build_agent, task_spec
from taco_bench.runner.stages import Context, StageJob, run_stage_jobs, say
from taco_bench.store.checkpoint import load_checkpoint
from taco_bench.store.run_files import (
    BEST,
    CHECKPOINT,
    METRICS,
    REQUEST_FILE,
    RunDirError,
    folder_name,
)


@dataclass(frozen=True)
class SourcePolicy:
    """A source run's best policy, and what the result record says about it."""

    source: TransferSource
    run: SourceRun  # its folder, task set, tasks, best evaluation: a record's source_run


def source_key(plan: StagePlan, source_set: TaskSetCard) -> str:
    """What tells source runs apart: the method card, the task set, the stage."""
    return content_hash({"method": plan.card.hash, "tasks": source_set.hash,
                         "stage": to_plain(plan.stage)}).split(":")[1][:12]


def source_dir(ctx: Context, source_set: TaskSetCard) -> Path:
    """Where a seed's source run on ``source_set`` lives under --out (by its key)."""
    key = source_key(ctx.plan.source, source_set)
    return (Path(ctx.request.out) / "sources" / folder_name(ctx.request.method.name)
            / source_set.name / ctx.request.budget / f"seed-{ctx.request.seed}-{key}")


def _finished(folder: Path) -> bool:
    return (folder / CHECKPOINT).exists() and load_checkpoint(folder / CHECKPOINT).get(
        "finished", False)


def source_policies(ctxs: Sequence[Context], source_set: TaskSetCard,
                    twins: Sequence[Path | None] | None = None) -> list[SourcePolicy]:
    """Each seed's best policy of the method's MTRL run on ``source_set`` under the
    protocol's source stage, trained (or finished) first where need be; ``--source``
    names the run, and ``twins[i]`` (a finished MTRL protocol run of this very stage)
    is seed i's."""
    plan = ctxs[0].plan.source
    given = [ctx.request.source for ctx in ctxs]
    if given[0] is not None:
        twins = [Path(folder) for folder in given]
    twins = list(twins) if twins is not None else [None for _ in ctxs]
    method = ctxs[0].request.method.name
    folders = [source_dir(ctx, source_set) if twin is None else twin
               for ctx, twin in zip(ctxs, twins)]
    jobs = []
    for ctx, folder, twin in zip(ctxs, folders, twins):
        if twin is not None:
            check_source(folder, method, plan, source_set)
            continue
        if _finished(folder):
            continue
        verb = "resuming" if (folder / CHECKPOINT).exists() else "training it first"
        say(f"no finished source policy of {ctx.request.method.name} on {source_set.name} "
            f"in {folder}: {verb} (MTRL, {plan.stage.total_env_steps} env steps)")
        seeded = plan.for_seed(ctx.request.seed).on_env(
            "source", task_set_id(source_set), source_set.tasks)
        agent = build_agent(plan.card, task_spec(source_set.tasks), ctx.device,
                            seeded.seeds.method)
        jobs.append(StageJob(ctx, seeded, agent, folder,
                             f"source {source_set.name} s{ctx.request.seed}"))
    if jobs:
        run_stage_jobs(jobs)
    mode = plan.protocol.transfer_mode
    return [_best_of(folder, source_set, mode) for folder in folders]


def check_source(folder: Path, method: str, plan: StagePlan,
                 source_set: TaskSetCard) -> StageHeader:
    """``--source RUN_DIR`` is what the transfer needs, checked like a record: a
    finished MTRL run of this method under this very card, on the pair's source set,
    with the protocol's source stage (the budget's, and no --set unless the transfer
    has the same). Returns the run's header; raises naming what differs."""
    if not (folder / CHECKPOINT).exists():
        raise RunDirError(f"--source {folder} holds no MTRL run ({CHECKPOINT} missing)")
    if not _finished(folder):
        if (folder / REQUEST_FILE).exists():
            how = ("resume it first: python -m taco_bench.evaluate --resume "
                   f"{shlex.quote(str(folder))}")
        else:
            how = ("it is the source run of a transfer: run that transfer again without "
                   "--source, and it finishes the source run first")
        raise RunDirError(f"--source {folder} has not finished: {how}")
    try:
        lines = read_lines(folder / METRICS, StageHeader)
    except MetricsFileError as err:
        raise RunDirError(f"--source {folder}: {err}") from None
    if not lines:
        raise RunDirError(f"--source {folder}: its {METRICS} has no header line")
    header = lines[0]
    wanted = {
        "method": (header.method.name, method),
        "method card": (header.method.hash, plan.card.hash),
        "tasks": (header.env.id, task_set_id(source_set)),
        "stage": (header.stage, to_plain(plan.stage)),
    }
    for what, (got, need) in wanted.items():
        if got != need:
            shown = {"stage": "another stage (a smoke, other or overridden budget)"}.get(
                what, f"'{got}'")
            raise RunDirError(
                f"--source {folder} was trained with {shown} where this transfer needs "
                f"{what} {need if what != 'stage' else 'of its source stage'}: pass a source "
                f"run of {method} on {source_set.name} under the current card and budget, "
                "or leave --source out to train one")
    return header


def _best_of(folder: Path, source_set: TaskSetCard, mode: str,
             header: StageHeader | None = None) -> SourcePolicy:
    best = load_checkpoint(folder / BEST)
    trained_on = sorted(best["eval"]["success"])
    if set(trained_on) != set(source_set.tasks):
        raise RunDirError(f"{folder} was trained on {', '.join(trained_on)}, not on the "
                          f"source set {source_set.name} ({', '.join(source_set.tasks)})")
    if header is None:
        header = read_lines(folder / METRICS, StageHeader)[0]
    run = SourceRun(dir=str(folder), task_set=source_set.name, tasks=source_set.tasks,
                    best_env_steps=best["eval"]["env_steps"],
                    best_mean_success=best["eval"]["mean_success"],
                    # what the source run was, from its own header (the transfer may name it)
                    method=header.method.name, method_hash=header.method.hash,
                    budget=header.budget, stage=to_plain(header.stage))
    say(f"source policy: {folder} (best evaluation {run.best_mean_success:.3f} at "
        f"{run.best_env_steps} env steps)")
    return SourcePolicy(TransferSource(best["agent"], task_spec(source_set.tasks), mode), run)

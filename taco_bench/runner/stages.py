"""What the stages of a run share, and one trained (or evaluated) stage.

A stage is one training run of the loop (an MTRL run, a source run, or one transfer
target); :func:`train` holds its folder with a lock, restarts it cleanly if it was
killed before its first checkpoint, and resumes it otherwise.
"""

from __future__ import annotations

import contextlib
import shlex
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from taco_bench.cards.plan import BudgetPlan, StagePlan
from taco_bench.cards.schema import to_plain
from taco_bench.envs.cores import stack_cores
from taco_bench.envs.vector import make_vector_env
from taco_bench.logs.lines import EvalLine, Evaluation
from taco_bench.logs.metrics_file import MetricsLog, cover_problem
from taco_bench.logs.sinks import make_sinks
from taco_bench.loop.drive import train_stage
from taco_bench.loop.evaluation import EvalResult, evaluate, evaluation_goals
from taco_bench.loop.policy import agent_policy
from taco_bench.loop.stack import StackedStages, reconcile_pending
from taco_bench.loop.stage_loop import MethodFailed, StageOutcome, StageRun, checked_actions
from taco_bench.loop.stopping import raise_if_requested
from taco_bench.methods.base import Method
from taco_bench.records.parts import MethodRef, RunHeader, StageEnv, StageHeader
from taco_bench.runner.request import RunRequest, stage_video_dir
from taco_bench.store.atomic import remove_orphans
from taco_bench.store.checkpoint import load_checkpoint, save_checkpoint
from taco_bench.store.run_files import (
    ABANDONED,
    CHECKPOINT,
    METRICS,
    POLICY,
    STAGE_LOCK,
    RunDirError,
)


@dataclass
class Context:
    """What the stages of one run share."""

    request: RunRequest
    plan: BudgetPlan  # the budget's stages for this method and --set, resolved once
    device: torch.device
    run_dir: Path
    common: RunHeader | None = None  # what every stage's header and the record share
    compile: str | None = None  # torch.compile mode of the updates (None: eager)
    warned_eager: bool = False  # said once that the method cannot compile
    resuming: bool = False  # --resume: a started stage must have a checkpoint...
    restart: bool = False  # ...unless --restart says to start it over

    def header(self, plan: StagePlan) -> StageHeader:
        """A stage's first metrics line: what it is, and what every stage of the run shares."""
        card = plan.card
        return StageHeader.of(
            self.common, role=plan.role, stage=to_plain(plan.stage),
            method=MethodRef(name=card.name, hash=card.hash, card=card.as_dict(),
                             distribution=self.request.method.distribution),
            env=StageEnv(id=plan.env_id, kwargs=dict(plan.env_kwargs)))


def env_probs(agent: Method, plan: StagePlan) -> list[float] | None:
    """The method's fixed P (over its tasks), restricted to the env's tasks."""
    probs = agent.initial_task_probs()
    if probs is None:
        return None
    picked = [probs[i] for i in plan.env_kwargs.get("task_indices", range(len(plan.tasks)))]
    return picked if sum(picked) > 0 else None


def say(text: str) -> None:
    print(text, flush=True)


def compile_agent(ctx: Context, agent: Method) -> None:
    """``--compile``: the agent's update compiled, or eager with one warning per run."""
    if ctx.compile is None or agent.compile_update(ctx.compile) or ctx.warned_eager:
        return
    ctx.warned_eager = True
    warnings.warn(f"method '{ctx.request.method.name}' has no compiled update "
                  "(its compile_update returns False): --compile is ignored, it runs eager",
                  CompileWarning, stacklevel=2)


class CompileWarning(UserWarning):
    """--compile was asked for a method that cannot compile its update."""


@dataclass(frozen=True)
class StageJob:
    """One seed's share of a stage: its plan (with the seed and the env), its agent,
    its folder and its progress label."""

    ctx: Context
    plan: StagePlan
    agent: Method
    stage_dir: Path
    label: str


def run_stage_jobs(jobs: Sequence[StageJob]) -> list[StageOutcome]:
    """Train one stage for each job's seed: a lone stage for one job, and for several
    (``--stack``) their stages in lockstep with one stacked update."""
    runs = []
    for index, job in enumerate(jobs):
        ctx, plan = job.ctx, job.plan
        runs.append(StageRun(
            plan=plan, agent=job.agent, run_dir=job.stage_dir,
            device=ctx.device, vector_mode=ctx.request.vector_mode,
            header=ctx.header(plan), task_probs=env_probs(job.agent, plan),
            label=job.label, env_cores=stack_cores(len(jobs), index),
            log_sinks=ctx.request.log, video_dir=stage_video_dir(ctx.request, job.stage_dir)))
    with contextlib.ExitStack() as held:
        for job in jobs:  # e.g. two transfer protocols sharing one source run
            held.enter_context(stage_lock(job.stage_dir))
            remove_orphans(job.stage_dir)  # left by a write that a kill cut short
        reconcile_pending([job.stage_dir for job in jobs])
        resumes = [_resumable(job) for job in jobs]
        if len(jobs) == 1:
            compile_agent(jobs[0].ctx, jobs[0].agent)
            return [train_stage(runs[0], resume=resumes[0])]
        return StackedStages(runs, jobs[0].ctx.compile).run(resumes)


def _resumable(job: StageJob) -> bool:
    """Whether the stage has a checkpoint to resume from (else it starts afresh). A
    stage started but without a checkpoint (killed before its first one, or the file
    removed) is an error under --resume, which must not redo compute unasked; a fresh
    command (a shared source run another run started) or --restart starts it over."""
    stage_dir = job.stage_dir
    if (stage_dir / CHECKPOINT).exists():
        if job.ctx.restart and _lines_lost(stage_dir):
            for name in (CHECKPOINT, METRICS):
                if (stage_dir / name).exists():
                    (stage_dir / name).replace(stage_dir / f"{name}{ABANDONED}")
            say(f"{stage_dir}: its {METRICS} no longer holds the lines of its {CHECKPOINT}; "
                "restarting the stage (both kept as .abandoned)")
            return False
        return True
    if (stage_dir / METRICS).exists():
        if job.ctx.resuming and not job.ctx.restart:
            held = ", ".join(sorted(p.name for p in stage_dir.iterdir()
                                    if not p.name.startswith(".")))
            raise RunDirError(
                f"{stage_dir} was started but holds no {CHECKPOINT} (it holds {held}): "
                "there is nothing to resume it from. Start it over with: python -m "
                f"taco_bench.evaluate --resume {shlex.quote(str(job.ctx.run_dir))} --restart")
        stale = stage_dir / f"{METRICS}{ABANDONED}"
        (stage_dir / METRICS).replace(stale)
        say(f"{stage_dir}: no checkpoint was written before the stop; restarting the "
            f"stage (its partial metrics are kept as {stale.name})")
    return False


def _lines_lost(stage_dir: Path) -> bool:
    """Whether the stage's metrics file lost lines its checkpoint covers (--restart
    reads the checkpoint only to ask this)."""
    size = load_checkpoint(stage_dir / CHECKPOINT)["metrics_size"]
    return cover_problem(stage_dir / METRICS, size) is not None


@contextlib.contextmanager
def stage_lock(stage_dir: Path):
    """Hold the stage folder for this process; another one waits rather than racing."""
    stage_dir.mkdir(parents=True, exist_ok=True)
    try:
        import fcntl
    except ImportError:  # no advisory locks (Windows): run unguarded
        yield
        return
    with open(stage_dir / STAGE_LOCK, "w") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            say(f"{stage_dir} is in use by another process: waiting for it to finish")
            fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def evaluate_agent(agent: Method, plan: StagePlan, vector_mode: str, device,
                   failed: Callable[[str], MethodFailed] | None = None,
                   before_wave: Callable[[], None] | None = None,
                   goals: np.ndarray | None = None) -> EvalResult:
    """One evaluation of ``agent`` as the stage of ``plan`` (a seed's, on its env) makes
    it: the same envs, goals and waves, deterministic actions (what --verify repeats).
    ``failed``: the method's own failure (it raised, or acted NaN) is said as that
    error; ``before_wave``: called before each wave of episodes (it may raise to stop);
    ``goals``: other goals than the stage's ([tasks, episodes], --verify's extra ones)."""
    stage, seeds = plan.stage, plan.seeds
    policy = _evaluation_policy(agent, device, failed)
    envs = make_vector_env(plan.env_id, stage.num_envs, mode=vector_mode,
                           episode_length=stage.episode_length, goal_seed=seeds.goal_seed,
                           autoreset=gym.vector.AutoresetMode.DISABLED, **plan.env_kwargs)
    try:
        return evaluate(policy, envs, plan.tasks,
                        _evaluation_goals(plan) if goals is None else goals, before_wave)
    finally:
        envs.close()


def _evaluation_policy(agent: Method, device, failed: Callable[[str], MethodFailed] | None):
    """The agent's deterministic actions, its failures said as ``failed`` (if given)."""
    acting = agent_policy(agent, device, deterministic=True)
    if failed is None:
        return acting

    def policy(obs, task_ids):
        return checked_actions(acting, obs, task_ids, "evaluation", failed)
    return policy


def _evaluation_goals(plan: StagePlan):
    return evaluation_goals(len(plan.tasks), plan.stage.eval_episodes_per_task,
                            plan.seeds.eval_goals)


STOPPED_EVALUATING = ("before its evaluation ended (a method that does not learn keeps no "
                      "checkpoint: it is evaluated again)")


def evaluate_only(job: StageJob) -> list[Evaluation]:
    """Methods that do not learn are scored once; their curve is flat by definition. The
    stage folder gets what a trained stage's has for the evidence: metrics.jsonl (its
    header and the one evaluation) and policy.pt."""
    ctx, agent, stage_dir = job.ctx, job.agent, job.stage_dir
    policy = agent.policy_state()  # before the evaluation: what it evaluates with

    def failed(what: str) -> MethodFailed:
        return MethodFailed(f"method '{agent.name}' failed at env step 0 of {stage_dir}: "
                            f"{what}")
    # A stop asked (Ctrl-C, SIGTERM) ends the evaluation at its next wave: it keeps
    # nothing (no checkpoint: the stage is evaluated afresh each time it is asked for).
    result = evaluate_agent(agent, job.plan, ctx.request.vector_mode, ctx.device, failed,
                            lambda: raise_if_requested(STOPPED_EVALUATING))
    point = result.at(env_steps=0, updates=0)
    stage_dir.mkdir(parents=True, exist_ok=True)
    # Evaluated afresh each time the run is asked for; the sinks start at the first
    # write, after the cut, and take the stage up as a resumed one (no line twice).
    log = MetricsLog(stage_dir / METRICS, make_sinks(ctx.request.log, stage_dir))
    try:
        log.truncate(0)
        log.write(ctx.header(job.plan))
        log.write(EvalLine.of(point, wall_time=0.0))
    finally:
        log.close()
    save_checkpoint(stage_dir / POLICY, {"policy": policy, "eval": point.to_json()})
    video_dir = stage_video_dir(ctx.request, stage_dir)
    if video_dir is not None:
        # From the state it evaluated with: a policy that draws (random) acts again
        # as it did in the evaluation
        agent.load_policy_state(policy)
        _record_videos(job, failed, video_dir, result)
    return [point]


def _record_videos(job: StageJob, failed: Callable[[str], MethodFailed], video_dir: Path,
                   result: EvalResult) -> None:
    """--video of a stage evaluated without training: its evaluation's first episodes."""
    from taco_bench.loop.video import record_stage_videos

    plan = job.plan
    policy = _evaluation_policy(job.agent, job.ctx.device, failed)
    record_stage_videos(policy, plan.env_id, plan.stage, dict(plan.env_kwargs), plan.tasks,
                        _evaluation_goals(plan), plan.seeds.goal_seed, video_dir, result,
                        str(job.stage_dir))


def index_kwargs(tasks: tuple[str, ...], indices: list[int], num_tasks: int) -> dict:
    """Env kwargs that report the env's tasks as the agent's ``indices`` of ``num_tasks``."""
    return {"tasks": list(tasks), "task_indices": indices, "num_tasks": num_tasks} if len(
        tasks) > 1 else {"task_indices": indices, "num_tasks": num_tasks}

"""The training loop of a stage: collect, update, evaluate, checkpoint.

Per vector step: the policy picks actions (the exploration policy first), the envs
start stepping, the learner takes its gradient step(s) meanwhile on what the buffer
already holds, and the step's transitions are added. Sync and async envs follow
this same order, so they give the same numbers.

A :class:`StageLoop` is one seed's stage and its state (envs, replay, RNG streams,
evaluations, metrics, checkpoints), and its phases; :mod:`taco_bench.loop.drive` runs
the phases of one loop or of a stack's in lockstep.

Checkpoints fall on episode boundaries (all sub-envs truncate together), where an
env is fully described by its next episode's (task, goal) and its RNG: a resumed
run continues exactly where the checkpoint left it.

The loop talks to the agent only through the method contract
(:mod:`taco_bench.methods.base`) and to the envs' episodes only through
:mod:`taco_bench.envs.episodes`.
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from taco_bench.cards.plan import EnvKwargs, StagePlan
from taco_bench.cards.protocols import Stage, reaches
from taco_bench.cards.seeding import RunSeeds
from taco_bench.envs import episodes
from taco_bench.envs.cores import stack_cores
from taco_bench.envs.vector import VectorMode, make_vector_env
from taco_bench.logs.lines import ContinuedLine, EvalLine, Evaluation, Header, MethodLine, TrainLine
from taco_bench.logs.metrics_file import MetricsLog, cover_problem
from taco_bench.logs.sinks import make_sinks
from taco_bench.loop import stopping
from taco_bench.loop.allocator import keep_freed_memory
from taco_bench.loop.batch_layout import make_layout, probs_over_agent_tasks
from taco_bench.loop.evaluation import EvalResult, evaluate, evaluation_goals
from taco_bench.loop.policy import UniformExplorer, agent_policy
from taco_bench.loop.progress import Progress, SeedProgress
from taco_bench.loop.replay import ReplayBuffer
from taco_bench.loop.window import TrainWindow
from taco_bench.methods.base import Batch, Method
from taco_bench.store.checkpoint import CheckpointError, State, load_checkpoint, save_checkpoint
from taco_bench.store.run_files import BEST, CHECKPOINT, METRICS, POLICY, RunDirError, snapshot_file

INFO_KEYS = ("success", "task_index")  # all the loop reads from the envs' infos


class MethodFailed(RuntimeError):
    """The method being trained failed: its act or update raised, or it acted with
    NaN or Inf. Says which method and at which env step; the stage stops there, and
    its checkpoints are left as they are (evaluate exits with its own status)."""


def raised(err: BaseException) -> str:
    """'raised Name: message', the message on one line."""
    return f"raised {type(err).__name__}: {' '.join(str(err).split())}"


def checked_actions(policy: Callable, obs: np.ndarray, task_ids: np.ndarray, part: str,
                    failed: Callable[[str], MethodFailed]):
    """``policy(obs, task_ids)``, with a method's failure there said as ``failed(what)``:
    it raised, or gave NaN or Inf (the env would refuse them, in a worker process)."""
    try:
        actions = policy(obs, task_ids)
    except Exception as err:
        raise failed(f"acting ({part}), it {raised(err)}") from err
    if actions is not None:
        values = np.asarray(actions)
        if values.dtype.kind == "f" and not np.isfinite(values).all():
            rows = values.reshape(len(values), -1) if values.ndim else values.reshape(1, 1)
            bad = rows[~np.isfinite(rows).all(axis=1)][0].tolist()
            raise failed(f"it gave non-finite actions ({part}), e.g. {bad} (a NaN or Inf "
                         "often means a policy that diverged)")
    return actions


@dataclass
class StageRun:
    """Everything one stage of training needs: its plan (the stage's values, seeds, env
    and threshold, as the cards resolved them), and where and how it runs."""

    plan: StagePlan  # for one seed on one env (StagePlan.for_seed, on_env)
    agent: Method
    run_dir: Path
    device: torch.device
    vector_mode: VectorMode
    header: Header  # recorded as the first metrics line (cards, seeds, versions)
    task_probs: Sequence[float] | None = None  # P over the env's tasks (None: uniform)
    label: str = ""
    log_sinks: tuple[str, ...] = ()  # --log: TensorBoard / W&B beside metrics.jsonl
    video_dir: Path | None = None  # --video: each task's MP4 at the final evaluation
    # The cores of the env workers (one each); None: a lone run's share of the machine,
    # every usable core but the learner's (envs/cores.py)
    env_cores: Sequence[int] | None = None

    # What the loop reads of its plan, by the names it has always read them by
    @property
    def stage(self) -> Stage:
        return self.plan.stage

    @property
    def seeds(self) -> RunSeeds:
        assert self.plan.seeds is not None, "a StageRun's plan is one seed's (for_seed)"
        return self.plan.seeds

    @property
    def env_id(self) -> str:
        assert self.plan.env_id is not None, "a StageRun's plan is on its env (on_env)"
        return self.plan.env_id

    @property
    def tasks(self) -> tuple[str, ...]:  # the env's tasks, in its slot order
        return self.plan.tasks

    @property
    def env_kwargs(self) -> EnvKwargs:  # e.g. task_indices
        return self.plan.env_kwargs

    @property
    def success_threshold(self) -> float | None:  # transfer: note the first eval >= this
        return self.plan.threshold

    @property
    def stop_when_reached(self) -> bool:  # ...and stop there (the cost needs no more)
        return self.plan.stop_when_reached


@dataclass(frozen=True)
class BenchOptions:
    """Knobs only the benches (:mod:`taco_bench.bench`) turn; protocol runs never pass
    them, so they train with the defaults."""

    prebuild_envs: bool | None = None  # build every task env up front (None: if long)
    # Resumed, a finished run with fewer steps than this stage's trains on (the bench's
    # longer continuations). Off for protocol runs: a transfer stage that stopped at
    # its threshold is finished short of its budget and must stay finished.
    continue_finished: bool = False
    collect_only: bool = False  # act, step and store, never update (the collect bench)


@dataclass
class StageOutcome:
    evals: list[Evaluation]  # every evaluation, in order
    final: Evaluation
    best: dict[str, float | int | None]  # the best evaluation's mean_success and env_steps
    reached_at: int | None  # env steps of the first evaluation >= success_threshold
    env_steps: int
    updates: int
    wall_time: float
    seconds: dict[str, float] = field(default_factory=dict)  # this session's, per part


def save_policy(stage_dir: Path, agent: Method, final_eval: Evaluation) -> None:
    """The stage's final policy, with the evaluation it made (policy.pt: small, so that
    it can travel with a submission and be re-evaluated)."""
    save_checkpoint(stage_dir / POLICY, {"policy": agent.policy_state(),
                                         "eval": final_eval.to_json()})


def checkpoint_due(env_steps: int, boundary: int, interval: int) -> bool:
    """Whether the episode boundary at ``env_steps`` is the first one at or after a
    multiple of ``interval`` (boundaries come every ``boundary`` env steps).

    In a run from step 0 the boundaries fall on the multiples themselves (cards
    require it). A run continued past its end (it ended mid-episode, and the
    episodes then in progress start again) has its boundaries elsewhere; a test for
    the multiples themselves would never checkpoint it again.
    """
    return env_steps // interval > (env_steps - boundary) // interval


def still_finished(state: State, total_vector_steps: int,
                   continue_finished: bool) -> bool:
    """Whether a run resumed from checkpoint ``state`` has nothing left to do."""
    shorter = state["vstep"] < total_vector_steps
    return bool(state["finished"]) and not (continue_finished and shorter)


class StageLoop:
    """One seed's stage and its state, in phases that :func:`train_loops` runs.

    ``checkpoint_name``: the file its checkpoints are written to (a stack writes each
    round aside, and :meth:`commit` puts it in place once the round is whole);
    ``progress``: makes its progress bar, when the loop opens (None: a bar of its own);
    ``options``: the benches' knobs (protocol runs leave them as they are).
    """

    def __init__(self, run: StageRun, checkpoint_name: str = CHECKPOINT,
                 progress: Callable[[], Progress | SeedProgress] | None = None,
                 options: BenchOptions = BenchOptions()):
        self.run, self.stage, self.agent = run, run.stage, run.agent
        self.options = options
        self.checkpoint_name = checkpoint_name
        self.make_progress = progress or (lambda: Progress(self.stage.total_env_steps,
                                                           run.label))
        self.learns = self.agent.learns
        self.num_envs = self.stage.num_envs
        self.total_vector_steps = self.stage.total_env_steps // self.num_envs
        self.explore_vector_steps = self.stage.exploration_env_steps // self.num_envs
        spec = self.agent.spec
        self.explorer = UniformExplorer(run.seeds.explore, spec.action_dim)
        self.replay = None
        if self.learns:
            self.replay = ReplayBuffer(self.agent.config.replay_capacity, spec.obs_dim,
                                       spec.action_dim, spec.num_tasks, run.device,
                                       run.seeds.replay)
        self.set_probs(run.task_probs)
        self.goals = evaluation_goals(len(run.tasks), self.stage.eval_episodes_per_task,
                                      run.seeds.eval_goals)
        self.vstep, self.best = 0, {"mean_success": -1.0, "env_steps": None}
        # The evaluation points whose policy is kept (snapshots/<env_steps>.pt), which the
        # record hashes and --verify evaluates again against the curve
        self.snapshot_at = set(run.plan.snapshot_steps)
        self.evals: list[Evaluation] = []
        self.last_eval: EvalResult | None = None  # this session's latest, for --video
        self.reached_at: int | None = None
        self.elapsed = 0.0  # wall time of earlier sessions of this run (resume)
        self.timers: dict[str, float] = {}
        self.act_policy = agent_policy(self.agent, run.device, deterministic=False)
        eval_policy = agent_policy(self.agent, run.device, deterministic=True)
        self.eval_policy = lambda obs, ids: self._checked(eval_policy, obs, ids, "evaluation")
        self.pending: tuple | None = None  # the last step's transitions, not yet stored
        self.window = TrainWindow(run.tasks, 0)
        self.saved_vstep = -1  # the vector step of the last checkpoint written
        self.written_aside = False  # a checkpoint under checkpoint_name awaits commit()
        self.at_boundary = False

    # -- helpers ------------------------------------------------------------------------
    def set_probs(self, probs: Sequence[float] | None) -> None:
        """P over the env's tasks: where the env's resets draw and what batches hold."""
        self.probs = None if probs is None else [float(p) for p in probs]
        if self.learns:
            indices = self.run.env_kwargs.get("task_indices", range(len(self.run.tasks)))
            agent_probs = probs_over_agent_tasks(self.probs, indices, self.agent.spec.num_tasks)
            self.layout = make_layout(agent_probs, self.agent.config.batch_size)

    def _make_envs(self, autoreset):
        kwargs = dict(self.run.env_kwargs, info_keys=INFO_KEYS)
        if self.run.vector_mode == "async":
            cores = self.run.env_cores
            kwargs["cores"] = stack_cores(1, 0) if cores is None else cores
        return make_vector_env(self.run.env_id, self.num_envs, mode=self.run.vector_mode,
                               episode_length=self.stage.episode_length,
                               goal_seed=self.run.seeds.goal_seed, autoreset=autoreset,
                               task_probs=self.probs, **kwargs)

    def wall_time(self) -> float:
        return self.elapsed + time.perf_counter() - self.session_start

    @contextlib.contextmanager
    def timed(self, part: str):
        """Wall time per part of the loop (act, update, env, replay, eval, checkpoint),
        reported in the train lines: where a run's time goes."""
        start = time.perf_counter()
        yield
        self.add_time(part, time.perf_counter() - start)

    def add_time(self, part: str, seconds: float) -> None:
        """``seconds`` more spent in ``part`` (a stack's update: every seed's share is
        the whole of it, as each seed waits for all of it)."""
        self.timers[part] = self.timers.get(part, 0.0) + seconds

    # -- evaluation and logging ---------------------------------------------------------
    def evaluate(self, env_steps: int) -> EvalResult:
        result = evaluate(self.eval_policy, self.eval_envs, self.run.tasks, self.goals)
        self.last_eval = result
        point = result.at(env_steps, self.agent.updates)
        self.evals.append(point)
        self.log.write(EvalLine.of(point, self.wall_time()))
        record = point.to_json()  # as the checkpoints keep it
        threshold = self.run.success_threshold
        first_reach = (threshold is not None and self.reached_at is None
                       and reaches(result.mean_success, threshold))
        if first_reach:
            self.reached_at = env_steps
        # the schedule's snapshots, and the point n a target reached the threshold at
        # where it trains on past it (cards.protocols.kept_points: --verify checks n there)
        kept = env_steps in self.snapshot_at or (
            first_reach and self.snapshot_at and not self.run.stop_when_reached
            and env_steps < self.stage.total_env_steps)
        if kept:
            save_checkpoint(snapshot_file(self.run.run_dir, env_steps),
                            {"policy": self.agent.policy_state(), "eval": record})
        if result.mean_success >= self.best["mean_success"]:  # ties: the later, more trained
            self.best = {"mean_success": result.mean_success, "env_steps": env_steps}
            save_checkpoint(self.run.run_dir / BEST, {"agent": self.agent.state_dict(),
                                                      "eval": record})
        self.progress.update_success(result.mean_success)
        return result

    def log_train(self, env_steps: int) -> None:
        temperatures = dict(zip(self.agent.spec.task_names, self.agent.temperatures()))
        self.log.write(TrainLine(env_steps=env_steps, updates=self.agent.updates,
                                 wall_time=self.wall_time(), temperature=temperatures,
                                 seconds=dict(self.timers),
                                 diagnostics=self.agent.diagnostics(),
                                 **self.window.fields(env_steps)))
        self.window = TrainWindow(self.run.tasks, self.vstep * self.num_envs)

    # -- checkpoints ----------------------------------------------------------------------
    def save(self, finished: bool = False) -> None:
        self._store_pending()  # a checkpoint holds every transition so far
        state = {
            "finished": finished,
            "vstep": self.vstep, "best": self.best,
            "evals": [point.to_json() for point in self.evals],
            "reached_at": self.reached_at, "wall_time": self.wall_time(),
            "metrics_size": self.log.size(), "probs": self.probs,
            "agent": self.agent.state_dict(),
            "replay": None if self.replay is None else self.replay.state_dict(),
            "explore_rng": self.explorer.state(),
            "window": self.window.state_dict(),
            "env_episodes": [list(e) for e in episodes.current_episodes(self.envs)],
            "env_rngs": episodes.rng_states(self.envs),
            "fingerprint": self.run.header.fingerprint,
        }
        save_checkpoint(self.run.run_dir / self.checkpoint_name, state)
        self.saved_vstep = self.vstep
        self.written_aside = self.checkpoint_name != CHECKPOINT

    def commit(self) -> None:
        """A checkpoint written aside (a stack's round, once every seed's is on disk)
        put in place of the stage's; nothing to do where it writes that directly."""
        if self.written_aside:  # no file system call on the steps that wrote none
            os.replace(self.run.run_dir / self.checkpoint_name, self.run.run_dir / CHECKPOINT)
            self.written_aside = False

    def restore(self) -> tuple[np.ndarray, np.ndarray]:
        state = load_checkpoint(self.run.run_dir / CHECKPOINT)
        if state.get("fingerprint") != self.run.header.fingerprint:
            raise CheckpointError(
                f"{self.run.run_dir / CHECKPOINT} belongs to another configuration (method, "
                "cards, overrides or seed differ); resume with the command that started it")
        problem = cover_problem(self.log.path, state["metrics_size"])
        if problem:  # before anything is restored or written
            raise CheckpointError(
                f"{self.log.path}: {problem}, so {CHECKPOINT} cannot resume from it; start "
                "the stage over by adding --restart to the --resume command (the two files "
                "are kept, as .abandoned)")
        self.finished = still_finished(state, self.total_vector_steps,
                                       self.options.continue_finished)
        self.vstep, self.best = state["vstep"], state["best"]
        self.evals = [Evaluation.from_json(point, f"{self.run.run_dir / CHECKPOINT}: evals")
                      for point in state["evals"]]
        self.reached_at, self.elapsed = state["reached_at"], state["wall_time"]
        self.log.truncate(state["metrics_size"])
        if state["finished"] and not self.finished:
            # Its last checkpoint is mid-episode (a run's length need not be a whole
            # number of episodes), and the episodes in progress start again: the run
            # differs from one trained straight through by those partial episodes.
            done, total = self.vstep * self.num_envs, self.stage.total_env_steps
            self.log.write(ContinuedLine(env_steps=done, total_env_steps=total))
            print(f"{self.run.run_dir}: continuing a finished {done}-step run to {total} "
                  "steps (the episodes in progress at its end start again)", flush=True)
        self.agent.load_state_dict(state["agent"])
        if self.replay is not None:
            self.replay.load_state_dict(state["replay"])
        self.explorer.restore(state["explore_rng"])
        if state["probs"] != self.probs:
            self.set_probs(state["probs"])
            episodes.set_task_probs(self.envs, state["probs"])
        episodes.force_episodes(self.envs, state["env_episodes"])
        obs, info = self.envs.reset()
        episodes.set_rng_states(self.envs, state["env_rngs"])
        # The open "train" window continues where the stop left it.
        self.window = TrainWindow.from_state(self.run.tasks, state["window"], self.run.device)
        return obs, np.asarray(info["task_index"])

    # -- the loop's phases, which train_loops runs for one loop or several in lockstep --
    def open(self, resume: bool) -> None:
        """Build the envs and the log, and either start the stage (header, resets, the
        step-0 evaluation) or restore it from its checkpoint."""
        if stopping.requested() is not None:  # asked to stop before this stage began
            raise stopping.Stopped(stopping.requested(), "before this stage began (nothing of "
                                   "it to keep)")
        keep_freed_memory()
        run_dir = self.run.run_dir
        if not resume and ((run_dir / CHECKPOINT).exists() or (run_dir / METRICS).exists()):
            raise RunDirError(f"{run_dir} already holds a stage that was started: resume the "
                              "run it belongs to, or choose another --out")
        if resume and not (run_dir / CHECKPOINT).exists():
            raise RunDirError(f"{run_dir} has no {CHECKPOINT} to resume from")
        self.session_start = time.perf_counter()
        try:
            self._open(resume)
        except BaseException:
            self.close()  # what was built: env workers left open would hang the exit
            raise

    def _open(self, resume: bool) -> None:
        run_dir = self.run.run_dir
        self.log = MetricsLog(run_dir / METRICS, make_sinks(self.run.log_sinks, run_dir))
        self.envs = self._make_envs(gym.vector.AutoresetMode.SAME_STEP)
        self.eval_envs = self._make_envs(gym.vector.AutoresetMode.DISABLED)
        # Every task's MuJoCo model up front (0.15 s each, in parallel across the
        # workers) rather than a stall at each task's first episode, when the stage is
        # long enough for each training sub-env to meet every task. (The evaluation
        # envs build theirs in the first evaluation, at step 0.)
        episodes_per_env = self.total_vector_steps // self.stage.episode_length
        prebuild = self.options.prebuild_envs
        if prebuild or (prebuild is None and episodes_per_env >= 10 * len(self.run.tasks)):
            episodes.build_task_envs(self.envs)
        self.progress = self.make_progress()
        self.asynchronous = hasattr(self.envs, "step_async")
        # The episodes in progress, per sub-env: not in the checkpoint, which falls where
        # every sub-env has just ended one (a finished run continued past its end starts
        # its episodes in progress again, so they start from nothing there too).
        self.episode_success = np.zeros(self.num_envs, dtype=bool)
        self.episode_return = np.zeros(self.num_envs)
        self.stopped = False  # reached the threshold, and told to stop there
        if resume:
            self.obs, self.task_ids = self.restore()
            self.progress.resume_at(self.vstep * self.num_envs)
            if not self.finished:  # say where it goes on from: the stage's checkpoint
                print(f"resuming {self.run.label or run_dir} at env step "
                      f"{self.vstep * self.num_envs} of {self.stage.total_env_steps} (its "
                      f"{CHECKPOINT})", flush=True)
        else:
            self.finished = False
            self.log.write(self.run.header)
            obs, info = self.envs.reset(seed=list(self.run.seeds.env_seeds))
            self.obs, self.task_ids = obs, np.asarray(info["task_index"])
            self.evaluate(0)

    def running(self) -> bool:
        """Whether the stage has vector steps left (and was not stopped or finished)."""
        return not (self.finished or self.stopped) and self.vstep < self.total_vector_steps

    def begin_step(self) -> None:
        """Act, set the envs stepping (async envs), and store the last step's transitions."""
        self.exploring = self.vstep < self.explore_vector_steps
        with self.timed("act"):
            self.actions = self._actions(self.obs, self.task_ids, self.exploring)
        if self.asynchronous:  # the envs step while the agent learns
            self.envs.step_async(self.actions)
        with self.timed("replay"):
            self._store_pending()

    def end_step(self) -> None:
        """Wait for the envs' step (or take it, sync envs), then what follows a step:
        episode ends, the train line, evaluation, P's regrouping, checkpoints."""
        stage, n = self.stage, self.num_envs
        obs, task_ids, actions = self.obs, self.task_ids, self.actions
        self.at_boundary = False  # every sub-env ended its episode with this step
        with self.timed("env"):
            result = self.envs.step_wait() if self.asynchronous else self.envs.step(actions)
        next_obs, reward, terminated, truncated, info = result
        done = terminated | truncated
        with self.timed("replay"):
            step_success = np.asarray(info.get("success", np.zeros(n))) > 0
            real_next = next_obs
            if done.any():  # bootstrap from the real last observation, not the reset
                real_next = next_obs.copy()
                real_next[done] = np.stack(info["final_obs"][done])
                step_success = np.where(done, info["final_info"]["success"] > 0, step_success)
            self.episode_success |= step_success
            # Same-step autoreset: the reward of a step that ends an episode is that
            # episode's last (the observation is the next one's first).
            self.episode_return += reward
            if self.learns:
                self.pending = (obs, actions, reward, real_next, terminated, task_ids)
            if done.any():
                self._finished_episodes(done, task_ids)
        self.obs, self.task_ids = next_obs, np.asarray(info["task_index"])
        self.vstep += 1
        env_steps = self.vstep * n
        self.progress.advance(n, self.agent.updates)
        if self.exploring and self.vstep == self.explore_vector_steps:
            self.agent.end_exploration()
        last = self.vstep == self.total_vector_steps
        if done.all() and (env_steps - self.window.start_steps >= stage.log_interval or last):
            self.log_train(env_steps)
        if env_steps % stage.eval_interval == 0 or last:
            with self.timed("eval"):
                self.evaluate(env_steps)
            if self.reached_at is not None and self.run.stop_when_reached:
                self.stopped = True
                return
        if done.all():
            self.at_boundary = True
            self._maybe_regroup()
            if checkpoint_due(env_steps, n * stage.episode_length,
                              stage.checkpoint_interval) and not last:
                with self.timed("checkpoint"):
                    self.save()

    def stop_asked(self) -> bool:
        """Whether a signal asked to stop and this step ended at an episode boundary
        (where a checkpoint resumes exactly), with the stage not yet at its end."""
        return stopping.requested() is not None and self.at_boundary and self.running()

    def checkpoint_now(self) -> None:
        """A checkpoint at this boundary, unless the schedule has just written one."""
        if self.saved_vstep != self.vstep:
            with self.timed("checkpoint"):
                self.save()

    def finish(self) -> None:
        """The stage's last train line, its videos (--video), its final checkpoint and
        its final policy."""
        if not self.window.is_empty():
            self.log_train(self.vstep * self.num_envs)
        if self.run.video_dir is not None:
            self.record_videos()
        save_policy(self.run.run_dir, self.agent, self.evals[-1])
        self.save(finished=True)
        self.finished = True

    def record_videos(self) -> None:
        """Each task's first episode of the final evaluation (the last one: the loop
        has ended, and the policy is the one it evaluated), as an MP4."""
        from taco_bench.loop.video import record_stage_videos

        record_stage_videos(self.eval_policy, self.run.env_id, self.stage, self.run.env_kwargs,
                            self.run.tasks, self.goals, self.run.seeds.goal_seed,
                            self.run.video_dir, self.last_eval,
                            self.run.label or str(self.run.run_dir))

    def close(self) -> None:
        """Close what the stage opened (all of it, or what open() got to)."""
        for part in ("progress", "envs", "eval_envs", "log"):
            opened = getattr(self, part, None)
            if opened is not None:
                setattr(self, part, None)  # closed once, whichever way we got here
                opened.close()

    def outcome(self) -> StageOutcome:
        return StageOutcome(
            evals=self.evals, final=self.evals[-1], best=self.best, reached_at=self.reached_at,
            env_steps=self.vstep * self.num_envs, updates=self.agent.updates,
            wall_time=self.wall_time(), seconds=dict(self.timers),
        )

    # -- what the learner's step takes from the loop (train_loops) ----------------------
    def updates_now(self) -> int:
        """Gradient steps this vector step takes (after begin_step)."""
        if not self.learns or self.options.collect_only or len(self.replay) == 0:
            return 0
        if self.exploring and not self.agent.trains_during_exploration:
            return 0
        return self.agent.config.updates_per_vector_step

    def sample(self) -> Batch:
        """A batch from this loop's replay, laid out by its P."""
        return self.replay.sample(self.layout)

    def add_update(self, stats) -> None:
        """One update's diagnostics, for the train line's losses."""
        self.window.add_update(stats)

    def failed(self, what: str) -> MethodFailed:
        """The method's failure ``what``, said with its name, this step and the folder."""
        return MethodFailed(f"method '{self.agent.name}' failed at env step "
                            f"{self.vstep * self.num_envs} of {self.run.run_dir}: {what}")

    def _actions(self, obs: np.ndarray, task_ids: np.ndarray, exploring: bool) -> np.ndarray:
        if not exploring:
            return self._checked(self.act_policy, obs, task_ids, "training")
        actions = self._checked(self.agent.explore, obs, task_ids, "exploration")
        return self.explorer(self.num_envs) if actions is None else actions

    def _checked(self, policy, obs: np.ndarray, task_ids: np.ndarray, part: str):
        return checked_actions(policy, obs, task_ids, part, self.failed)

    def _finished_episodes(self, done: np.ndarray, task_ids: np.ndarray) -> None:
        names = self.agent.spec.task_names
        self.window.add_episodes([self.run.tasks.index(names[int(i)]) for i in task_ids[done]],
                                 self.episode_success[done], self.episode_return[done])
        self.episode_success[done] = False
        self.episode_return[done] = 0.0
        self.agent.new_episodes(done)

    def _store_pending(self) -> None:
        """Store the last step's transitions. The loop calls this once the envs are
        stepping again, so the copy overlaps MuJoCo; nothing reads the buffer before
        (the update comes after), and a checkpoint stores them first."""
        if self.pending is not None:
            self.replay.add(*self.pending)
            self.pending = None

    def _maybe_regroup(self) -> None:
        """Methods that adapt P (TaCo-online) are asked at episode boundaries."""
        update = self.agent.propose_task_probs(self.vstep * self.num_envs)
        if update is None:
            return
        probs, record = update
        env_probs = [probs[self.agent.spec.task_names.index(t)] for t in self.run.tasks]
        self.set_probs(env_probs)
        episodes.set_task_probs(self.envs, env_probs)
        self.log.write(MethodLine("task_groups", self.vstep * self.num_envs, record))

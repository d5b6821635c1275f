"""The training loop of one stage: collect, update, evaluate, checkpoint.

Per vector step: the policy picks actions (uniform random during exploration),
the envs start stepping, the agent takes its gradient step(s) meanwhile on what
the buffer already holds, and the step's transitions are added. Sync and async
envs follow this same order, so they give the same numbers.

Checkpoints fall on episode boundaries (all sub-envs truncate together), where an
env is fully described by its next episode's (task, goal) and its RNG: a resumed
run continues exactly where the checkpoint left it.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from taco_bench.cards.protocols import Stage
from taco_bench.envs.vector import VectorMode, make_vector_env
from taco_bench.runner.allocator import keep_freed_memory
from taco_bench.runner.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from taco_bench.runner.evaluation import EvalResult, Policy, evaluate, evaluation_goals
from taco_bench.runner.layout import make_layout
from taco_bench.runner.metrics_log import MetricsLog
from taco_bench.runner.progress import Progress
from taco_bench.runner.replay import ReplayBuffer
from taco_bench.runner.seeding import RunSeeds

INFO_KEYS = ("success", "task_index")  # all the loop reads from the envs' infos
LOG_EVERY_ENV_STEPS = 15_000  # a "train" metrics line at most this often
CHECKPOINT = "checkpoint.pt"
BEST = "best.pt"
METRICS = "metrics.jsonl"


class RunDirError(RuntimeError):
    """A run directory is not in the state the command expects."""


@dataclass
class StageRun:
    """Everything one stage of training needs."""

    agent: Any
    env_id: str
    tasks: tuple[str, ...]  # the env's tasks, in its slot order
    stage: Stage
    seeds: RunSeeds
    run_dir: Path
    device: torch.device
    vector_mode: VectorMode
    header: dict[str, Any]  # recorded as the first metrics line (cards, seeds, versions)
    env_kwargs: dict[str, Any] = field(default_factory=dict)  # e.g. task_indices
    task_probs: Sequence[float] | None = None  # P over the env's tasks
    success_threshold: float | None = None  # transfer: note the first eval >= this
    stop_when_reached: bool = False  # ...and stop there (the transfer cost needs no more)
    label: str = ""
    prebuild_envs: bool | None = None  # build every task env up front (None: if long)
    # Resumed, a finished run with fewer steps than this stage's trains on (the bench's
    # longer continuations). Off for protocol runs: a transfer stage that stopped at
    # its threshold is finished short of its budget and must stay finished.
    continue_finished: bool = False


@dataclass
class StageOutcome:
    evals: list[dict[str, Any]]  # every evaluation: env_steps, success per task, mean
    final: dict[str, Any]
    best: dict[str, Any]
    reached_at: int | None  # env steps of the first evaluation >= success_threshold
    env_steps: int
    updates: int
    wall_time: float


@contextlib.contextmanager
def one_cpu_thread():
    """Act on one CPU thread: a batch of E observations gains nothing from more, and
    torch's idle threads spin for a while after each parallel op, taking the cores the
    env workers are about to step on (measured on 2 cores: acting took 2x, and the envs
    1.5x, as long with 2 threads as with 1)."""
    threads = torch.get_num_threads()
    if threads == 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def agent_policy(agent: Any, device: torch.device, deterministic: bool) -> Policy:
    """``agent.act`` as a policy on numpy arrays (what the envs and ``evaluate`` use),
    on one thread when on the CPU."""
    threads = one_cpu_thread if device.type == "cpu" else contextlib.nullcontext

    def policy(obs: np.ndarray, task_ids: np.ndarray) -> np.ndarray:
        with threads():
            actions = agent.act(torch.as_tensor(obs, dtype=torch.float32, device=device),
                                torch.as_tensor(task_ids, dtype=torch.long, device=device),
                                deterministic=deterministic)
        return actions.cpu().numpy()

    return policy


def _uniform_explorer(seed: int, action_dim: int) -> Callable[[int], np.ndarray]:
    rng = np.random.default_rng(seed)

    def explore(num_envs: int) -> np.ndarray:
        return rng.uniform(-1.0, 1.0, size=(num_envs, action_dim)).astype(np.float32)

    explore.rng = rng  # type: ignore[attr-defined]  (its state goes into checkpoints)
    return explore


def probs_over_agent_tasks(env_probs: Sequence[float] | None, task_indices: Sequence[int],
                           num_agent_tasks: int) -> np.ndarray:
    """P over the agent's task indices, from P over the env's tasks (others get 0)."""
    p = np.ones(len(task_indices)) if env_probs is None else np.asarray(env_probs, dtype=float)
    probs = np.zeros(num_agent_tasks)
    probs[list(task_indices)] = p / p.sum()
    return probs


def checkpoint_due(env_steps: int, boundary: int, interval: int) -> bool:
    """Whether the episode boundary at ``env_steps`` is the first one at or after a
    multiple of ``interval`` (boundaries come every ``boundary`` env steps).

    In a run from step 0 the boundaries fall on the multiples themselves (cards
    require it). A run continued past its end (it ended mid-episode, and the
    episodes then in progress start again) has its boundaries elsewhere; a test for
    the multiples themselves would never checkpoint it again.
    """
    return env_steps // interval > (env_steps - boundary) // interval


def still_finished(state: dict[str, Any], total_vector_steps: int,
                   continue_finished: bool) -> bool:
    """Whether a run resumed from checkpoint ``state`` has nothing left to do."""
    shorter = state["vstep"] < total_vector_steps
    return bool(state["finished"]) and not (continue_finished and shorter)


class StageLoop:
    """One stage's loop and its state; ``run()`` trains it to the end."""

    def __init__(self, run: StageRun):
        self.run, self.stage, self.agent = run, run.stage, run.agent
        self.learns = getattr(self.agent, "learns", True)
        self.num_envs = self.stage.num_envs
        self.total_vector_steps = self.stage.total_env_steps // self.num_envs
        self.explore_vector_steps = self.stage.exploration_env_steps // self.num_envs
        spec = self.agent.spec
        self.explore = _uniform_explorer(run.seeds.explore, spec.action_dim)
        self.replay = None
        if self.learns:
            cfg = self.agent.config
            self.replay = ReplayBuffer(cfg.replay_capacity, spec.obs_dim, spec.action_dim,
                                       spec.num_tasks, run.device, run.seeds.replay)
        self.set_probs(run.task_probs)
        self.goals = evaluation_goals(len(run.tasks), self.stage.eval_episodes_per_task,
                                      run.seeds.eval_goals)
        self.vstep, self.best = 0, {"mean_success": -1.0, "env_steps": None}
        self.evals: list[dict[str, Any]] = []
        self.reached_at: int | None = None
        self.elapsed = 0.0  # wall time of earlier sessions of this run (resume)
        self.timers: dict[str, float] = {}
        self.act_policy, self.eval_policy = self._policy(False), self._policy(True)
        self.pending: tuple | None = None  # the last step's transitions, not yet stored
        self._reset_window()

    # -- helpers ------------------------------------------------------------------------
    def set_probs(self, probs: Sequence[float] | None) -> None:
        self.probs = None if probs is None else [float(p) for p in probs]
        if self.learns:
            indices = self.run.env_kwargs.get("task_indices", range(len(self.run.tasks)))
            agent_probs = probs_over_agent_tasks(self.probs, indices, self.agent.spec.num_tasks)
            self.layout = make_layout(agent_probs, self.agent.config.batch_size)

    def _reset_window(self) -> None:
        self.window = {"losses": {}, "updates": 0, "episodes": np.zeros(len(self.run.tasks)),
                       "successes": np.zeros(len(self.run.tasks)), "start": time.perf_counter(),
                       "start_steps": self.vstep * self.num_envs}

    def _make_envs(self, autoreset):
        kwargs = dict(self.run.env_kwargs, info_keys=INFO_KEYS)
        return make_vector_env(self.run.env_id, self.num_envs, mode=self.run.vector_mode,
                               episode_length=self.stage.episode_length,
                               goal_seed=self.run.seeds.goal_seed, autoreset=autoreset,
                               task_probs=self.probs, **kwargs)

    def _policy(self, deterministic: bool):
        return agent_policy(self.agent, self.run.device, deterministic)

    # -- evaluation and logging ---------------------------------------------------------
    def evaluate(self, env_steps: int) -> EvalResult:
        result = evaluate(self.eval_policy, self.eval_envs, self.run.tasks, self.goals)
        record = {"env_steps": env_steps, "updates": self.agent_updates(),
                  "success": result.per_task(), "mean_success": result.mean_success,
                  "returns": dict(zip(result.tasks, result.returns.mean(axis=1).tolist()))}
        self.evals.append(record)
        self.log.write("eval", wall_time=self.wall_time(), **record)
        if result.mean_success >= self.best["mean_success"]:  # ties: the later, more trained
            self.best = {"mean_success": result.mean_success, "env_steps": env_steps}
            save_checkpoint(self.run.run_dir / BEST, {"agent": self.agent.state_dict(),
                                                      "eval": record})
        threshold = self.run.success_threshold
        if threshold is not None and self.reached_at is None and result.mean_success >= threshold:
            self.reached_at = env_steps
        self.progress.update_success(result.mean_success)
        return result

    def agent_updates(self) -> int:
        return int(getattr(self.agent, "updates", 0))

    def wall_time(self) -> float:
        return self.elapsed + time.perf_counter() - self.session_start

    def log_train(self, env_steps: int) -> None:
        w = self.window
        seconds = max(time.perf_counter() - w["start"], 1e-9)
        losses = {k: float(v) / max(w["updates"], 1) for k, v in w["losses"].items()}
        success = {t: (float(s / n) if n else None)
                   for t, s, n in zip(self.run.tasks, w["successes"], w["episodes"])}
        temps = getattr(self.agent, "temperatures", lambda: [])()
        extra = getattr(self.agent, "diagnostics", dict)()
        self.log.write("train", env_steps=env_steps, updates=self.agent_updates(),
                       wall_time=self.wall_time(),
                       env_steps_per_s=(env_steps - w["start_steps"]) / seconds,
                       updates_per_s=w["updates"] / seconds, losses=losses,
                       temperature=dict(zip(self.agent.spec.task_names, temps)),
                       train_success=success, seconds=dict(self.timers), **extra)
        self._reset_window()

    # -- checkpoints ----------------------------------------------------------------------
    def save(self, finished: bool = False) -> None:
        self._store_pending()  # a checkpoint holds every transition so far
        state = {
            "finished": finished,
            "vstep": self.vstep, "best": self.best, "evals": self.evals,
            "reached_at": self.reached_at, "wall_time": self.wall_time(),
            "metrics_size": self.log.size(), "probs": self.probs,
            "agent": self.agent.state_dict(),
            "replay": None if self.replay is None else self.replay.state_dict(),
            "explore_rng": self.explore.rng.bit_generator.state,
            "window": {"losses": {k: v.detach().cpu() if torch.is_tensor(v) else v
                                  for k, v in self.window["losses"].items()},
                       "updates": self.window["updates"],
                       "episodes": self.window["episodes"].tolist(),
                       "successes": self.window["successes"].tolist(),
                       "start_steps": self.window["start_steps"]},
            "env_episodes": [list(e) for e in self.envs.get_attr("current_episode")],
            "env_rngs": [g.bit_generator.state for g in self.envs.get_attr("np_random")],
            "fingerprint": self.run.header.get("fingerprint"),
        }
        save_checkpoint(self.run.run_dir / CHECKPOINT, state)

    def restore(self) -> tuple[np.ndarray, np.ndarray]:
        state = load_checkpoint(self.run.run_dir / CHECKPOINT)
        if state.get("fingerprint") != self.run.header.get("fingerprint"):
            raise CheckpointError(
                f"{self.run.run_dir / CHECKPOINT} belongs to another configuration (method, "
                "cards, overrides or seed differ); resume with the command that started it")
        self.finished = still_finished(state, self.total_vector_steps,
                                       self.run.continue_finished)
        self.vstep, self.best, self.evals = state["vstep"], state["best"], state["evals"]
        self.reached_at, self.elapsed = state["reached_at"], state["wall_time"]
        self.log.truncate(state["metrics_size"])
        if state["finished"] and not self.finished:
            # Its last checkpoint is mid-episode (a run's length need not be a whole
            # number of episodes), and the episodes in progress start again: the run
            # differs from one trained straight through by those partial episodes.
            done, total = self.vstep * self.num_envs, self.stage.total_env_steps
            self.log.write("continued", env_steps=done, total_env_steps=total)
            print(f"{self.run.run_dir}: continuing a finished {done}-step run to {total} "
                  "steps (the episodes in progress at its end start again)", flush=True)
        self.agent.load_state_dict(state["agent"])
        if self.replay is not None:
            self.replay.load_state_dict(state["replay"])
        self.explore.rng.bit_generator.state = state["explore_rng"]
        if state["probs"] != self.probs:
            self.set_probs(state["probs"])
            self.envs.call("set_task_probs", state["probs"])
        self.envs.set_attr("forced_episode", [tuple(e) for e in state["env_episodes"]])
        obs, info = self.envs.reset()
        generators = []
        for saved in state["env_rngs"]:
            generator = np.random.Generator(np.random.PCG64())
            generator.bit_generator.state = saved
            generators.append(generator)
        self.envs.set_attr("np_random", generators)
        # The open "train" window continues: the next train line must sum the same
        # updates and episodes, in the same float32 arithmetic, as without the stop.
        saved = state["window"]
        self.window = {
            "losses": {k: v.to(self.run.device) if torch.is_tensor(v) else v
                       for k, v in saved["losses"].items()},
            "updates": saved["updates"], "episodes": np.asarray(saved["episodes"]),
            "successes": np.asarray(saved["successes"]), "start_steps": saved["start_steps"],
            "start": time.perf_counter(),
        }
        return obs, np.asarray(info["task_index"])

    # -- the loop -------------------------------------------------------------------------
    def run_stage(self, resume: bool) -> StageOutcome:
        keep_freed_memory()
        run_dir = self.run.run_dir
        if not resume and ((run_dir / CHECKPOINT).exists() or (run_dir / METRICS).exists()):
            raise RunDirError(f"{run_dir} already holds a run: continue it with --resume "
                              f"{run_dir}, or choose another --out")
        if resume and not (run_dir / CHECKPOINT).exists():
            raise RunDirError(f"{run_dir} has no {CHECKPOINT} to resume from")
        self.session_start = time.perf_counter()
        self.log = MetricsLog(run_dir / METRICS)
        self.envs = self._make_envs(gym.vector.AutoresetMode.SAME_STEP)
        self.eval_envs = self._make_envs(gym.vector.AutoresetMode.DISABLED)
        # Every task's MuJoCo model up front (0.15 s each, in parallel across the
        # workers) rather than a stall at each task's first episode, when the stage is
        # long enough for each training sub-env to meet every task. (The evaluation
        # envs build theirs in the first evaluation, at step 0.)
        episodes_per_env = self.total_vector_steps // self.stage.episode_length
        prebuild = self.run.prebuild_envs
        if prebuild or (prebuild is None and episodes_per_env >= 10 * len(self.run.tasks)):
            self.envs.call("build_task_envs")
        self.progress = Progress(self.stage.total_env_steps, self.run.label)
        try:
            if resume:
                obs, task_ids = self.restore()
                self.progress.resume_at(self.vstep * self.num_envs)
                if self.finished:  # nothing left to do: report what it reached
                    return self._outcome()
            else:
                self.log.write("header", **self.run.header)
                obs, info = self.envs.reset(seed=list(self.run.seeds.env_seeds))
                task_ids = np.asarray(info["task_index"])
                self.evaluate(0)
            self._loop(obs, task_ids)
        finally:
            self.progress.close()
            self.envs.close()
            self.eval_envs.close()
            self.log.close()
        return self._outcome()

    def _outcome(self) -> StageOutcome:
        return StageOutcome(
            evals=self.evals, final=self.evals[-1], best=self.best, reached_at=self.reached_at,
            env_steps=self.vstep * self.num_envs, updates=self.agent_updates(),
            wall_time=self.wall_time(),
        )

    def _updates_now(self, exploring: bool) -> int:
        if not self.learns or len(self.replay) == 0:
            return 0
        if exploring and not getattr(self.agent, "trains_during_exploration", False):
            return 0
        return self.agent.config.updates_per_vector_step

    @contextlib.contextmanager
    def timed(self, part: str):
        """Wall time per part of the loop (act, update, env, replay, eval, checkpoint),
        reported in the train lines: where a run's time goes."""
        start = time.perf_counter()
        yield
        self.timers[part] = self.timers.get(part, 0.0) + time.perf_counter() - start

    def _actions(self, obs: np.ndarray, task_ids: np.ndarray, exploring: bool) -> np.ndarray:
        actions = None
        if exploring and hasattr(self.agent, "explore"):
            actions = self.agent.explore(obs, task_ids)  # None: no exploration of its own
        if actions is None:
            actions = (self.explore(self.num_envs) if exploring
                       else self.act_policy(obs, task_ids))
        return actions

    def _learn(self, exploring: bool) -> None:
        for _ in range(self._updates_now(exploring)):
            stats = self.agent.update(self.replay.sample(self.layout))
            for key, value in stats.items():
                self.window["losses"][key] = self.window["losses"].get(key, 0.0) + value
            self.window["updates"] += 1

    def _finished_episodes(self, done: np.ndarray, task_ids: np.ndarray,
                           episode_success: np.ndarray) -> None:
        slots = [self.run.tasks.index(t) for t in self._task_names(task_ids[done])]
        np.add.at(self.window["episodes"], slots, 1)
        np.add.at(self.window["successes"], slots, episode_success[done])
        episode_success[done] = False
        if hasattr(self.agent, "new_episodes"):
            self.agent.new_episodes(done)

    def _loop(self, obs: np.ndarray, task_ids: np.ndarray) -> None:
        stage, n = self.stage, self.num_envs
        asynchronous = hasattr(self.envs, "step_async")
        episode_success = np.zeros(n, dtype=bool)
        end_of_exploration = getattr(self.agent, "end_exploration", None)
        while self.vstep < self.total_vector_steps:
            exploring = self.vstep < self.explore_vector_steps
            with self.timed("act"):
                actions = self._actions(obs, task_ids, exploring)
            if asynchronous:  # the envs step while the agent learns
                self.envs.step_async(actions)
            with self.timed("replay"):
                self._store_pending()
            with self.timed("update"):
                self._learn(exploring)
            with self.timed("env"):
                result = self.envs.step_wait() if asynchronous else self.envs.step(actions)
            next_obs, reward, terminated, truncated, info = result
            done = terminated | truncated
            with self.timed("replay"):
                step_success = np.asarray(info.get("success", np.zeros(n))) > 0
                real_next = next_obs
                if done.any():  # bootstrap from the real last observation, not the reset
                    real_next = next_obs.copy()
                    real_next[done] = np.stack(info["final_obs"][done])
                    step_success = np.where(done, info["final_info"]["success"] > 0,
                                            step_success)
                episode_success |= step_success
                if self.learns:
                    self.pending = (obs, actions, reward, real_next, terminated, task_ids)
                if done.any():
                    self._finished_episodes(done, task_ids, episode_success)
            obs, task_ids = next_obs, np.asarray(info["task_index"])
            self.vstep += 1
            env_steps = self.vstep * n
            self.progress.advance(n, self.agent_updates())
            if exploring and self.vstep == self.explore_vector_steps and end_of_exploration:
                end_of_exploration()
            last = self.vstep == self.total_vector_steps
            if done.all() and (env_steps - self.window["start_steps"] >= LOG_EVERY_ENV_STEPS
                               or last):
                self.log_train(env_steps)
            if env_steps % stage.eval_interval == 0 or last:
                with self.timed("eval"):
                    self.evaluate(env_steps)
                if self.reached_at is not None and self.run.stop_when_reached:
                    break
            if done.all():
                self._maybe_regroup()
                if checkpoint_due(env_steps, n * stage.episode_length,
                                  stage.checkpoint_interval) and not last:
                    with self.timed("checkpoint"):
                        self.save()
        if self.window["updates"] or self.window["episodes"].any():
            self.log_train(self.vstep * n)
        self.save(finished=True)

    def _store_pending(self) -> None:
        """Store the last step's transitions. The loop calls this once the envs are
        stepping again, so the copy overlaps MuJoCo; nothing reads the buffer before
        (the update comes after), and a checkpoint stores them first."""
        if self.pending is not None:
            self.replay.add(*self.pending)
            self.pending = None

    def _task_names(self, agent_task_ids: np.ndarray) -> list[str]:
        names = self.agent.spec.task_names
        return [names[int(i)] for i in agent_task_ids]

    def _maybe_regroup(self) -> None:
        """Methods that adapt P (TaCo-online) are asked at episode boundaries."""
        propose = getattr(self.agent, "propose_task_probs", None)
        if propose is None:
            return
        update = propose(self.vstep * self.num_envs)
        if update is None:
            return
        probs, record = update
        env_probs = [probs[self.agent.spec.task_names.index(t)] for t in self.run.tasks]
        self.set_probs(env_probs)
        self.envs.call("set_task_probs", env_probs)
        self.log.write("task_groups", env_steps=self.vstep * self.num_envs, **record)


def train_stage(run: StageRun, resume: bool = False) -> StageOutcome:
    run.run_dir.mkdir(parents=True, exist_ok=True)
    return StageLoop(run).run_stage(resume)


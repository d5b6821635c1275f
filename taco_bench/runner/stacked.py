"""Several seeds' stages in lockstep, with one stacked update between their steps.

Each seed keeps its own :class:`~taco_bench.runner.train.StageLoop`: its envs, replay,
RNG streams, evaluations, metrics and checkpoints, in the folder a lone run of it
would use. Per vector step every live loop acts and sets its envs stepping, then the
method's stacked update (``Method.stack``) takes one gradient step for all of them
on their own batches, then every loop finishes its step.

Checkpoints of a stack are committed together: every loop writes
``checkpoint.pt.pending``, and once all of a round's are on disk each is renamed
over ``checkpoint.pt``. A stack killed half-way through a round resumes from the last
complete one (:func:`reconcile_pending`), so its seeds restart at one vector step, as
its single Adam step count requires.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from pathlib import Path

from taco_bench.methods.base import Method
from taco_bench.runner import stopping
from taco_bench.runner.checkpoint import load_checkpoint
from taco_bench.runner.progress import Progress, SeedProgress
from taco_bench.runner.train import CHECKPOINT, StageLoop, StageOutcome, StageRun, raised

PENDING = CHECKPOINT + ".pending"


def reconcile_pending(stage_dirs: Sequence[Path]) -> None:
    """Finish or undo the last checkpoint round of a stack that was stopped.

    The round's pending files were all written at one vector step V. It completed if
    every seed that was still training has its checkpoint at V (pending or renamed);
    then its pending files are renamed. Otherwise the round is dropped and every seed
    resumes from the round before. A lone run's pending file is always its own
    complete round.
    """
    pending = [d for d in stage_dirs if (d / PENDING).exists()]
    if not pending:
        return
    rounds = {d: load_checkpoint(d / PENDING)["vstep"] for d in pending}
    step = max(rounds.values())
    complete = True
    for folder in stage_dirs:
        if folder in rounds:
            continue
        if (folder / CHECKPOINT).exists():
            state = load_checkpoint(folder / CHECKPOINT)
            behind = state["vstep"] < step and not state["finished"]
        else:
            behind = True
        complete = complete and not behind
    for folder in pending:
        if complete and rounds[folder] == step:
            os.replace(folder / PENDING, folder / CHECKPOINT)
        else:
            (folder / PENDING).unlink()


class StackedStages:
    """Runs ``runs`` (one per seed, of one stage) with ``agents[0].stack(agents)``."""

    def __init__(self, runs: Sequence[StageRun], compile_mode: str | None = None):
        agents: list[Method] = [run.agent for run in runs]
        self.learner = type(agents[0]).stack(agents)
        if compile_mode is not None:
            self.learner.compile_update(compile_mode)
        self.loops = [StageLoop(run) for run in runs]
        labels = [run.label for run in runs]
        self.progress = Progress(sum(run.stage.total_env_steps for run in runs),
                                 f"{labels[0]} .. {labels[-1]} (stack of {len(runs)})")
        successes: dict[int, float] = {}
        for seed, loop in enumerate(self.loops):
            loop.checkpoint_name = PENDING  # renamed by _commit once the round is written
            loop.make_progress = (lambda seed=seed: SeedProgress(self.progress, seed,
                                                                 successes))

    def run(self, resumes: Sequence[bool]) -> list[StageOutcome]:
        opened = []
        try:
            for loop, resume in zip(self.loops, resumes):
                loop.open(resume)
                opened.append(loop)
            while any(loop.running() for loop in self.loops):
                live = [loop for loop in self.loops if loop.running()]
                for loop in live:
                    loop.begin_step()
                start = time.perf_counter()
                self._learn(live[0].updates_now())
                for loop in live:  # each seed's timers show the stack's update time
                    loop.timers["update"] = loop.timers.get("update", 0.0) + (
                        time.perf_counter() - start)
                for loop in live:
                    loop.end_step()
                for loop in live:
                    if not loop.running():
                        loop.finish()
                asked = [loop for loop in live if loop.stop_asked()]
                if asked:  # in lockstep: every live loop is at the same boundary
                    for loop in asked:
                        loop.checkpoint_now()
                    self._commit()
                    raise stopping.Stopped(stopping.requested())
                self._commit()
        finally:
            for loop in opened:
                loop.close()
            self.progress.close()
        return [loop.outcome() for loop in self.loops]

    def _learn(self, updates: int) -> None:
        active = [loop.running() for loop in self.loops]
        for _ in range(updates):
            batches = [loop.replay.sample(loop.layout) for loop in self.loops]
            try:
                stats = self.learner.update(batches, active)
            except Exception as err:  # one update for every seed: the first live one says it
                first = next(loop for loop, live in zip(self.loops, active) if live)
                raise first._failed(f"the stacked update of {len(self.loops)} seeds "
                                    f"{raised(err)}") from err
            for loop, seed_stats, live in zip(self.loops, stats, active):
                if live:
                    loop.window.add_update(seed_stats)

    def _commit(self) -> None:
        for loop in self.loops:
            pending = loop.run.run_dir / PENDING
            if pending.exists():
                os.replace(pending, loop.run.run_dir / CHECKPOINT)

"""Several seeds' stages in lockstep, with one stacked update between their steps.

Each seed keeps its own :class:`~taco_bench.loop.stage_loop.StageLoop`: its envs, replay,
RNG streams, evaluations, metrics and checkpoints, in the folder a lone run of it
would use. :func:`~taco_bench.loop.stage_loop.train_loops` runs them as it runs a lone
one, with the method's stacked update (``Method.stack``) as their learner: one
gradient step for all of them, each on its own batch.

Checkpoints of a stack are committed together: every loop writes
``checkpoint.pt.pending``, and once all of a round's are on disk each is renamed
over ``checkpoint.pt``. A stack killed half-way through a round resumes from the last
complete one (:func:`reconcile_pending`), so its seeds restart at one vector step, as
its single Adam step count requires.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from functools import partial
from pathlib import Path
from typing import Any

from taco_bench.loop.drive import train_loops
from taco_bench.loop.progress import Progress, SeedProgress
from taco_bench.loop.stage_loop import StageLoop, StageOutcome, StageRun
from taco_bench.methods.base import Batch, Method
from taco_bench.store.checkpoint import load_checkpoint
from taco_bench.store.run_files import CHECKPOINT, PENDING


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


class StackLearner:
    """A stack's learner: the method's stacked update (``Method.stack``), one gradient
    step for every seed on its own batch."""

    def __init__(self, agents: Sequence[Method]):
        self.stacked = type(agents[0]).stack(agents)
        self.what = f"the stacked update of {len(agents)} seeds"

    def update(self, batches: Sequence[Batch], active: Sequence[bool]) -> list[Any]:
        return self.stacked.update(batches, active)

    def compile_update(self, mode: str) -> bool:
        return self.stacked.compile_update(mode)


class StackedStages:
    """Runs ``runs`` (one per seed, of one stage) with ``agents[0].stack(agents)``: each
    seed's loop writes its checkpoints aside (:data:`PENDING`) and has its share of
    one progress bar; :func:`~taco_bench.loop.stage_loop.train_loops` runs them."""

    def __init__(self, runs: Sequence[StageRun], compile_mode: str | None = None):
        self.learner = StackLearner([run.agent for run in runs])
        if compile_mode is not None:
            self.learner.compile_update(compile_mode)
        labels = [run.label for run in runs]
        self.progress = Progress(sum(run.stage.total_env_steps for run in runs),
                                 f"{labels[0]} .. {labels[-1]} (stack of {len(runs)})")
        successes: dict[int, float] = {}
        self.loops = [StageLoop(run, checkpoint_name=PENDING,
                                progress=partial(SeedProgress, self.progress, seed, successes))
                      for seed, run in enumerate(runs)]

    def run(self, resumes: Sequence[bool]) -> list[StageOutcome]:
        try:
            return train_loops(self.loops, self.learner, resumes)
        finally:
            self.progress.close()

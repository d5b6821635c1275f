"""What drives the stage loops: one phase order for one seed's stage or a stack's.

:func:`train_loops` runs the phases of one or several :class:`StageLoop` in lockstep,
with one learner for their updates. A lone run is a stack of one: its learner is the
agent's own update (:class:`AgentLearner`, bit for bit what a lone run always did);
a stack's is the method's stacked update (:mod:`taco_bench.loop.stack`).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any, Protocol

from taco_bench.loop import stopping
from taco_bench.loop.stage_loop import BenchOptions, StageLoop, StageOutcome, StageRun, raised
from taco_bench.methods.base import Batch, Method


class Learner(Protocol):
    """What takes the gradient steps of the loops that :func:`train_loops` runs."""

    what: str  # its update, as a failure names it: "its update raised ..."

    def update(self, batches: Sequence[Batch], active: Sequence[bool]) -> Sequence[Any]:
        """One gradient step on each loop's batch; each loop's diagnostics. An inactive
        loop (its stage has ended) is left as it was."""


class AgentLearner:
    """A lone loop's learner: its agent's own ``update`` on its one batch. Not the
    stacked update of one seed, whose batched matmuls round otherwise."""

    what = "its update"

    def __init__(self, agent: Method):
        self.agent = agent

    def update(self, batches: Sequence[Batch], active: Sequence[bool]) -> list[Any]:
        (batch,) = batches
        return [self.agent.update(batch)]


def train_loops(loops: Sequence[StageLoop], learner: Learner,
                resumes: Sequence[bool]) -> list[StageOutcome]:
    """Train the loops' stages to their end (or resume them and do so), in lockstep:
    per vector step every live loop acts and sets its envs stepping, the learner takes
    the step's gradient steps for all of them, then every loop finishes its step. Each
    loop's envs are closed at the end, whichever way it comes.

    A stop asked (Ctrl-C, SIGTERM) is taken at the next episode boundary (in lockstep,
    every live loop's), where each writes a checkpoint; then :class:`stopping.Stopped`.
    """
    opened = []
    try:
        for loop, resume in zip(loops, resumes):
            loop.open(resume)
            opened.append(loop)
        while any(loop.running() for loop in loops):
            live = [loop for loop in loops if loop.running()]
            for loop in live:
                loop.begin_step()
            start = time.perf_counter()
            _learn(loops, learner, live[0].updates_now())
            for loop in live:  # each loop waited for the whole of it
                loop.add_time("update", time.perf_counter() - start)
            for loop in live:
                loop.end_step()
            for loop in live:
                if not loop.running():
                    loop.finish()
            asked = [loop for loop in live if loop.stop_asked()]
            for loop in asked:
                loop.checkpoint_now()
            for loop in loops:  # the round written (a stack's), put in place together
                loop.commit()
            if asked:
                raise stopping.Stopped(stopping.requested())
        for loop in loops:  # a stage that had no step left to take ends here
            if not loop.finished:
                loop.finish()
                loop.commit()
    finally:
        for loop in opened:
            loop.close()
    return [loop.outcome() for loop in loops]


def _learn(loops: Sequence[StageLoop], learner: Learner, updates: int) -> None:
    """This vector step's ``updates`` gradient steps, each on a batch of every loop's
    (an ended loop's too: a stack's update takes one per seed, and leaves it as it was)."""
    active = [loop.running() for loop in loops]
    for _ in range(updates):
        batches = [loop.sample() for loop in loops]
        try:
            stats = learner.update(batches, active)
        except Exception as err:  # one update for every loop: the first live one says it
            first = next(loop for loop, live in zip(loops, active) if live)
            raise first.failed(f"{learner.what} {raised(err)}") from err
        for loop, loop_stats, live in zip(loops, stats, active):
            if live:
                loop.add_update(loop_stats)


def train_loop(loop: StageLoop, resume: bool = False) -> StageOutcome:
    """One loop trained on its own: a stack of one, with its agent's own update."""
    return train_loops([loop], AgentLearner(loop.agent), [resume])[0]


def train_stage(run: StageRun, resume: bool = False,
                options: BenchOptions | None = None) -> StageOutcome:
    """A lone run of one stage (``options``: the benches' knobs; None: a protocol run's)."""
    run.run_dir.mkdir(parents=True, exist_ok=True)
    return train_loop(StageLoop(run, options=options or BenchOptions()), resume)

"""Log sinks: TensorBoard and Weights & Biases, fed from the metrics stream.

``metrics.jsonl`` stays the one source of truth (a resumed run cuts it back to its
checkpoint and writes on). A sink sees each line as it is written, and at its start
the lines the file already holds, so that it can continue the same curves after a
resume without a step twice:

* TensorBoard (``<stage>/tensorboard/``): a resumed writer opens with
  ``purge_step`` at the last step the file kept, which tells TensorBoard to drop
  every event of that step and later written before the stop; the kept lines of that
  step are written again. Events are flushed per line, so a killed run loses none.
* W&B (``<stage>/wandb/``, offline unless ``WANDB_MODE`` says otherwise): the same
  run id (``wandb-state.json``), resumed. Line n of the file is history row n, and a
  resumed run reads W&B's own log of the run (logs/wandb_log.py) to skip the rows
  it holds: the lines a resumed run writes again (the same numbers: a resumed run
  repeats itself) are not logged twice, and a row W&B lost to a kill comes again.

Both are optional extras: ``pip install taco-bench[tensorboard]`` / ``[wandb]``.
A new sink is one class with the three methods of :class:`Sink` (built from its stage
folder) and one entry in :data:`SINKS`, as SB3's output formats are.
"""

from __future__ import annotations

import json
import os
import secrets
import shlex
import string
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

from taco_bench.logs.lines import MetricsLine
from taco_bench.logs.scalars import (
    HEADER_KIND,
    STEP_KEY,
    header_of,
    line_scalars,
    line_step,
)
from taco_bench.store.atomic import atomic_write_text
from taco_bench.store.reading import MIB, load_json
from taco_bench.store.run_files import TENSORBOARD_DIR, WANDB_DIR, WANDB_STATE

WANDB_PROJECT = "taco-bench"  # unless WANDB_PROJECT names another


class SinkError(RuntimeError):
    """A sink cannot start: its package is missing, or its saved state is unreadable."""


class Sink(Protocol):
    def start(self, kept: list[MetricsLine]) -> None:
        """Open, given the lines the metrics file holds now (empty for a new stage)."""

    def emit(self, line: MetricsLine) -> None: ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class SinkKind:
    """What ``--log NAME`` makes: the sink of a stage folder, and the package it needs
    (checked before any run starts) with the extra that installs it."""

    make: Callable[[Path], Sink]
    module: str
    extra: str


def check_sinks(names: tuple[str, ...]) -> None:
    """Fail before any run starts if a sink is unknown or its package is missing."""
    for name in names:
        if name not in SINKS:
            raise SinkError(f"unknown --log sink {name!r}; the sinks are: {', '.join(SINKS)}")
        kind = SINKS[name]
        try:
            __import__(kind.module)
        except ImportError as err:
            raise SinkError(f"--log {name} needs the {name} package ({err}); install it with "
                            f"pip install 'taco-bench[{kind.extra}]'") from None


def make_sinks(names: tuple[str, ...], stage_dir: Path) -> list[Sink]:
    check_sinks(names)
    return [SINKS[name].make(stage_dir) for name in names]


def run_name(stage_dir: Path, header: MetricsLine) -> str:
    """``<protocol>/<method>/<budget>/seed-<n>[/<target>]``: the stage's place in --out."""
    parts = Path(stage_dir).resolve().parts
    protocol = header.get("protocol", {}).get("name")
    if protocol in parts:  # the layout of runner/request.py
        return "/".join(parts[parts.index(protocol):])
    return "/".join(parts[-4:])


class TensorBoardSink:
    def __init__(self, stage_dir: Path):
        self.log_dir = Path(stage_dir) / TENSORBOARD_DIR
        self.writer = None
        self.step = 0

    def start(self, kept: list[MetricsLine]) -> None:
        from torch.utils.tensorboard import SummaryWriter

        resumed = self.log_dir.is_dir() and any(self.log_dir.glob("events.out.tfevents.*"))
        steps, step = [], 0
        for line in kept:
            step = line_step(line, step)
            steps.append(step)
        if resumed:
            # Every event at or after the last kept step goes; those lines come again.
            purge = steps[-1] if steps else 0
            self.writer = SummaryWriter(str(self.log_dir), purge_step=purge)
            replay = [line for line, s in zip(kept, steps) if s >= purge]
        else:
            self.writer = SummaryWriter(str(self.log_dir))
            replay = kept
        self.step = steps[-1] if steps else 0
        for line in replay:
            self.emit(line)

    def emit(self, line: MetricsLine) -> None:
        self.step = line_step(line, self.step)
        if line.get("kind") == HEADER_KIND:
            cards = json.dumps(line, indent=2, sort_keys=True)
            self.writer.add_text("run/header", f"```json\n{cards}\n```", self.step)
            self.writer.add_text("run/command", shlex.join(sys.orig_argv), self.step)
        for tag, value in line_scalars(line).items():
            self.writer.add_scalar(tag, value, self.step)
        self.writer.flush()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


class WandbSink:
    """One W&B run per stage; each metrics line is the history row whose ``_step`` is
    its line number in the file, with ``env_steps`` as the x axis of every chart."""

    def __init__(self, stage_dir: Path):
        self.stage_dir = Path(stage_dir)
        self.state_path = self.stage_dir / WANDB_STATE
        self.run = None
        self.run_id = ""
        self.line = -1  # the file's line number of the last line seen
        self.step = 0  # its env step
        self.held = 0  # lines 0 .. held-1 are in W&B's own log already

    def _load_id(self) -> str:
        if not self.state_path.exists():
            # W&B's own ids: 8 characters of lowercase letters and digits
            alphabet = string.ascii_lowercase + string.digits
            run_id = "".join(secrets.choice(alphabet) for _ in range(8))
            atomic_write_text(self.state_path, json.dumps({"id": run_id}))
            return run_id
        try:  # a small JSON file (within the limits of store/reading.py)
            return str(load_json(self.state_path, "W&B state file", limit=MIB)["id"])
        except (ValueError, KeyError, TypeError) as err:  # InputFileError is a ValueError
            raise SinkError(f"{self.state_path} is unreadable ({err}); delete it to start a "
                            "new W&B run for this stage (the metrics are untouched)") from None

    def start(self, kept: list[MetricsLine]) -> None:
        import wandb

        from taco_bench.logs.wandb_log import logged_steps

        self.run_id = self._load_id()
        # What W&B wrote down before a stop, row by row (not what it was handed: a
        # killed W&B process loses what it had not written yet); those rows are the
        # lines the resumed run writes again, the same numbers, so they are skipped.
        self.held = logged_steps(self.stage_dir / WANDB_DIR, self.run_id)
        header = header_of(kept) or {}
        name = run_name(self.stage_dir, header)
        self.run = wandb.init(
            project=os.environ.get("WANDB_PROJECT", WANDB_PROJECT),
            id=self.run_id, resume="allow", reinit="create_new",
            name=name, group="/".join(name.split("/")[:2]), job_type=header.get("role"),
            dir=str(self.stage_dir), config=header,
            mode=os.environ.get("WANDB_MODE", "offline"),  # synced later: wandb sync
            settings=wandb.Settings(console="off", x_disable_stats=True, silent=True),
        )
        self.run.define_metric(STEP_KEY)
        self.run.define_metric("*", step_metric=STEP_KEY)
        for line in kept:
            self.emit(line)

    def emit(self, line: MetricsLine) -> None:
        self.line += 1
        self.step = line_step(line, self.step)
        scalars = line_scalars(line)
        if scalars and self.line >= self.held:
            self.run.log({STEP_KEY: self.step, **scalars}, step=self.line)

    def close(self) -> None:
        if self.run is not None:
            self.run.finish()


# The sinks by their --log name.
SINKS: dict[str, SinkKind] = {
    "tensorboard": SinkKind(TensorBoardSink, "torch.utils.tensorboard", "tensorboard"),
    "wandb": SinkKind(WandbSink, "wandb", "wandb"),
}

"""Everything a run can be refused for, checked before its first byte is written.

A failed start leaves nothing behind: the stage and method values (the card's and
``--set``'s), the seeds, the output folder and ``--source`` are all checked here,
before any run folder or run.json exists, so the corrected command works in the
same ``--out``.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from pathlib import Path

from taco_bench.cards.files import unknown_name_message
from taco_bench.cards.methods import MethodCard
from taco_bench.cards.overrides import Overrides, apply_to_budget, method_card_for
from taco_bench.cards.protocols import BUDGETS, ProtocolCard
from taco_bench.cards.schema import CardError
from taco_bench.cards.tasksets import load_task_set
from taco_bench.methods.registry import available_methods
from taco_bench.runner.request import RunDirError, RunRequest, run_dir_for
from taco_bench.runner.sources import check_source

MAX_SEED = 2**32 - 1  # Meta-World seeds numpy's legacy global RNG with the run seed


class SeedError(ValueError):
    """A seed outside what every component of a run can be seeded with."""


def check_seed(seed: int) -> None:
    if not 0 <= seed <= MAX_SEED:
        raise SeedError(f"seed {seed} is out of range: seeds are integers from 0 to {MAX_SEED} "
                        "(Meta-World's goals are drawn from numpy's 32-bit seeded RNG)")


def check_method_overrides(protocol: ProtocolCard) -> None:
    """Every key of every stage's ``method_overrides`` is a hyper-parameter of some
    method there is (a misspelled one would be skipped by every method), and every
    method that has it can take its value."""
    entries = available_methods()
    configs = {name: entry.load().Config for name, entry in entries.items()}
    fields = {name: {f.name for f in dataclasses.fields(cfg)} for name, cfg in configs.items()}
    known = sorted(set().union(*fields.values()))
    for budget_name in BUDGETS:
        budget = protocol.budget(budget_name)
        for which, stage in (("train", budget.train), ("source", budget.source)):
            if stage is None:
                continue
            origin = protocol.stage_origin(budget_name, which)
            for key in stage.method_overrides:
                if key not in known:
                    raise CardError(origin, f"method_overrides.{key}", unknown_name_message(
                        "method hyper-parameter", key, known))
            for name, entry in entries.items():
                if set(stage.method_overrides) & fields[name]:
                    method_card_for(entry.card(), stage, Overrides(), origin)


def _check_out(run_dir: Path) -> None:
    """The run folder can be made: no file stands where a folder must, and the nearest
    folder that exists is writable."""
    for folder in (run_dir, *run_dir.parents):
        if folder.exists():
            if not folder.is_dir():
                raise RunDirError(f"--out: {folder} is a file, where the run folder {run_dir} "
                                  "needs a folder; choose another --out")
            if not os.access(folder, os.W_OK | os.X_OK):
                raise RunDirError(f"--out: {folder} is not writable, so {run_dir} cannot be "
                                  "made; choose another --out or fix its permissions")
            return


def check_requests(requests: Sequence[RunRequest], card: MethodCard,
                   overrides: Overrides) -> None:
    """Refuse, before anything is written, what would fail later."""
    first = requests[0]
    protocol = first.protocol
    check_method_overrides(protocol)
    budget = apply_to_budget(protocol.budget(first.budget), overrides)
    for which, stage in (("train", budget.train), ("source", budget.source)):
        if stage is not None:
            method_card_for(card, stage, overrides, protocol.stage_origin(first.budget, which))
    for request in requests:
        check_seed(request.seed)
        _check_out(run_dir_for(request).resolve())
    if first.source is not None and budget.source is not None:
        source_card = method_card_for(card, budget.source, overrides,
                                      protocol.stage_origin(first.budget, "source"))
        for pair in protocol.transfers:
            check_source(Path(first.source), first.method.name, source_card,
                         load_task_set(pair.source), budget.source)

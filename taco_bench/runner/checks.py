"""Everything a run can be refused for, checked before its first byte is written.

A failed start leaves nothing behind: the stage and method values (the card's and
``--set``'s, and a batch against the tasks it serves), the seeds, the output folder
and ``--source`` (its header and its best policy) are all checked here,
before any run folder or run.json exists, so the corrected command works in the
same ``--out``.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

from taco_bench.cards.files import unknown_name_message
from taco_bench.cards.overrides import SOURCE, Overrides
from taco_bench.cards.plan import BudgetPlan, StagePlan, plan_budget
from taco_bench.cards.protocols import BUDGETS, ProtocolCard
from taco_bench.cards.schema import CardError
from taco_bench.cards.seeding import check_seed
from taco_bench.cards.tasksets import TaskSetCard, load_task_set, metaworld_task_names
from taco_bench.methods.registry import available_methods
from taco_bench.runner.request import RunRequest, run_dir_for
from taco_bench.runner.sources import check_source
from taco_bench.store.checkpoint import CheckpointError, load_checkpoint
from taco_bench.store.run_files import BEST, RunDirError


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
        for name, entry in entries.items():  # each method's stage cards validate
            if any(set(stage.method_overrides) & fields[name]
                   for stage in (budget.train, budget.source) if stage is not None):
                plan_budget(protocol, budget_name, entry.card())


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


def _check_batch(plan: StagePlan, overrides: Overrides,
                 task_sets: Sequence[TaskSetCard]) -> None:
    """A learning method's batch holds a sample of every task the stage trains on
    (the batch layout, loop/batch_layout.py, gives each task a chunk of its own)."""
    card = plan.card
    batch_size = getattr(card.config, "batch_size", None)
    if not isinstance(batch_size, int) or not task_sets:
        return
    widest = max(task_sets, key=lambda task_set: len(task_set.tasks))
    if batch_size >= len(widest.tasks):
        return
    if "batch_size" in overrides.method:
        where = SOURCE
    elif "batch_size" in plan.stage.method_overrides:
        where = plan.origin
    else:
        where = card.source
    raise CardError(where, "batch_size",
                    f"{batch_size} is smaller than the {len(widest.tasks)} tasks of "
                    f"{widest.name} it serves (each batch holds every task's samples): set "
                    f"batch_size to at least {len(widest.tasks)}")


# Method hyper-parameters keyed by task name (TaCo's relative task probabilities P): a
# key that names no task the run trains on would be skipped without a word (a typo in
# --set task_weights would leave P uniform), so every key is checked against the tasks.
TASK_KEYED_FIELDS = ("task_weights",)


def _run_tasks(protocol: ProtocolCard) -> tuple[str, ...]:
    """Every task a run of ``protocol`` trains on: its task set, or its transfers'
    sources and targets."""
    if protocol.kind == "mtrl":
        return load_task_set(protocol.task_set).tasks
    tasks = [task for pair in protocol.transfers
             for name in (pair.source, pair.targets) for task in load_task_set(name).tasks]
    return tuple(dict.fromkeys(tasks))


def _check_task_keys(plan: BudgetPlan, protocol: ProtocolCard) -> None:
    """Every key of a task-keyed hyper-parameter names a task: one given with ``--set``
    a task this run trains on; one of a card (stated for every protocol the method
    runs) a Meta-World task."""
    config = plan.train.card.config
    for field in TASK_KEYED_FIELDS:
        weights = getattr(config, field, None)
        if not isinstance(weights, Mapping):
            continue
        if field in plan.overrides.method:
            where, valid = SOURCE, _run_tasks(protocol)
            scope = f"tasks of {protocol.name}"
        else:
            where, valid = plan.train.card.source, metaworld_task_names()
            scope = "Meta-World tasks"
        unknown = [task for task in weights if task not in valid]
        if unknown:
            raise CardError(where, field, f"names {', '.join(map(repr, unknown))}, which "
                            f"{'is' if len(unknown) == 1 else 'are'} not among the {scope} "
                            "(a weight of a task the run does not train is never applied): "
                            f"use the valid tasks, {', '.join(valid)}")


def _check_source_best(folder: Path, source_set: TaskSetCard) -> None:
    """``--source``'s best policy (what the transfer starts from) loads and was trained
    on the pair's source set: read here, before the transfer's run folder is made."""
    path = folder / BEST
    try:
        best = load_checkpoint(path)
    except CheckpointError as err:
        raise RunDirError(f"--source {folder}: {err}") from None
    point = best.get("eval") if isinstance(best, dict) else None
    if (not isinstance(point, dict) or "agent" not in best  # what the transfer reads
            or not isinstance(point.get("success"), dict)
            or not {"env_steps", "mean_success"} <= set(point)):
        raise RunDirError(f"--source {folder}: {path} is not a best-policy checkpoint (no "
                          "agent or evaluation in it); pass a finished MTRL run folder, or "
                          "leave --source out to train one")
    trained_on = set(point["success"])
    if trained_on != set(source_set.tasks):
        raise RunDirError(f"--source {folder}: its best policy was trained on "
                          f"{', '.join(sorted(trained_on))}, not on the source set "
                          f"{source_set.name} ({', '.join(source_set.tasks)})")


def check_requests(requests: Sequence[RunRequest], plan: BudgetPlan) -> None:
    """Refuse, before anything is written, what would fail later (``plan``: the
    requests' budget, resolved; resolving it has checked its stage and method values)."""
    first = requests[0]
    protocol = first.protocol
    learns = first.method.load().learns
    _check_task_keys(plan, protocol)
    for stage in (plan.train, plan.source):
        if stage is not None and learns:
            if stage.which == "source":  # trained only by methods that transfer from one
                sets = ([load_task_set(pair.source) for pair in protocol.transfers]
                        if first.method.load().needs_source else [])
            elif protocol.kind == "mtrl":
                sets = [load_task_set(protocol.task_set)]
            else:
                sets = []  # a transfer target trains on its one new task
            _check_batch(stage, plan.overrides, sets)
    for request in requests:
        check_seed(request.seed)
        _check_out(run_dir_for(request).resolve())
    if first.source is not None and plan.source is not None:
        for pair in protocol.transfers:
            source_set = load_task_set(pair.source)
            check_source(Path(first.source), first.method.name, plan.source, source_set)
            _check_source_best(Path(first.source), source_set)

"""A stage resolved once: what a protocol's budget trains, for one method and ``--set``.

Every part of the suite that asks "which stage values, which method card, which
seeds" (the protocol runner, the source runs, the transfer targets, the checks made
before a run starts, the evidence's re-evaluation, submit's card check, the sweep
planner) gets its answer from :func:`plan_budget`, so that the answer is the same
everywhere: the budget's stage with ``--set`` applied, and the method card with the
stage's own ``method_overrides`` and then ``--set``'s.

A :class:`StagePlan` says what a stage is; :meth:`StagePlan.for_seed` and
:meth:`StagePlan.on_env` make it the plan of one seed's stage on one env (a transfer
protocol's train stage runs once per target, each on its own env).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

from taco_bench.cards.methods import MethodCard
from taco_bench.cards.overrides import Overrides, apply_to_budget, method_card_for
from taco_bench.cards.protocols import ProtocolCard, Stage, load_protocol, snapshot_steps
from taco_bench.cards.schema import to_plain
from taco_bench.cards.seeding import RunSeeds, derive_seeds

# What a stage's env is made with beyond its id (the agent's task indices, its tasks),
# handed to gymnasium.make as is: open, as gymnasium's keyword arguments are.
EnvKwargs = Mapping[str, Any]

StageName = Literal["train", "source"]  # the budget's two stages (cards/protocols.Budget)
Role = Literal["mtrl", "source", "target"]  # what a stage is in its run (headers say it)


@dataclass(frozen=True)
class StagePlan:
    """One stage of a protocol's budget as it runs: its values and its method card,
    and, once given, the seed and env it runs on."""

    protocol: ProtocolCard
    budget: str
    which: StageName
    stage: Stage  # the budget's stage, --set applied
    card: MethodCard  # the method card the stage trains with
    seed: int | None = None
    seeds: RunSeeds | None = None  # the streams derived from ``seed`` for this stage
    role: Role | None = None
    env_id: str | None = None
    tasks: tuple[str, ...] = ()  # the env's tasks, in its slot order
    env_kwargs: EnvKwargs = field(default_factory=dict)  # e.g. task_indices
    threshold: float | None = None  # transfer targets: the success that counts as reached
    stop_when_reached: bool = False  # ...and training stops there (finetune transfer)

    @property
    def origin(self) -> str:
        """Where the stage's values come from (the protocol card's file and table)."""
        return self.protocol.stage_origin(self.budget, self.which)

    def for_seed(self, seed: int) -> StagePlan:
        return dataclasses.replace(self, seed=seed,
                                   seeds=derive_seeds(seed, self.stage.num_envs))

    def on_env(self, role: Role, env_id: str, tasks: tuple[str, ...],
               env_kwargs: EnvKwargs | None = None) -> StagePlan:
        """The stage on one env. A transfer target also gets the protocol's success
        threshold, and stops at it in finetune mode (its cost needs no more)."""
        target = role == "target"
        return dataclasses.replace(
            self, role=role, env_id=env_id, tasks=tuple(tasks), env_kwargs=dict(env_kwargs or {}),
            threshold=self.protocol.success_threshold if target else None,
            stop_when_reached=target and self.protocol.transfer_mode == "finetune")

    @property
    def snapshot_steps(self) -> list[int]:
        """The evaluation points whose policies the stage keeps besides its final one (the
        record hashes them and --verify evaluates them again against the curve)."""
        stage = self.stage
        return snapshot_steps(stage.total_env_steps, stage.eval_interval, stage.total_env_steps)

    def same_computation(self, other: StagePlan) -> bool:
        """Whether two plans train the same thing (stage values and method card)."""
        return to_plain(self.stage) == to_plain(other.stage) and self.card.hash == other.card.hash


@dataclass(frozen=True)
class BudgetPlan:
    """A protocol's budget for one method card and one ``--set``: each stage resolved."""

    protocol: ProtocolCard
    budget: str
    method_card: MethodCard  # the method's own card, before any stage's changes
    overrides: Overrides
    train: StagePlan
    source: StagePlan | None  # transfer protocols' MTRL pre-training
    max_targets: int | None  # transfer: the first N targets of each pair (smoke budgets)


def plan_budget(protocol: ProtocolCard, budget: str, method_card: MethodCard,
                overrides: Overrides | None = None) -> BudgetPlan:
    """The one place a budget, a method card and ``--set`` become stage plans."""
    overrides = Overrides() if overrides is None else overrides
    stages = apply_to_budget(protocol.budget(budget), overrides)

    def plan(which: StageName, stage: Stage) -> StagePlan:
        card = method_card_for(method_card, stage, overrides,
                               protocol.stage_origin(budget, which))
        return StagePlan(protocol, budget, which, stage, card)
    return BudgetPlan(protocol, budget, method_card, overrides, plan("train", stages.train),
                      None if stages.source is None else plan("source", stages.source),
                      stages.max_targets)


def bench_plan(stage: Stage, card: MethodCard, seed: int, env_id: str, tasks: tuple[str, ...],
               threshold: float | None = None, stop_when_reached: bool = False) -> StagePlan:
    """The plan of a stage no protocol budget defines (a bench's reduced run, a test's):
    ``stage`` and ``card`` as given, for ``seed`` on one env, in mtrl-mt10's place (its
    card is the template such runs take their values from); ``threshold``: the success
    it notes the first reaching of, and ``stop_when_reached`` there."""
    plan = StagePlan(protocol=load_protocol("mtrl-mt10"), budget="full", which="train",
                     stage=stage, card=card).for_seed(seed).on_env("mtrl", env_id, tasks)
    return dataclasses.replace(plan, threshold=threshold, stop_when_reached=stop_when_reached)

"""Protocol cards (``protocols/*.toml``): what is trained, for how long, and how scored.

Every step count in a card is in environment steps (transitions), never in vector
steps, so that a card reads the same whatever ``num_envs`` is.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any, Literal, get_args

from taco_bench.cards.files import UnknownNameError, card_dir, card_names, cards_root, read_toml
from taco_bench.cards.schema import CardError, build, content_hash, param
from taco_bench.cards.tasksets import TaskSetCard, load_task_set

FULL_BUDGET, SMOKE_BUDGET = "full", "smoke"  # the paper's budget; every stage at a tiny size
BUDGETS = (FULL_BUDGET, SMOKE_BUDGET)
EPISODE_LENGTH = 150  # the paper's episode length; a stage may set its own
ProtocolKind = Literal["mtrl", "transfer"]
TransferMode = Literal["finetune", "fixed-phi"]
PROTOCOL_KINDS: tuple[str, ...] = get_args(ProtocolKind)
TRANSFER_MODES: tuple[str, ...] = get_args(TransferMode)
METAWORLD_MAX_PATH_LENGTH = 500  # Meta-World raises if an episode runs past this
# Meta-World's fixed goals per task (taco_bench.envs.goals.NUM_GOALS, not imported here:
# the envs package pulls in Meta-World): an evaluation runs each episode on its own goal.
METAWORLD_NUM_GOALS = 50
# Env steps between "train" metrics lines, at least: the interval every run had before
# it was a card value (SB3 logs every few episodes, CleanRL every episode)
LOG_INTERVAL = 15_000


SNAPSHOTS = 5  # evaluation points per stage whose policy is kept: k/5 of it, k = 1..5


def snapshot_steps(total_env_steps: int, eval_interval: int, end: int) -> list[int]:
    """The evaluation points of a stage whose policies it keeps besides the final one:
    k/SNAPSHOTS of its ``total_env_steps`` for k = 1..SNAPSHOTS-1, each rounded down to
    the evaluation schedule (multiples of ``eval_interval``), after 0 and before ``end``
    (where the stage's curve ends: the final policy, policy.pt, is that point's). A fact
    of the stage, so the loop that keeps them and the records that hash them both read
    it here."""
    points = {total_env_steps * k // SNAPSHOTS // eval_interval * eval_interval
              for k in range(1, SNAPSHOTS)}
    return sorted(step for step in points if 0 < step < end)


def kept_points(total_env_steps: int, eval_interval: int, end: int,
                reached: int | None = None) -> list[int]:
    """The evaluation points whose policies a stage keeps besides its final one: its
    :func:`snapshot_steps`, and ``reached``, the first evaluation at or above the
    success threshold, where the stage trained on past it (fixed-Phi's targets: their n,
    and the costs from it, are read from that point; a finetune target stops there, so
    it is its end, the final policy). Only in a stage that keeps snapshots at all (a full
    budget's: a smoke stage keeps none)."""
    points = snapshot_steps(total_env_steps, eval_interval, end)
    if points and reached is not None and 0 <= reached < end and reached not in points:
        points = sorted([*points, reached])
    return points


@dataclass(frozen=True, kw_only=True)
class Stage:
    """One training stage: an MTRL run, or the training on one transfer target."""

    total_env_steps: int = param(
        help="env steps of the stage: the MTRL budget, or the transfer step cap n_max"
    )
    num_envs: int = param(10, help="parallel environments (vector sub-envs)")
    episode_length: int = param(EPISODE_LENGTH, help="steps per episode (time-limit truncation)")
    exploration_env_steps: int = param(
        help="env steps collected before policy training starts (random or pi_explore)"
    )
    eval_interval: int = param(help="env steps between evaluations")
    eval_episodes_per_task: int = param(help="evaluation episodes per task, each on its own goal")
    checkpoint_interval: int = param(
        help="env steps between checkpoints; a multiple of num_envs * episode_length, "
        "so that checkpoints fall on episode boundaries and resume exactly"
    )
    # a method's hyper-parameters a stage sets: open, checked against each method's config
    method_overrides: Mapping[str, Any] = param(
        factory=lambda: MappingProxyType({}),
        help="method-card values this stage replaces (smoke budgets shrink networks)",
    )
    # Added after records were made under the cards: hashed only where a card sets a
    # value other than the interval every run had before, so older records stay valid.
    log_interval: int = param(
        LOG_INTERVAL, unhashed_default=True,
        help='env steps between "train" metrics lines (losses, training returns and '
        "success, TensorBoard/W&B train/ scalars), at least: each is written at the first "
        "episode boundary this many env steps after the last, and one at the stage's end; "
        'it changes what is logged, never the results',
    )

    def validate(self, source: str) -> None:
        for name in ("total_env_steps", "num_envs", "episode_length", "eval_interval",
                     "eval_episodes_per_task", "checkpoint_interval", "log_interval"):
            if getattr(self, name) <= 0:
                raise CardError(source, name, "must be positive")
        if self.exploration_env_steps < 0:
            raise CardError(source, "exploration_env_steps", "must be >= 0")
        if self.exploration_env_steps > self.total_env_steps:
            raise CardError(
                source, "exploration_env_steps",
                f"{self.exploration_env_steps} is more than the stage's total_env_steps="
                f"{self.total_env_steps} (the policy would never train): set it to at most "
                f"{self.total_env_steps}",
            )
        if self.eval_episodes_per_task > METAWORLD_NUM_GOALS:
            raise CardError(
                source, "eval_episodes_per_task",
                f"{self.eval_episodes_per_task} is more than the {METAWORLD_NUM_GOALS} goals "
                f"Meta-World has per task (each evaluation episode runs on its own goal): "
                f"set it to at most {METAWORLD_NUM_GOALS}",
            )
        if self.episode_length > METAWORLD_MAX_PATH_LENGTH:
            raise CardError(
                source, "episode_length",
                f"Meta-World episodes end at {METAWORLD_MAX_PATH_LENGTH} steps",
            )
        for name in ("total_env_steps", "exploration_env_steps", "eval_interval"):
            if getattr(self, name) % self.num_envs:
                raise CardError(source, name, f"must be a multiple of num_envs={self.num_envs}")
        boundary = self.num_envs * self.episode_length
        if self.checkpoint_interval % boundary:
            raise CardError(
                source, "checkpoint_interval",
                f"must be a multiple of num_envs * episode_length = {boundary}",
            )

    @property
    def vector_steps(self) -> int:
        return self.total_env_steps // self.num_envs


@dataclass(frozen=True, kw_only=True)
class Budget:
    train: Stage = param(help="MTRL protocols: the run; transfer protocols: each target")
    source: Stage | None = param(
        None, help="transfer protocols: MTRL pre-training of the source policy"
    )
    max_targets: int | None = param(
        None, help="transfer: train only the first N targets of each pair (smoke budgets)"
    )


@dataclass(frozen=True, kw_only=True)
class TransferPair:
    source: str = param(help="task-set card the source policy is trained on")
    targets: str = param(help="task-set card of the new tasks, each transferred to alone")


def reaches(mean_success: float, threshold: float) -> bool:
    """An evaluation reaches a success threshold when its mean success is at or above it
    (the paper's "success >= 0.9"): the one rule behind every "reached" of the package."""
    return mean_success >= threshold


@dataclass(frozen=True, kw_only=True)
class ProtocolCard:
    name: str = param(help="card name (the file's stem)")
    version: int = param(help="bumped whenever a change would alter results")
    kind: ProtocolKind = param(help="multi-task training or transfer")
    description: str = param(help="what the protocol measures")
    reported_in: str = param(help="the paper table or figure whose numbers this reproduces")
    seeds: int = param(help="seeds a full result needs (the paper's count)")
    full: Budget = param(help="the paper's budget")
    smoke: Budget = param(help="a tiny budget that runs every stage, for CI")
    aliases: tuple[str, ...] = param((), help="other names accepted on the command line")
    task_set: str | None = param(None, help="MTRL protocols: the task-set card trained on")
    transfers: tuple[TransferPair, ...] = param((), help="transfer protocols: source/targets")
    transfer_mode: TransferMode = param(
        "finetune", help="finetune: Phi and w_new train; fixed-phi: only w_new (and critic)"
    )
    success_threshold: float = param(
        0.9, help="transfer: evaluation success that counts as solved"
    )
    aggregate: Literal["mean_std", "iqm"] = param(
        "mean_std", help="headline statistic over seeds (the paper's mean +- std, or IQM)"
    )
    scratch_method: str = param(
        "sac", help="transfer: the from-scratch baseline of the (relative) transfer cost"
    )
    notes: str = param("", help="choices the paper leaves open and what we took")

    def validate(self, source: str) -> None:
        if self.version < 1:
            raise CardError(source, "version", f"must be at least 1, got {self.version} "
                            "(a card starts at version 1)")
        if self.kind == "mtrl":
            if self.task_set is None:
                raise CardError(source, "task_set", "an MTRL protocol names its task set")
            if self.transfers:
                raise CardError(source, "transfers", "only transfer protocols have transfers")
        else:
            if not self.transfers:
                raise CardError(source, "transfers", "a transfer protocol needs [[transfers]]")
            if self.task_set is not None:
                raise CardError(source, "task_set", "transfer protocols use [[transfers]]")
        for budget_name in BUDGETS:
            budget: Budget = getattr(self, budget_name)
            if self.kind == "transfer" and budget.source is None:
                raise CardError(source, f"{budget_name}.source", "transfer needs a source stage")
            if self.kind == "mtrl" and budget.source is not None:
                raise CardError(source, f"{budget_name}.source", "only transfer has a source")
        if not 0.0 < self.success_threshold <= 1.0:
            raise CardError(source, "success_threshold", "must be in (0, 1]")
        if self.seeds <= 0:
            raise CardError(source, "seeds", "must be positive")

    @property
    def hash(self) -> str:
        return content_hash(self)

    def default_seeds(self, budget: str) -> tuple[int, ...]:
        """The seeds a run of this protocol takes when none are named: the card's count at
        the full budget (what a result needs), seed 0 at the smoke budget (a check that
        every stage runs, not a result). `evaluate` and `sweep` both ask this."""
        return tuple(range(self.seeds)) if budget == FULL_BUDGET else (0,)

    def reached(self, mean_success: float) -> bool:
        """Whether an evaluation's mean success counts as solved: at or above the card's
        threshold. The one rule the loop (first evaluation reached), transfer (a policy
        that does not learn) and the protocols' metrics (steps to threshold) apply."""
        return reaches(mean_success, self.success_threshold)

    def stage_origin(self, budget: str, which: str) -> str:
        """Where a stage's method_overrides come from, for errors: file and table."""
        return f"{card_dir('protocols') / (self.name + '.toml')} [{budget}.{which}]"

    def budget(self, name: str) -> Budget:
        if name not in BUDGETS:
            raise UnknownNameError("budget", name, list(BUDGETS))
        return getattr(self, name)

    def task_sets(self) -> list[TaskSetCard]:
        """Every task-set card the protocol uses, loaded (and so validated)."""
        if self.kind == "mtrl":
            return [load_task_set(self.task_set)]
        cards = []
        for pair in self.transfers:
            cards += [load_task_set(pair.source), load_task_set(pair.targets)]
        return cards


def protocol_names(root: Path | None = None) -> list[str]:
    return card_names("protocols", root)


def protocol_aliases(root: Path | None = None) -> dict[str, str]:
    """alias -> protocol name, from the cards' ``aliases`` fields."""
    return dict(_aliases(root or cards_root()))


@functools.cache
def _aliases(root: Path | None) -> dict[str, str]:
    """alias -> protocol name. An alias claimed by two cards, or that is another card's
    name, is refused naming both files: which card a command ran must never depend on
    the order the files are read in."""
    table: dict[str, str] = {}
    folder = card_dir("protocols", root)
    names = protocol_names(root)
    for name in names:
        path = folder / f"{name}.toml"
        aliases = read_toml(path).get("aliases", ())
        if not isinstance(aliases, list):
            continue  # build() refuses the card, with its field, when it is loaded
        for alias in aliases:
            if not isinstance(alias, str):
                continue  # likewise
            if alias in names and alias != name:
                raise CardError(path, "aliases", f"'{alias}' is the name of the card "
                                f"{folder / (alias + '.toml')}: remove the alias")
            if alias in table and table[alias] != name:
                raise CardError(path, "aliases", f"'{alias}' is claimed also by "
                                f"{folder / (table[alias] + '.toml')}: an alias names one "
                                "protocol; remove it from one of the two cards")
            table[alias] = name
    return table


# The values a protocol card decides and so must state, by kind, whatever the code's default
# (the hash is of the resolved card, so stating a default changes no hash): a transfer card
# its threshold, baseline, mode and headline statistic; an MTRL card its headline statistic
# (the other three are transfer's and unused in MTRL).
STATED_BY_KIND: Mapping[str, tuple[str, ...]] = MappingProxyType({
    "transfer": ("success_threshold", "scratch_method", "transfer_mode", "aggregate"),
    "mtrl": ("aggregate",),
})


def load_protocol(name: str, root: Path | None = None) -> ProtocolCard:
    root = root or cards_root()
    names = protocol_names(root)
    aliases = _aliases(root)  # read on every load: a duplicate alias fails every command
    resolved = name if name in names else aliases.get(name)
    if resolved is None:
        raise UnknownNameError("protocol", name, names + sorted(aliases))
    path = card_dir("protocols", root) / f"{resolved}.toml"
    data = read_toml(path)
    card = build(ProtocolCard, data, path)
    if card.name != resolved:
        raise CardError(path, "name", f"must equal the file's stem '{resolved}'")
    for field in STATED_BY_KIND[card.kind]:
        if field not in data:
            raise CardError(path, field, f"missing: a {card.kind} protocol card states every "
                            "value it decides (the code's default is not a source), as a "
                            "method card does")
    for i, pair in enumerate(card.transfers):
        for field in ("source", "targets"):
            try:
                load_task_set(getattr(pair, field), root)
            except UnknownNameError as err:
                raise CardError(path, f"transfers[{i}].{field}", str(err)) from err
    if card.task_set is not None:
        try:
            load_task_set(card.task_set, root)
        except UnknownNameError as err:
            raise CardError(path, "task_set", str(err)) from err
    _check_method_names(card, path, root)
    return card


def _check_method_names(card: ProtocolCard, path: Path, root: Path | None) -> None:
    """Every method a protocol card names (its ``scratch_method``) is a reference method
    (a card in baselines/), or a plugin's ``package:method``, which the registry resolves
    when a run asks for it: a misspelled one would fail only once a transfer had trained
    its source runs. Read from the cards, not the registry, which sits above this layer."""
    if ":" in card.scratch_method:
        return
    methods = card_names("baselines", root)
    if card.scratch_method not in methods:
        raise CardError(path, "scratch_method",
                        str(UnknownNameError("method", card.scratch_method, methods)))

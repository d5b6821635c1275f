"""Task-set cards (``envs/*.toml``): which Meta-World tasks form a benchmark set."""

from __future__ import annotations

import functools
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from taco_bench.cards.files import UnknownNameError, card_dir, card_names, cards_root, read_toml
from taco_bench.cards.schema import CardError, build, content_hash, param

METAWORLD_SUFFIX = "-v3"


# Meta-World 3.1.1's v3 tasks (``metaworld.env_dict.ALL_V3_ENVIRONMENTS``, without the
# suffix), sorted. Written out because reading them from Meta-World imports all 50 of its
# env classes and MuJoCo (half a second), and every card load checks its task names,
# ``import taco_bench`` and ``--help`` included. The version is pinned (pyproject), and
# tests/test_envs.py checks this list against the installed Meta-World's.
METAWORLD_V3_TASKS: tuple[str, ...] = (
    "assembly", "basketball", "bin-picking", "box-close", "button-press",
    "button-press-topdown", "button-press-topdown-wall", "button-press-wall",
    "coffee-button", "coffee-pull", "coffee-push", "dial-turn", "disassemble",
    "door-close", "door-lock", "door-open", "door-unlock", "drawer-close", "drawer-open",
    "faucet-close", "faucet-open", "hammer", "hand-insert", "handle-press",
    "handle-press-side", "handle-pull", "handle-pull-side", "lever-pull",
    "peg-insert-side", "peg-unplug-side", "pick-out-of-hole", "pick-place",
    "pick-place-wall", "plate-slide", "plate-slide-back", "plate-slide-back-side",
    "plate-slide-side", "push", "push-back", "push-wall", "reach", "reach-wall",
    "shelf-place", "soccer", "stick-pull", "stick-push", "sweep", "sweep-into",
    "window-close", "window-open",
)


def metaworld_task_names() -> tuple[str, ...]:
    """Every Meta-World v3 task, named without its ``-v3`` suffix, sorted."""
    return METAWORLD_V3_TASKS


def check_task_names(tasks: tuple[str, ...], source: str, field: str) -> None:
    known = metaworld_task_names()
    for i, task in enumerate(tasks):
        if task not in known:
            raise CardError(
                source,
                f"{field}[{i}]",
                str(UnknownNameError("Meta-World task", task, list(known))),
            )
    if len(set(tasks)) != len(tasks):
        raise CardError(source, field, "a task is listed twice")


@dataclass(frozen=True, kw_only=True)
class TaskSetCard:
    name: str = param(help="card name (the file's stem)")
    env_id: str = param(help="gymnasium name: registered as TaCoBench/<env_id>-v0")
    description: str = param(help="what the set is and where it comes from")
    tasks: tuple[str, ...] = param(help="Meta-World v3 task names, without '-v3'")
    source: str = param(help="the paper table or figure the set comes from, or 'ours'")

    def validate(self, source: str) -> None:
        if not self.tasks:
            raise CardError(source, "tasks", "a task set needs at least one task")
        check_task_names(self.tasks, source, "tasks")
        if not re.fullmatch(r"[A-Za-z][A-Za-z0-9]*", self.env_id):
            raise CardError(source, "env_id", "use letters and digits only (e.g. 'MT10')")

    @property
    def hash(self) -> str:
        return content_hash(self)

    def index(self, task: str) -> int:
        return self.tasks.index(task)


def load_task_set(name: str, root: Path | None = None) -> TaskSetCard:
    names = card_names("envs", root)
    if name not in names:
        raise UnknownNameError("task set", name, names)
    path = card_dir("envs", root) / f"{name}.toml"
    card = build(TaskSetCard, read_toml(path), path)
    if card.name != name:
        raise CardError(path, "name", f"must equal the file's stem '{name}'")
    return card


def all_task_sets(root: Path | None = None) -> list[TaskSetCard]:
    return [load_task_set(name, root) for name in card_names("envs", root)]


TASK_CARD = "tasks/metaworld-v3"  # under envs/: not a task set, so not in card_names


@dataclass(frozen=True, kw_only=True)
class TaskDescriptionsCard:
    name: str = param(help="card name (the file's stem)")
    source: str = param(help="where the descriptions come from")
    notes: str = param("", help="what was changed or chosen, and why")
    descriptions: Mapping[str, str] = param(
        help="every Meta-World v3 task (without '-v3') -> its short description")

    def validate(self, source: str) -> None:
        known = set(metaworld_task_names())
        for task, text in self.descriptions.items():
            if task not in known:
                raise CardError(source, f"descriptions.{task}", str(UnknownNameError(
                    "Meta-World task", task, sorted(known))))
            if not text.strip():
                raise CardError(source, f"descriptions.{task}", "is empty")
        missing = sorted(known - set(self.descriptions))
        if missing:
            raise CardError(source, "descriptions", f"lacks {', '.join(missing)}")

    @property
    def hash(self) -> str:
        return content_hash(self)


@functools.cache
def _task_descriptions_card(root: Path | None) -> TaskDescriptionsCard:
    path = card_dir("envs", root) / f"{TASK_CARD}.toml"
    card = build(TaskDescriptionsCard, read_toml(path), path)
    if card.name != Path(TASK_CARD).name:
        raise CardError(path, "name", f"must equal the file's stem '{Path(TASK_CARD).name}'")
    return card


def task_descriptions_card(root: Path | None = None) -> TaskDescriptionsCard:
    """Meta-World's description of every task (``envs/tasks/metaworld-v3.toml``)."""
    return _task_descriptions_card(root or cards_root())

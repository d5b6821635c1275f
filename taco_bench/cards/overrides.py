"""``--set KEY=VALUE``: changing any card value from the command line.

Values are TOML (``--set batch_size=256``, ``--set hidden_sizes=[64,64]``); a value
that is not valid TOML is taken as a string. A bare key names a method
hyper-parameter or a stage field (applied to every stage of the budget); prefix
``method.``, ``train.`` or ``source.`` to be explicit. Overridden cards are
validated like the files, and a run that used any override is marked so.
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from taco_bench.cards.files import unknown_name_message
from taco_bench.cards.methods import MethodCard
from taco_bench.cards.protocols import Budget, Stage
from taco_bench.cards.schema import CardError, replace

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

SOURCE = "--set"
STAGE_PREFIXES = ("train", "source")


@dataclass(frozen=True)
class Overrides:
    # a user's --set values, as given: open until the method's config builds them
    method: dict[str, Any] = field(default_factory=dict)
    stages: dict[str, dict[str, Any]] = field(default_factory=dict)  # "train"/"source"/"*"

    def __bool__(self) -> bool:
        return bool(self.method or self.stages)

    def as_dict(self) -> dict[str, Any]:  # the --set values above
        flat = {f"method.{k}": v for k, v in self.method.items()}
        for stage, values in self.stages.items():
            for key, value in values.items():
                flat[key if stage == "*" else f"{stage}.{key}"] = value
        return flat


def parse_value(text: str) -> Any:
    try:
        return tomllib.loads(f"value = {text}")["value"]
    except tomllib.TOMLDecodeError:
        return text


def parse_overrides(items: Sequence[str], method_fields: Sequence[str]) -> Overrides:
    stage_fields = [f.name for f in dataclasses.fields(Stage)]
    result = Overrides()
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise CardError(SOURCE, item, "expected KEY=VALUE, e.g. --set batch_size=256")
        value = parse_value(text.strip())
        scope, _, name = key.rpartition(".")
        if scope == "method" or (not scope and name in method_fields):
            if name not in method_fields:
                raise CardError(SOURCE, key, unknown_name_message(
                    "method hyper-parameter", name, list(method_fields)))
            result.method[name] = value
        elif scope in STAGE_PREFIXES or (not scope and name in stage_fields):
            if name not in stage_fields:
                raise CardError(SOURCE, key, unknown_name_message(
                    "stage field", name, stage_fields))
            result.stages.setdefault(scope or "*", {})[name] = value
        else:
            valid = [*method_fields, *stage_fields]
            raise CardError(SOURCE, key, unknown_name_message("card key", key, valid))
    return result


def apply_to_stage(stage: Stage, overrides: Overrides, which: str) -> Stage:
    changes = {**overrides.stages.get("*", {}), **overrides.stages.get(which, {})}
    return replace(stage, changes, SOURCE) if changes else stage


def apply_to_budget(budget: Budget, overrides: Overrides) -> Budget:
    train = apply_to_stage(budget.train, overrides, "train")
    source = None if budget.source is None else apply_to_stage(budget.source, overrides,
                                                                  "source")
    if "source" in overrides.stages and budget.source is None:
        raise CardError(SOURCE, "source", "this protocol has no source stage")
    return dataclasses.replace(budget, train=train, source=source)


def method_card_for(card: MethodCard, stage: Stage, overrides: Overrides,
                    origin: str = "the stage's method_overrides") -> MethodCard:
    """The method card a stage runs with: the stage's own overrides (smoke budgets
    shrink networks; keys the method does not have are not its business), then the
    command line's (which must all exist). ``origin`` names where the stage's come
    from (the protocol card's file and table), so a bad value names it, not --set."""
    known = {f.name for f in dataclasses.fields(card.config)}
    from_stage = {k: v for k, v in stage.method_overrides.items() if k in known}
    if from_stage:
        card = card.with_config(from_stage, origin)
    return card.with_config(overrides.method, SOURCE) if overrides.method else card


def target_stage_items(items: Sequence[str], method_fields: Sequence[str]) -> tuple[str, ...]:
    """The ``--set`` items (as typed) that change the target (train) stage.

    A transfer run's SAC-scratch baseline must train under the same stage as the
    method it is compared with, but the method's hyper-parameters are not its own.
    """
    kept = []
    for item in items:
        parsed = parse_overrides([item], method_fields)
        if set(parsed.stages) & {"*", "train"}:
            kept.append(item)
    return tuple(kept)

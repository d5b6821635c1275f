"""The one place an agent is built: from its method card, a task spec, a device and a seed.

The protocol runner, the transfer stages, evaluation and the benches all build
their agents here, so that a method is always constructed the same way (and a
transfer agent always through the method's ``from_source``).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from taco_bench.cards.methods import MethodCard
from taco_bench.cards.tasksets import task_descriptions_card
from taco_bench.envs.task_set_env import ACTION_DIM, OBS_DIM
from taco_bench.methods.base import Method, TaskSpec, TransferSource
from taco_bench.methods.registry import load_method_class


def task_spec(tasks: Sequence[str]) -> TaskSpec:
    """What a method may know about ``tasks``: Meta-World's sizes, names, descriptions."""
    descriptions = task_descriptions_card().descriptions
    return TaskSpec(OBS_DIM, ACTION_DIM, tuple(tasks), tuple(descriptions[t] for t in tasks))


def build_agent(card: MethodCard, spec: TaskSpec, device: torch.device, seed: int,
                source: TransferSource | None = None) -> Method:
    """The agent of ``card``'s method for ``spec``; with ``source``, the transfer agent
    that the method's ``from_source`` makes of a trained source policy."""
    if not card.target:
        raise ValueError(f"method card '{card.name}' does not say which class implements it; "
                         "load it through taco_bench.methods.registry.get_method(...).card()")
    cls = load_method_class(card.name, card.target)
    if source is None:
        return cls(card.config, spec, device, seed)
    return cls.from_source(card.config, spec, source, device, seed)

"""The ``TaCoBench`` gymnasium namespace, registered from the task-set cards.

* ``TaCoBench/<task>-v0`` for every task any card uses (``gym.make``);
* ``TaCoBench/<env_id>-v0`` for every task set (``gym.make_vec``; also ``gym.make``
  for one task-switching env).

Entry points are strings so that ``AsyncVectorEnv`` workers can import them.
"""

from __future__ import annotations

import warnings

import gymnasium as gym

from taco_bench.cards.protocols import EPISODE_LENGTH  # protocols may ask for another
from taco_bench.cards.schema import CardError
from taco_bench.cards.tasksets import TaskSetCard, all_task_sets

NAMESPACE = "TaCoBench"
VERSION = 0
SINGLE_TASK_ENTRY_POINT = "taco_bench.envs.task_set_env:make_single_task_env"
TASK_SET_ENTRY_POINT = "taco_bench.envs.task_set_env:TaskSetEnv"


def single_task_id(task: str) -> str:
    return f"{NAMESPACE}/{task}-v{VERSION}"


def task_set_id(card: TaskSetCard) -> str:
    return f"{NAMESPACE}/{card.env_id}-v{VERSION}"


def _register(env_id: str, entry_point: str, kwargs: dict) -> None:
    if env_id in gym.registry:
        return
    gym.register(
        id=env_id,
        entry_point=entry_point,
        max_episode_steps=EPISODE_LENGTH,
        kwargs=kwargs,
        disable_env_checker=False,
    )


def register_envs() -> list[str]:
    """Register every id the cards define; returns the ids (idempotent)."""
    try:
        cards = all_task_sets()
    except (CardError, FileNotFoundError) as err:
        from taco_bench._startup import cli_module

        if cli_module() is None:  # a tool says it in its own one line, "error: ..."
            warnings.warn(f"TaCoBench environments not registered: {err}", stacklevel=2)
        return []
    ids = []
    for card in cards:
        ids.append(task_set_id(card))
        _register(ids[-1], TASK_SET_ENTRY_POINT, {"tasks": list(card.tasks)})
        for task in card.tasks:
            ids.append(single_task_id(task))
            _register(ids[-1], SINGLE_TASK_ENTRY_POINT, {"task": task})
    return sorted(set(ids))

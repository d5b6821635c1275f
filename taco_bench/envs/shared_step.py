"""Shared memory for the arrays of one vector step, between the parent and its workers.

The parent writes the actions where the workers read them, and each worker writes
its observations, rewards and ends into its rows of the parent's result buffers,
so a step pickles only the (small) info dicts. Pickling the arrays both ways and
concatenating them took about 0.1 ms of the parent's CPU per MT10 vector step on 2
cores (a sixth of its share), all of it while both workers waited.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np


@dataclass
class StepBuffers:
    """Shared memory for one vector step's arrays, in physical env order.

    Holds the raw shared arrays (what a worker receives at its start); ``views``
    gives numpy arrays over them in whichever process calls it.
    """

    actions: Any
    observations: Any
    rewards: Any
    terminations: Any
    truncations: Any
    action_shape: tuple[int, ...]
    action_dtype: str
    observation_shape: tuple[int, ...]
    observation_dtype: str

    @classmethod
    def allocate(cls, ctx, num_envs: int, observation_space: gym.spaces.Box,
                 action_space: gym.spaces.Box) -> StepBuffers:
        def raw(shape: tuple[int, ...], dtype) -> Any:
            return ctx.RawArray("b", num_envs * int(np.prod(shape)) * np.dtype(dtype).itemsize)

        return cls(
            actions=raw(action_space.shape, action_space.dtype),
            observations=raw(observation_space.shape, observation_space.dtype),
            rewards=raw((), np.float64), terminations=raw((), np.bool_),
            truncations=raw((), np.bool_),
            action_shape=tuple(action_space.shape), action_dtype=str(action_space.dtype),
            observation_shape=tuple(observation_space.shape),
            observation_dtype=str(observation_space.dtype),
        )

    def views(self) -> tuple[np.ndarray, ...]:
        """(actions, observations, rewards, terminations, truncations), one row per env."""
        def view(raw: Any, shape: tuple[int, ...], dtype) -> np.ndarray:
            return np.frombuffer(raw, dtype=dtype).reshape(-1, *shape)

        return (view(self.actions, self.action_shape, self.action_dtype),
                view(self.observations, self.observation_shape, self.observation_dtype),
                view(self.rewards, (), np.float64), view(self.terminations, (), np.bool_),
                view(self.truncations, (), np.bool_))

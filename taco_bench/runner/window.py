"""What a metrics "train" line sums: the updates and episodes since the last one.

The losses are summed as the agent returns them (0-dim tensors on its device, so
the sum waits for nothing) and read back once per line. The window is part of a
checkpoint: a resumed run's next line sums the same updates and episodes, in the
same float32 arithmetic, as it would have without the stop.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch


class TrainWindow:
    def __init__(self, tasks: Sequence[str], start_steps: int):
        self.tasks = tuple(tasks)
        self.losses: dict[str, Any] = {}
        self.updates = 0
        self.episodes = np.zeros(len(self.tasks))
        self.successes = np.zeros(len(self.tasks))
        self.start_steps = start_steps  # env steps when the window opened
        self.start = time.perf_counter()

    def add_update(self, stats: Mapping[str, Any]) -> None:
        for key, value in stats.items():
            self.losses[key] = self.losses.get(key, 0.0) + value
        self.updates += 1

    def add_episodes(self, slots: Sequence[int], success: np.ndarray) -> None:
        """Finished episodes: the env slot of each, and whether it succeeded."""
        np.add.at(self.episodes, list(slots), 1)
        np.add.at(self.successes, list(slots), success)

    def is_empty(self) -> bool:
        return not self.updates and not self.episodes.any()

    def fields(self, env_steps: int) -> dict[str, Any]:
        """The window's part of a train line at ``env_steps``."""
        seconds = max(time.perf_counter() - self.start, 1e-9)
        return {
            "env_steps_per_s": (env_steps - self.start_steps) / seconds,
            "updates_per_s": self.updates / seconds,
            "losses": {k: float(v) / max(self.updates, 1) for k, v in self.losses.items()},
            "train_success": {t: (float(s / n) if n else None)
                              for t, s, n in zip(self.tasks, self.successes, self.episodes)},
        }

    # -- checkpoints (the keys are those of checkpoints written before this class) --------
    def state_dict(self) -> dict[str, Any]:
        return {"losses": {k: v.detach().cpu() if torch.is_tensor(v) else v
                           for k, v in self.losses.items()},
                "updates": self.updates, "episodes": self.episodes.tolist(),
                "successes": self.successes.tolist(), "start_steps": self.start_steps}

    @classmethod
    def from_state(cls, tasks: Sequence[str], state: Mapping[str, Any],
                   device: torch.device) -> TrainWindow:
        window = cls(tasks, state["start_steps"])
        window.losses = {k: v.to(device) if torch.is_tensor(v) else v
                         for k, v in state["losses"].items()}
        window.updates = state["updates"]
        window.episodes = np.asarray(state["episodes"])
        window.successes = np.asarray(state["successes"])
        return window

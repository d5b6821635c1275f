"""What a metrics "train" line sums: the updates and episodes since the last one.

The losses are summed as the agent returns them (0-dim tensors on its device, so
the sum waits for nothing) and read back once per line. The episodes that ended in
the window are counted per task with their successes and returns (the training
episodes' return: SB3's ``rollout/ep_rew_mean``, CleanRL's ``charts/episodic_return``).
The window is part of a checkpoint: a resumed run's next line sums the same updates
and episodes, in the same float32 (losses) and float64 (returns) arithmetic, as it
would have without the stop.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence

import numpy as np
import torch

from taco_bench.store.checkpoint import State


class TrainWindow:
    def __init__(self, tasks: Sequence[str], start_steps: int):
        self.tasks = tuple(tasks)
        self.losses: dict[str, float | torch.Tensor] = {}  # summed: a loss stays on device
        self.updates = 0
        self.episodes = np.zeros(len(self.tasks))
        self.successes = np.zeros(len(self.tasks))
        self.returns = np.zeros(len(self.tasks))  # the summed returns of those episodes
        self.start_steps = start_steps  # env steps when the window opened
        self.start = time.perf_counter()

    def add_update(self, stats: Mapping[str, float | torch.Tensor]) -> None:
        for key, value in stats.items():
            self.losses[key] = self.losses.get(key, 0.0) + value
        self.updates += 1

    def add_episodes(self, slots: Sequence[int], success: np.ndarray,
                     returns: np.ndarray) -> None:
        """Finished episodes: the env slot of each, whether it succeeded, its return."""
        np.add.at(self.episodes, list(slots), 1)
        np.add.at(self.successes, list(slots), success)
        np.add.at(self.returns, list(slots), returns)

    def is_empty(self) -> bool:
        return not self.updates and not self.episodes.any()

    def fields(self, env_steps: int) -> dict[str, float | dict[str, float]]:
        """The window's part of a train line at ``env_steps``."""
        seconds = max(time.perf_counter() - self.start, 1e-9)
        return {
            "env_steps_per_s": (env_steps - self.start_steps) / seconds,
            "updates_per_s": self.updates / seconds,
            "losses": {k: float(v) / max(self.updates, 1) for k, v in self.losses.items()},
            "train_success": {t: _mean(s, n)
                              for t, s, n in zip(self.tasks, self.successes, self.episodes)},
            "train_return": {t: _mean(r, n)
                             for t, r, n in zip(self.tasks, self.returns, self.episodes)},
            # over the window's episodes, whatever their task (as SB3's ep_rew_mean)
            "train_mean_success": _mean(self.successes.sum(), self.episodes.sum()),
            "train_mean_return": _mean(self.returns.sum(), self.episodes.sum()),
        }

    # -- checkpoints (the keys are those of checkpoints written before this class) --------
    def state_dict(self) -> State:
        return {"losses": {k: v.detach().cpu() if torch.is_tensor(v) else v
                           for k, v in self.losses.items()},
                "updates": self.updates, "episodes": self.episodes.tolist(),
                "successes": self.successes.tolist(), "returns": self.returns.tolist(),
                "start_steps": self.start_steps}

    @classmethod
    def from_state(cls, tasks: Sequence[str], state: State,
                   device: torch.device) -> TrainWindow:
        window = cls(tasks, state["start_steps"])
        window.losses = {k: v.to(device) if torch.is_tensor(v) else v
                         for k, v in state["losses"].items()}
        window.updates = state["updates"]
        window.episodes = np.asarray(state["episodes"])
        window.successes = np.asarray(state["successes"])
        # A checkpoint written before returns were summed: its open window's returns
        # are unknown (NaN, so its line says null for them rather than a wrong mean)
        window.returns = np.asarray(state.get("returns", np.full(len(window.tasks), np.nan)),
                                    dtype=np.float64)
        return window


def _mean(total: float, count: float) -> float | None:
    """``total / count``, or None (null in the line) with no episode or an unknown total."""
    return float(total / count) if count and np.isfinite(total) else None

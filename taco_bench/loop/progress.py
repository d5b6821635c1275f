"""The progress bar of a stage: env steps, steps/s, updates/s, last success, ETA."""

from __future__ import annotations

import sys
import time

from tqdm import tqdm


class Progress:
    def __init__(self, total_env_steps: int, label: str):
        # disable=None: a bar on a terminal, none in CI logs (eval lines still print).
        self.bar = tqdm(total=total_env_steps, desc=label or "train", unit="step",
                        unit_scale=True, dynamic_ncols=True, mininterval=2.0, disable=None,
                        file=sys.stderr)
        self.start, self.start_updates = time.perf_counter(), None
        self.success: float | None = None

    def resume_at(self, env_steps: int) -> None:
        self.bar.update(env_steps)
        self.bar.reset(total=self.bar.total)
        self.bar.update(env_steps)
        self.start = time.perf_counter()

    def advance(self, env_steps: int, updates: int) -> None:
        if self.start_updates is None:
            self.start_updates = updates
        self.bar.update(env_steps)
        if self.bar.disable:
            return
        seconds = max(time.perf_counter() - self.start, 1e-9)
        postfix = {"upd/s": f"{(updates - self.start_updates) / seconds:.1f}"}
        if self.success is not None:
            postfix["success"] = f"{self.success:.2f}"
        self.bar.set_postfix(postfix, refresh=False)

    def update_success(self, success: float) -> None:
        self.success = success

    def close(self) -> None:
        self.bar.close()


class SeedProgress:
    """One seed's view of a stack's bar: the bar counts every seed's env steps, and
    shows the mean of the seeds' last evaluations."""

    def __init__(self, bar: Progress, seed: int, successes: dict[int, float]):
        self.bar, self.seed, self.successes = bar, seed, successes

    def resume_at(self, env_steps: int) -> None:
        self.bar.bar.update(env_steps)

    def advance(self, env_steps: int, updates: int) -> None:
        self.bar.advance(env_steps, updates)

    def update_success(self, success: float) -> None:
        self.successes[self.seed] = success
        self.bar.update_success(sum(self.successes.values()) / len(self.successes))

    def close(self) -> None:
        """The stack closes its bar."""

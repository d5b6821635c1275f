"""The MuJoCo envs of a process, shared by its TaskSetEnvs: one per task per episode in
flight, not one per task per sub-env.

A Meta-World env holds its model and data, 23 MiB (measured over MT50's 50 tasks), and
a TaskSetEnv that built its own for every task it met held ``tasks x 23 MiB``: 1.1 GiB
a sub-env on MT50, and a worker process of k sub-envs k times that. But a sub-env
needs a task's env only while its episode runs, and a Meta-World env reset into an
episode (``set_task`` then ``reset``) does not depend on what it ran before (the
placement of episodes on workers, envs/placement.py, rests on the same fact). So each
TaskSetEnv borrows the env of its task at every reset and hands it back at the next:
a worker holds, per task, as many envs as it has ever run episodes of that task at
once (one, mostly).

When the last TaskSetEnv of the process closes, the pool closes its envs but for the
``keep_idle`` it was handed most recently, which the next TaskSetEnv of the process
borrows instead of building them again: building a Meta-World env compiles its MuJoCo
model from XML, 0.13 s a task (measured on MT10), which was 45% of a smoke run that
followed another in one process (a test session, the smoke, a local sweep). A kept
env is what a borrowed one always is, an env whose next episode starts with
``set_task`` then ``reset``. Worker processes end with their vector env, so what they
keep goes with them.

Worker processes are single-threaded, and so is a sync vector env: the pool takes no
lock.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Hashable
from typing import Any

KEEP_IDLE = 20  # envs kept past the last user: MT10 twice over, about 470 MiB


class TaskEnvPool:
    def __init__(self, keep_idle: int = KEEP_IDLE) -> None:
        self.keep_idle = keep_idle
        self._free: dict[Hashable, list[Any]] = {}
        self._built: dict[Hashable, int] = {}
        self._given_back: dict[int, int] = {}  # id(free env) -> when it was given back
        self._clock = itertools.count()
        self._users = 0

    def join(self) -> None:
        """A TaskSetEnv of this process exists (the pool lives while one does)."""
        self._users += 1

    def leave(self) -> None:
        """A TaskSetEnv closed; the last one out closes every env but the ``keep_idle``
        handed back most recently."""
        self._users = max(0, self._users - 1)
        if self._users > 0:
            return
        free = sorted(((key, env) for key, envs in self._free.items() for env in envs),
                      key=lambda item: self._given_back[id(item[1])])
        for key, env in free[:max(0, len(free) - self.keep_idle)]:  # the least recent
            self._free[key].remove(env)
            del self._given_back[id(env)]
            env.close()
        # what is neither free nor kept was lent and never given back: forget it
        self._built = {key: len(envs) for key, envs in self._free.items() if envs}
        self._free = {key: envs for key, envs in self._free.items() if envs}

    def borrow(self, key: Hashable, build: Callable[[], Any]) -> Any:
        free = self._free.get(key)
        if free:
            env = free.pop()
            del self._given_back[id(env)]
            return env
        self._built[key] = self._built.get(key, 0) + 1
        return build()

    def give_back(self, key: Hashable, env: Any) -> None:
        self._free.setdefault(key, []).append(env)
        self._given_back[id(env)] = next(self._clock)

    def stock(self, key: Hashable, build: Callable[[], Any]) -> None:
        """At least one env of ``key`` built (free or lent): the prebuild of a stage."""
        if not self._built.get(key):
            self.give_back(key, self.borrow(key, build))

    def built(self) -> dict[Hashable, int]:
        """Envs built per key and not yet closed (lent ones included)."""
        return dict(self._built)


POOL = TaskEnvPool()  # this process's

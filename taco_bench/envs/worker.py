"""One worker process of the sharded vector env: it hosts a shard of the sub-envs.

The parent sends ``(command, payload)`` pairs over a pipe and the worker answers
each with ``("ok", result)`` or ``("error", traceback)``. Commands: ``step`` (the
actions are in shared memory, or in the payload when their dtype differs),
``reset``, ``get_attr``, ``set_attr``, ``call`` and ``close``, each meaning what it
means on a gymnasium ``SyncVectorEnv`` over the shard.
"""

from __future__ import annotations

import os
import signal
import traceback

import gymnasium as gym

from taco_bench.envs.shared_step import StepBuffers


def serve_shard(conn, env_id: str, env_kwargs: dict, count: int, autoreset_mode: str,
            core: int | None, buffers: StepBuffers, first: int) -> None:
    """Serve one shard, physical envs ``first`` to ``first + count - 1``: build the
    envs and answer the parent's commands; a step's arrays go through ``buffers``."""
    # Ctrl-C in a terminal (and a scheduler's SIGTERM) reaches every process of the
    # group: the parent decides how the run stops (loop/stopping.py) and closes its
    # workers; a worker that took the signal itself would die mid-step, with a
    # traceback of its own, and break the parent's pipe. (A worker whose parent is
    # gone ends at the closed pipe.)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)
    if core is not None:
        # Every step wakes all workers at once from the same parent; unpinned, the
        # scheduler tends to wake them on the parent's core and the step is over
        # before load balancing moves one: measured 1.1x on 2 cores, pinned 1.8x.
        os.sched_setaffinity(0, {core})
    try:
        import taco_bench  # noqa: F401  (registers the ids in this process)

        envs = gym.vector.SyncVectorEnv(
            [lambda: gym.make(env_id, **env_kwargs) for _ in range(count)],
            autoreset_mode=gym.vector.AutoresetMode(autoreset_mode),
        )
        rows = slice(first, first + count)
        actions, *results = (view[rows] for view in buffers.views())
        conn.send(("ok", None))
    except Exception:
        conn.send(("error", traceback.format_exc()))
        conn.close()
        return
    while True:
        try:
            command, payload = conn.recv()
        except EOFError:  # the parent is gone
            break
        try:
            if command == "step":
                *arrays, info = envs.step(actions.copy() if payload is None else payload)
                for result, array in zip(results, arrays):
                    result[...] = array
                conn.send(("ok", info))  # after the writes: the parent reads on receipt
            elif command == "reset":
                seeds, options = payload
                conn.send(("ok", envs.reset(seed=seeds, options=options)))
            elif command == "get_attr":
                conn.send(("ok", envs.get_attr(payload)))
            elif command == "set_attr":
                envs.set_attr(*payload)
                conn.send(("ok", None))
            elif command == "call":
                name, args, kwargs = payload
                conn.send(("ok", envs.call(name, *args, **kwargs)))
            elif command == "close":
                envs.close()
                conn.send(("ok", None))
                break
            else:
                raise ValueError(f"unknown command {command!r}")
        except Exception:
            conn.send(("error", traceback.format_exc()))
    conn.close()

"""Where a plan's nodes run: here (``local``), on a Ray cluster (``ray``), or as Slurm jobs
through submitit (``slurm``). Every engine runs the same :func:`execute` on the same
nodes (frozen dataclasses, pickled to a worker); each reports every outcome as it comes
to ``on_outcome``.

Ray: a node is a task with ``num_cpus`` / ``num_gpus`` from the plan, taking its needs'
results as arguments (so it starts as soon as they finish and resources allow) and
retried by Ray when its worker dies (``max_retries``): the retry resumes the node's
runs from their checkpoints. Slurm: one job per node, submitted once its needs have
finished (awaited here, in the driver); partition, time and GPUs pass through.

A stop (SIGINT or SIGTERM on the driver, :mod:`taco_bench.loop.stopping`) starts no
further node and asks the nodes in flight to stop at their next checkpoint (local: the
same process; Ray: the task is cancelled, which interrupts its worker's main thread
into its own clean stop; Slurm: the job is cancelled, a SIGTERM); their outcome is
``stopped``; the nodes never started are not reported (nor, on Ray, a cancelled task
that ended in an error rather than in its outcome).

A new engine is one function that runs a plan and one entry in :data:`ENGINES`.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from taco_bench.loop import stopping
from taco_bench.sweep.execute import NodeOutcome, execute
from taco_bench.sweep.plan import Node, SweepSpec

Outcome = NodeOutcome
RAY_RETRIES = 3  # a lost node or a killed worker, not an error of the run's own


class EngineMissing(RuntimeError):
    """The package an engine runs on is not installed."""


class EngineUnusable(RuntimeError):
    """The engine is installed but cannot run here as things are set up (the fix named)."""


def ray_temp_dir_problem() -> str | None:
    """Why a Ray cluster started here would hang, or None: Ray's workers refuse a temp dir
    inside the active virtualenv (they exit at start, and the raylet starts others, so
    the tasks wait forever without an error). Ray's temp dir is RAY_TMPDIR, else TMPDIR,
    else /tmp; nox sets TMPDIR inside the session's virtualenv when a session makes a
    temporary folder."""
    import os
    import tempfile

    venv = os.environ.get("VIRTUAL_ENV")
    temp = os.environ.get("RAY_TMPDIR") or tempfile.gettempdir()
    if not venv or not Path(temp).resolve().is_relative_to(Path(venv).resolve()):
        return None
    return (f"Ray's temp dir {temp} (RAY_TMPDIR, else TMPDIR) is inside the virtualenv "
            f"{venv}, where Ray's workers refuse to start: set RAY_TMPDIR to a folder "
            "outside it (for example RAY_TMPDIR=/tmp)")


def engine_module(engine: str):
    """The package the engine ``engine`` runs on (None for ``local``); EngineMissing if
    it is not installed."""
    package = ENGINES[engine].package
    return None if package is None else _engine_module(package)


def _engine_module(name: str):
    import importlib

    try:
        return importlib.import_module(name)
    except ImportError:
        raise EngineMissing(f"the {name} engine needs the '{name}' package: pip install "
                            "'taco-bench[sweep]'") from None


def run_local(plan: Sequence[Node], spec: SweepSpec,
              on_outcome: Callable[[Outcome], None]) -> list[Outcome]:
    """Every node in this process, in the plan's order (needs come first); the caller
    holds the signals (a stop asked ends the node in flight at its next checkpoint and
    starts no other)."""
    done: dict[str, Outcome] = {}
    for node in plan:
        if stopping.requested() is not None:
            break
        done[node.name] = execute(node, spec, *(done[n] for n in node.needs),
                                  own_signals=False)
        on_outcome(done[node.name])
    return [done[node.name] for node in plan if node.name in done]


def _stopped(name: str) -> Outcome:
    return NodeOutcome(name, "stopped", error="stopped by the sweep's driver")


def _lost(name: str, err: Exception) -> Outcome:
    """The outcome of a node whose worker or job died under it (not its run's error)."""
    return NodeOutcome(name, "failed", error=f"{type(err).__name__}: {err}")


def run_ray(plan: Sequence[Node], spec: SweepSpec,
            on_outcome: Callable[[Outcome], None], address: str | None = None
            ) -> list[Outcome]:
    """Every node as a Ray task on the cluster at ``address``: None starts a cluster of
    this sweep's own (``ray.init(address="local")``), never joining one that another
    process on this machine started (RAY_ADDRESS, or the latest started, is what
    ``address="auto"`` joins, when asked)."""
    ray = _engine_module("ray")
    started_here = not ray.is_initialized()
    problem = ray_temp_dir_problem() if started_here and address is None else None
    if problem:
        raise EngineUnusable(problem)
    if started_here:
        # No runtime_env: one puts Ray's runtime-env agent on every worker's start, where
        # an agent that never answers leaves the tasks pending without an error (Ray's
        # issues 17558, 19411); a node's output goes to its log through execute's own
        # flushed file, so the workers' stdout buffering does not matter.
        ray.init(address="local" if address is None else address, log_to_driver=False)
    try:
        largest = max((n["Resources"].get("CPU", 0) for n in ray.nodes() if n["Alive"]),
                      default=1)
        remote = ray.remote(max_retries=RAY_RETRIES, retry_exceptions=False)(execute)
        refs: dict[str, object] = {}  # Ray's object refs, by node
        for node in plan:  # needs first, so their refs exist
            options = {"num_cpus": min(node.cpus, largest), "num_gpus": node.gpus,
                       "name": node.name}
            refs[node.name] = remote.options(**options).remote(
                node, spec, *(refs[n] for n in node.needs))
        outcomes: dict[object, Outcome] = {}
        pending = list(refs.values())
        names = {ref: name for name, ref in refs.items()}
        cancelled = False
        while pending:
            if stopping.requested() is not None and not cancelled:
                cancelled = True
                for ref in pending:  # a running task stops at its next checkpoint
                    ray.cancel(ref, force=False)
            ready, pending = ray.wait(pending, num_returns=1, timeout=0.5)
            for ref in ready:
                try:
                    outcomes[ref] = ray.get(ref)
                except Exception as err:
                    if cancelled:  # stopped at a checkpoint, or never begun
                        continue
                    # retries spent: the worker kept dying
                    outcomes[ref] = _lost(names[ref], err)
                on_outcome(outcomes[ref])
        return [outcomes[refs[node.name]] for node in plan if refs[node.name] in outcomes]
    finally:
        if started_here:
            ray.shutdown()


def run_slurm(plan: Sequence[Node], spec: SweepSpec,
              on_outcome: Callable[[Outcome], None], cluster: str | None = None,
              partition: str | None = None, time_min: int = 24 * 60,
              poll_s: float = 5.0) -> list[Outcome]:
    """Every node as a job of submitit's executor (``cluster``: None picks Slurm when it is
    there; 'local' runs the jobs as processes here, as the tests do)."""
    submitit = _engine_module("submitit")
    folder = Path(spec.out) / "sweep-logs" / "submitit"
    done: dict[str, Outcome] = {}
    running: dict[str, object] = {}  # submitit's jobs, by node
    waiting = list(plan)
    cancelled = False
    while waiting or running:
        if stopping.requested() is not None:
            waiting = []  # never submitted
            if not cancelled:
                cancelled = True
                for job in running.values():  # a SIGTERM: a stop at its next checkpoint
                    job.cancel(check=False)
        for node in [n for n in waiting if all(need in done for need in n.needs)]:
            waiting.remove(node)
            executor = submitit.AutoExecutor(folder=folder, cluster=cluster)
            options: dict[str, str | int] = {"timeout_min": time_min, "name": node.name,
                                             "cpus_per_task": max(1, int(node.cpus))}
            if node.gpus:
                options["gpus_per_node"] = max(1, round(node.gpus))
            if partition is not None:
                options["slurm_partition"] = partition
            executor.update_parameters(**options)
            running[node.name] = executor.submit(
                execute, node, spec, *(done[n] for n in node.needs))
        for name, job in list(running.items()):
            if job.done():
                try:
                    done[name] = job.result()
                except Exception as err:  # the job itself died (time limit, node lost)
                    done[name] = _stopped(name) if cancelled else _lost(name, err)
                del running[name]
                on_outcome(done[name])
        if running:
            time.sleep(poll_s)
    return [done[node.name] for node in plan if node.name in done]


@dataclass(frozen=True)
class Engine:
    """How ``--engine NAME`` runs a plan: ``run(plan, spec, on_outcome, options)``, where
    ``options`` are the sweep's command-line options, and the package it runs on."""

    run: Callable[[Sequence[Node], SweepSpec, Callable[[Outcome], None],
                   argparse.Namespace], list[Outcome]]
    package: str | None  # None: nothing beyond taco-bench


def _local(plan, spec, on_outcome, options: argparse.Namespace) -> list[Outcome]:
    return run_local(plan, spec, on_outcome)


def _ray(plan, spec, on_outcome, options: argparse.Namespace) -> list[Outcome]:
    return run_ray(plan, spec, on_outcome, options.address)


def _slurm(plan, spec, on_outcome, options: argparse.Namespace) -> list[Outcome]:
    return run_slurm(plan, spec, on_outcome, options.slurm_cluster, options.slurm_partition,
                     options.slurm_time_min)


# The engines by their --engine name.
ENGINES: dict[str, Engine] = {
    "local": Engine(_local, None),
    "ray": Engine(_ray, "ray"),
    "slurm": Engine(_slurm, "submitit"),
}

"""Where a plan's nodes run: here (``local``), on a Ray cluster (``ray``), or as Slurm jobs
through submitit (``slurm``). Every engine runs the same :func:`execute` on the same
node dicts; each reports every outcome as it comes to ``on_outcome``.

Ray: a node is a task with ``num_cpus`` / ``num_gpus`` from the plan, taking its needs'
results as arguments (so it starts as soon as they finish and resources allow) and
retried by Ray when its worker dies (``max_retries``): the retry resumes the node's
runs from their checkpoints. Slurm: one job per node, submitted once its needs have
finished (awaited here, in the driver); partition, time and GPUs pass through.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from taco_bench.sweep.execute import execute

Outcome = dict[str, Any]
RAY_RETRIES = 3  # a lost node or a killed worker, not an error of the run's own


class EngineMissing(RuntimeError):
    """The package an engine runs on is not installed."""


def _engine_module(name: str):
    import importlib

    try:
        return importlib.import_module(name)
    except ImportError:
        raise EngineMissing(f"the {name} engine needs the '{name}' package: pip install "
                            "'taco-bench[sweep]'") from None


def run_local(plan: Sequence[dict[str, Any]], spec: dict[str, Any],
              on_outcome: Callable[[Outcome], None]) -> list[Outcome]:
    """Every node in this process, in the plan's order (needs come first)."""
    done: dict[str, Outcome] = {}
    for node in plan:
        done[node["name"]] = execute(node, spec, *(done[n] for n in node["needs"]))
        on_outcome(done[node["name"]])
    return [done[node["name"]] for node in plan]


def run_ray(plan: Sequence[dict[str, Any]], spec: dict[str, Any],
            on_outcome: Callable[[Outcome], None], address: str | None = None
            ) -> list[Outcome]:
    """Every node as a Ray task on the cluster at ``address`` (None: a local one)."""
    ray = _engine_module("ray")
    started_here = not ray.is_initialized()
    if started_here:
        ray.init(address=address, log_to_driver=False,
                 runtime_env={"env_vars": {"PYTHONUNBUFFERED": "1"}})
    try:
        largest = max((n["Resources"].get("CPU", 0) for n in ray.nodes() if n["Alive"]),
                      default=1)
        remote = ray.remote(max_retries=RAY_RETRIES, retry_exceptions=False)(execute)
        refs: dict[str, Any] = {}
        for node in plan:  # needs first, so their refs exist
            options = {"num_cpus": min(node["cpus"], largest), "num_gpus": node["gpus"],
                       "name": node["name"]}
            refs[node["name"]] = remote.options(**options).remote(
                node, spec, *(refs[n] for n in node["needs"]))
        outcomes: dict[Any, Outcome] = {}
        pending = list(refs.values())
        names = {ref: name for name, ref in refs.items()}
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for ref in ready:
                try:
                    outcomes[ref] = ray.get(ref)
                except Exception as err:  # retries spent: the worker kept dying
                    outcomes[ref] = {"name": names[ref], "state": "failed", "wall_s": 0.0,
                                     "records": [], "error": f"{type(err).__name__}: {err}"}
                on_outcome(outcomes[ref])
        return [outcomes[refs[node["name"]]] for node in plan]
    finally:
        if started_here:
            ray.shutdown()


def run_slurm(plan: Sequence[dict[str, Any]], spec: dict[str, Any],
              on_outcome: Callable[[Outcome], None], cluster: str | None = None,
              partition: str | None = None, time_min: int = 24 * 60,
              poll_s: float = 5.0) -> list[Outcome]:
    """Every node as a job of submitit's executor (``cluster``: None picks Slurm when it is
    there; 'local' runs the jobs as processes here, as the tests do)."""
    submitit = _engine_module("submitit")
    folder = Path(spec["out"]) / "sweep-logs" / "submitit"
    done: dict[str, Outcome] = {}
    running: dict[str, Any] = {}
    waiting = list(plan)
    while waiting or running:
        for node in [n for n in waiting if all(need in done for need in n["needs"])]:
            waiting.remove(node)
            executor = submitit.AutoExecutor(folder=folder, cluster=cluster)
            options: dict[str, Any] = {"timeout_min": time_min, "name": node["name"],
                                       "cpus_per_task": max(1, int(node["cpus"]))}
            if node["gpus"]:
                options["gpus_per_node"] = max(1, round(node["gpus"]))
            if partition is not None:
                options["slurm_partition"] = partition
            executor.update_parameters(**options)
            running[node["name"]] = executor.submit(
                execute, node, spec, *(done[n] for n in node["needs"]))
        for name, job in list(running.items()):
            if job.done():
                try:
                    done[name] = job.result()
                except Exception as err:  # the job itself died (time limit, node lost)
                    done[name] = {"name": name, "state": "failed", "wall_s": 0.0,
                                  "records": [], "error": f"{type(err).__name__}: {err}"}
                del running[name]
                on_outcome(done[name])
        if running:
            time.sleep(poll_s)
    return [done[node["name"]] for node in plan]

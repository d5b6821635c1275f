"""What the stages of a run share: the request, its run folder, and one trained stage.

A stage is one training run of the loop (an MTRL run, a source run, or one transfer
target); ``train`` holds its folder with a lock, restarts it cleanly if it was
killed before its first checkpoint, and resumes it otherwise.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from taco_bench.cards.methods import MethodCard
from taco_bench.cards.overrides import Overrides
from taco_bench.cards.protocols import ProtocolCard, Stage, load_protocol
from taco_bench.cards.schema import content_hash, to_plain
from taco_bench.envs.vector import VectorMode
from taco_bench.methods.registry import MethodEntry, get_method
from taco_bench.results import RESULT_FILE, read_record
from taco_bench.runner.evaluation import evaluate, evaluation_goals
from taco_bench.runner.seeding import derive_seeds
from taco_bench.runner.train import (
    CHECKPOINT,
    METRICS,
    RunDirError,
    StageRun,
    agent_policy,
    train_stage,
)

OBS_DIM, ACTION_DIM = 39, 4  # every Meta-World v3 task
REQUEST_FILE = "run.json"


@dataclass(frozen=True)
class RunRequest:
    method: MethodEntry
    protocol: ProtocolCard
    budget: str
    seed: int
    out: Path
    device: str = "auto"
    vector_mode: VectorMode = "async"
    overrides: tuple[str, ...] = ()  # the --set items, as typed
    source: Path | None = None  # transfer: an existing MTRL run to transfer from

    def as_dict(self) -> dict[str, Any]:
        return {"method": self.method.name, "protocol": self.protocol.name,
                "budget": self.budget, "seed": self.seed, "out": str(self.out),
                "device": self.device, "vector_mode": self.vector_mode,
                "overrides": list(self.overrides),
                "source": None if self.source is None else str(self.source)}


def run_dir_for(request: RunRequest) -> Path:
    method = request.method.name.replace(":", "__")  # plugin names carry a ':'
    return (Path(request.out) / request.protocol.name / method / request.budget
            / f"seed-{request.seed}")


def _saved_request(run_dir: Path) -> dict[str, Any]:
    path = Path(run_dir) / REQUEST_FILE
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise RunDirError(f"{run_dir} is not a run folder (no {REQUEST_FILE})") from None
    except json.JSONDecodeError as err:
        raise RunDirError(f"{path} is corrupt ({err}); it was left untouched") from None


# What makes two requests the same run (device and vector mode give the same numbers).
_SAME_RUN_KEYS = ("method", "protocol", "budget", "seed", "overrides", "source")


def holds_request(run_dir: Path, request: RunRequest) -> bool:
    """Whether ``run_dir`` (which has a run.json) was started by this very request."""
    saved, wanted = _saved_request(run_dir), request.as_dict()
    return all(saved.get(key) == wanted[key] for key in _SAME_RUN_KEYS)


def finished_record(request: RunRequest) -> dict[str, Any] | None:
    """The result record of this request's run if it has finished, else None.

    A transfer protocol runs SAC-scratch for its costs, and ``--method sac`` may ask
    for the same run later: both reuse the finished one. A record made by another
    request is not this run's (None); one made under an older protocol card is an
    error, never passed off as current.
    """
    run_dir = run_dir_for(request)
    path = run_dir / RESULT_FILE
    if not path.exists() or not holds_request(run_dir, request):
        return None
    record = read_record(path)
    if record["protocol"]["hash"] != request.protocol.hash:
        raise RunDirError(
            f"{run_dir} holds a finished run of an older {request.protocol.name} card "
            f"(hash {record['protocol']['hash']}, the card is now {request.protocol.hash}): "
            "choose another --out to run the current card")
    return record


def request_from_run_dir(run_dir: Path) -> RunRequest:
    saved = _saved_request(run_dir)
    return RunRequest(
        method=get_method(saved["method"]), protocol=load_protocol(saved["protocol"]),
        budget=saved["budget"], seed=saved["seed"], out=Path(saved["out"]),
        device=saved["device"], vector_mode=saved["vector_mode"],
        overrides=tuple(saved["overrides"]),
        source=None if saved["source"] is None else Path(saved["source"]),
    )


class DeviceError(RuntimeError):
    """The asked-for device is not there."""


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise DeviceError(f"--device cuda asked for, but this torch ({torch.__version__}) sees "
                          "no CUDA device; use --device cpu, or install a CUDA build of torch")
    return torch.device(name)


def method_fields(cls: type) -> list[str]:
    return [f.name for f in dataclasses.fields(cls.Config)]


@dataclass
class Context:
    """What the stages of one run share."""

    request: RunRequest
    cls: type
    card: MethodCard
    overrides: Overrides
    device: torch.device
    run_dir: Path
    common: dict[str, Any] = field(default_factory=dict)

    def header(self, stage: Stage, card: MethodCard, env_id: str, env_kwargs: dict,
               role: str) -> dict[str, Any]:
        header = {
            **self.common, "role": role, "stage": to_plain(stage),
            "method": {"name": card.name, "hash": card.hash, "card": card.as_dict(),
                       "distribution": self.request.method.distribution},
            "env": {"id": env_id, "kwargs": env_kwargs},
        }
        header["fingerprint"] = content_hash({k: header[k] for k in (
            "role", "stage", "method", "env", "protocol", "budget", "seed", "overrides")})
        return header


def initial_probs(agent: Any, env_kwargs: dict, num_env_tasks: int) -> list[float] | None:
    """The method's fixed P (over its tasks), restricted to the env's tasks."""
    initial = getattr(agent, "initial_task_probs", None)
    if initial is None:
        return None
    probs = initial()
    picked = [probs[i] for i in env_kwargs.get("task_indices", range(num_env_tasks))]
    return picked if sum(picked) > 0 else None


def say(text: str) -> None:
    print(text, flush=True)


def train(ctx: Context, agent: Any, stage: Stage, card: MethodCard, stage_dir: Path,
           env_id: str, tasks: tuple[str, ...], env_kwargs: dict, role: str, label: str,
           threshold: float | None = None, stop_when_reached: bool = False):
    seeds = derive_seeds(ctx.request.seed, stage.num_envs)
    header = ctx.header(stage, card, env_id, env_kwargs, role)
    run = StageRun(agent=agent, env_id=env_id, tasks=tasks, stage=stage, seeds=seeds,
                   run_dir=stage_dir, device=ctx.device,
                   vector_mode=ctx.request.vector_mode, header=header,
                   env_kwargs=env_kwargs,
                   task_probs=initial_probs(agent, env_kwargs, len(tasks)),
                   success_threshold=threshold, stop_when_reached=stop_when_reached,
                   label=label)
    with stage_lock(stage_dir):  # e.g. two transfer protocols sharing one source run
        resume = (stage_dir / CHECKPOINT).exists()
        if not resume and (stage_dir / METRICS).exists():
            # Started but killed before its first checkpoint: nothing to continue from.
            stale = stage_dir / f"{METRICS}.abandoned"
            (stage_dir / METRICS).replace(stale)
            say(f"{stage_dir}: no checkpoint was written before the stop; restarting the "
                   f"stage (its partial metrics are kept as {stale.name})")
        return train_stage(run, resume=resume)


@contextlib.contextmanager
def stage_lock(stage_dir: Path):
    """Hold the stage folder for this process; another one waits rather than racing."""
    stage_dir.mkdir(parents=True, exist_ok=True)
    try:
        import fcntl
    except ImportError:  # no advisory locks (Windows): run unguarded
        yield
        return
    with open(stage_dir / ".lock", "w") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            say(f"{stage_dir} is in use by another process: waiting for it to finish")
            fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def evaluate_only(ctx: Context, agent: Any, stage: Stage, env_id: str,
                   tasks: tuple[str, ...], env_kwargs: dict):
    """Methods that do not learn are scored once; their curve is flat by definition."""
    import gymnasium as gym

    from taco_bench.envs.vector import make_vector_env

    seeds = derive_seeds(ctx.request.seed, stage.num_envs)
    envs = make_vector_env(env_id, stage.num_envs, mode=ctx.request.vector_mode,
                           episode_length=stage.episode_length, goal_seed=seeds.goal_seed,
                           autoreset=gym.vector.AutoresetMode.DISABLED, **env_kwargs)
    try:
        goals = evaluation_goals(len(tasks), stage.eval_episodes_per_task, seeds.eval_goals)

        result = evaluate(agent_policy(agent, ctx.device, deterministic=True), envs, tasks,
                          goals)
    finally:
        envs.close()
    point = {"env_steps": 0, "success": result.per_task(), "mean_success": result.mean_success}
    return [point]


def index_kwargs(tasks: tuple[str, ...], indices: list[int], num_tasks: int) -> dict:
    return {"tasks": list(tasks), "task_indices": indices, "num_tasks": num_tasks} if len(
        tasks) > 1 else {"task_indices": indices, "num_tasks": num_tasks}

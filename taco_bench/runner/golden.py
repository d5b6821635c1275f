"""Golden updates: the inputs that an official code's update and ours both start from,
and the summaries of what an update leaves behind.

``scripts/golden_mtrl.py`` runs the official code from these inputs and writes its
numbers under ``tests/data/golden/``; ``tests/test_golden_updates.py`` runs our update
from the same inputs and compares. Every input (the agent's initial weights, the batch,
the policy's noise draws) is built here from a seed by our code, on the CPU, so a
fixture stores the seed and each input's SHA-256 rather than the tensors: the test
rebuilds them and checks the digests, so an input that no longer rebuilds to the same
bytes fails by name instead of as a loss that disagrees.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from typing import Any

import torch

from taco_bench.cards.tasksets import load_task_set
from taco_bench.loop.batch_layout import BatchLayout, make_layout, probs_over_agent_tasks
from taco_bench.methods.base import Batch
from taco_bench.methods.registry import get_method

CPU = torch.device("cpu")
TERMINATED_SHARE = 0.05  # a few ended episodes, so that the bootstrap's cut is compared too
SLICE_FRACTIONS = (0.0, 1 / 7, 1 / 3, 1 / 2, 2 / 3, 1.0)  # where each tensor is sampled


# SAC-scratch learns one task at a time (the transfer protocols' baseline): MT10's first
ONE_TASK_METHODS = frozenset({"sac"})
# PCGrad projects only the task gradients that conflict, and at initial weights none do:
# the entropy bonus (-alpha log pi, about -36 at mtrl's log-std bounds) outweighs Meta-
# World's rewards, so every task's target pulls its Q the same way. Its batch scales the
# rewards by ten and gives the odd tasks' the other sign, [0, 100] and [-100, 0], so that
# from the first update the critics' task gradients conflict (each with half the tasks)
# and its projection, and the order of it, are what the golden update checks.
CONFLICTING_REWARD_METHODS = frozenset({"pcgrad"})
# A transfer method's golden update is its target stage's (after exploration): the agent
# its from_source makes for a new task after MT10 (transfer-mt10's first target), from a
# source agent of its own card on MT10 as built from the next seed (so that the target's
# fresh networks are not the source's), and a batch of the new task alone, one chunk,
# as the target's replay holds it.
TRANSFER_TARGETS = {"anil": "sweep"}


def mt10_tasks() -> tuple[str, ...]:
    return tuple(load_task_set("mt10").tasks)


def golden_tasks(method: str) -> tuple[str, ...]:
    """The tasks a method's golden update is for: MT10, or its first task alone."""
    tasks = mt10_tasks()
    return tasks[:1] if method in ONE_TASK_METHODS else tasks


def golden_agent(method: str, seed: int, **changes: Any):
    """The method's agent for its golden tasks as its card builds it (``changes``: values set
    otherwise, for a test that shows the fixture tells them apart)."""
    from taco_bench.runner.agents import build_agent, task_spec  # the one place agents are built

    card = get_method(method).card()
    if changes:
        card = card.with_config(changes, "golden")
    if method not in TRANSFER_TARGETS:
        return build_agent(card, task_spec(golden_tasks(method)), CPU, seed)
    from taco_bench.cards.tasksets import task_descriptions_card
    from taco_bench.methods.base import TransferSource

    source = build_agent(card, task_spec(golden_tasks(method)), CPU, seed + 1)
    target = TRANSFER_TARGETS[method]
    spec = source.spec.with_task(target, task_descriptions_card().descriptions[target])
    return build_agent(card, spec, CPU, seed,
                       source=TransferSource(source.state_dict(), source.spec, "finetune"))


def golden_batch(agent: Any, seed: int, layout: BatchLayout | None = None) -> Batch:
    """A task-grouped batch of the card's size: ``T`` chunks of ``batch_size / T``, one per
    task in task order (a transfer method's: one chunk, of its new task), or, given a
    ``layout``, its chunks (``task_layout``: the one the replay samples under the
    agent's P). Observations and actions in [-1, 1] (Meta-World's action box, its
    observations' usual range), rewards in [0, 10] (Meta-World's; but see
    ``CONFLICTING_REWARD_METHODS``), a few ended episodes."""
    spec, size = agent.spec, agent.config.batch_size
    if layout is not None:
        tasks, per = list(layout.chunk_task), layout.chunk_size
    else:
        # a transfer's target stage: the new task (its spec's last) alone
        tasks = ([spec.num_tasks - 1] if agent.name in TRANSFER_TARGETS
                 else list(range(spec.num_tasks)))
        if size % len(tasks):
            raise ValueError(f"batch {size} does not split into {len(tasks)} equal task chunks")
        per = size // len(tasks)
    chunks = len(tasks)
    gen = torch.Generator().manual_seed(seed)

    def uniform(*shape: int, low: float = -1.0, high: float = 1.0) -> torch.Tensor:
        return low + (high - low) * torch.rand(shape, generator=gen)

    obs = uniform(chunks, per, spec.obs_dim)
    action = uniform(chunks, per, spec.action_dim)
    reward = uniform(chunks, per, low=0.0, high=10.0)
    if agent.name in CONFLICTING_REWARD_METHODS:
        odd = torch.arange(chunks) % 2 == 1
        reward = torch.where(odd[:, None], -10.0, 10.0) * reward
    return Batch(
        obs=obs, action=action, reward=reward,
        next_obs=uniform(chunks, per, spec.obs_dim),
        terminated=(torch.rand((chunks, per), generator=gen) < TERMINATED_SHARE).float(),
        chunk_task=torch.tensor(tasks),
        chunk_valid=torch.ones(chunks),
    )


def task_layout(agent: Any) -> BatchLayout:
    """The layout a learning run's replay samples for the agent under its own P
    (``initial_task_probs``; None: uniform), as the stage loop makes it
    (``StageLoop.set_probs``): TaCo's is 13 chunks, two for each task at twice the
    others' weight."""
    tasks = agent.spec.num_tasks
    probs = probs_over_agent_tasks(agent.initial_task_probs(), range(tasks), tasks)
    return make_layout(probs, agent.config.batch_size)


def golden_noise(batch: Batch, updates: int, seed: int) -> torch.Tensor:
    """``[updates, 2, C, c, A]``: each update's standard-normal draws, for the next
    observations' actions and then the current ones' (the order of SACAgent.losses and of
    mtrl's update: the target first, then the actor)."""
    gen = torch.Generator().manual_seed(seed)
    return torch.randn((updates, 2, *batch.action.shape), generator=gen)


# The CPU kernels the fixtures' inputs were built on. Their weights and noise pass
# through torch's initialisers and normal draws, whose rounding is the kernels' (measured:
# under torch's default kernels about half the weights and 38% of the noise draws move by
# an ulp or two against the fixtures), so they rebuild bit for bit on these kernels only.
# Every x86 CPU with AVX2 runs them when ATEN_CPU_CAPABILITY asks (read at torch's import):
# the same compiled code, the same IEEE 754 operations, the same bytes.
FIXTURE_KERNELS = "AVX2"
FIXTURE_KERNELS_ENV = {"ATEN_CPU_CAPABILITY": "avx2"}


def on_fixture_kernels() -> bool:
    """Whether torch runs, in this process, the CPU kernels the fixtures were built on."""
    return torch.backends.cpu.get_cpu_capability() == FIXTURE_KERNELS


def digest(tensors: Mapping[str, torch.Tensor]) -> str:
    """SHA-256 over the names, dtypes, shapes and bytes of ``tensors``, in name order."""
    hasher = hashlib.sha256()
    for name in sorted(tensors):
        tensor = tensors[name].detach().cpu().contiguous()
        hasher.update(f"{name}:{tensor.dtype}:{tuple(tensor.shape)};".encode())
        hasher.update(tensor.numpy().tobytes())
    return "sha256:" + hasher.hexdigest()


def batch_tensors(batch: Batch) -> dict[str, torch.Tensor]:
    return {name: getattr(batch, name) for name in batch.__dataclass_fields__}


def agent_tensors(agent: Any) -> dict[str, torch.Tensor]:
    """Every tensor of the agent's ``nets`` by name: actor, critics, targets, log alpha."""
    return {name: tensor.detach() for name, tensor in agent.nets.named_parameters()}


def slice_indices(numel: int) -> list[int]:
    return sorted({min(numel - 1, int(f * (numel - 1))) for f in SLICE_FRACTIONS})


def summarise(tensor: torch.Tensor) -> dict[str, float | dict[str, float]]:
    """A tensor in a few numbers: its sum and L2 norm (in float64) and its values at
    fixed places of its flat (row-major, our layout) form."""
    flat = tensor.detach().double().flatten()
    places = slice_indices(flat.numel())
    return {"sum": flat.sum().item(), "norm": flat.norm().item(),
            "slice": {str(i): flat[i].item() for i in places}}


def grad_norm(params: Any) -> float:
    """The global L2 norm of the parameters' gradients (none counts zero)."""
    squares = [p.grad.double().pow(2).sum() for p in params if p.grad is not None]
    return math.sqrt(sum(squares).item()) if squares else 0.0


def network_grad_norms(agent: Any) -> dict[str, float]:
    """Each optimiser's gradient norm as its last step saw it, by part (actor, critic,
    alpha, CARE's task_encoder): the update leaves the gradients in place (the next one
    zeroes them), and an optimiser's parameters are what the official code's steps."""
    return {part: grad_norm(p for group in optimizer.param_groups for p in group["params"])
            for part, optimizer in agent.optimizers.items()}


@contextmanager
def fed_noise(agent: Any, noise: torch.Tensor) -> Iterator[None]:
    """The agent's updates draw ``noise[0]``, ``noise[1]``, ... instead of its generator's."""
    draws = iter(noise)

    def from_fixture(shape: torch.Size) -> torch.Tensor:
        draw = next(draws)
        if draw.shape != torch.Size(shape):
            raise ValueError(f"the fixture's noise is {tuple(draw.shape)}, the update asks "
                             f"for {tuple(shape)}")
        return draw.clone()

    agent.noise = from_fixture
    try:
        yield
    finally:
        del agent.noise  # the class's method again

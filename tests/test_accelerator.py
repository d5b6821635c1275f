"""What the accelerator path rests on, checked on the CPU: an update never reads a
tensor back to the host."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import compiles_on_cpu
from torch.utils._python_dispatch import TorchDispatchMode

from taco_bench.loop.batch_layout import make_layout
from taco_bench.loop.replay import ReplayBuffer
from taco_bench.methods.base import TransferSource
from taco_bench.methods.registry import get_method
from taco_bench.runner.agents import build_agent, task_spec

MT3 = ("reach", "push", "door-open")
MT10 = ("reach", "push", "pick-place", "door-open", "drawer-open", "drawer-close",
        "button-press-topdown", "peg-insert-side", "window-open", "window-close")
# Ops that hand a tensor's value to Python (item(), bool(), int()) or whose output
# shape depends on the data: on a GPU each one waits for every kernel queued before it.
HOST_READS = ("_local_scalar_dense", "is_nonzero", "nonzero", "masked_select", "unique",
              "_unique", "_unique2", "unique_consecutive", "repeat_interleave", "item")


class HostReads(TorchDispatchMode):
    def __init__(self):
        super().__init__()
        self.seen: list[str] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = func.__name__.split(".")[0]
        masks = name in ("index", "index_put", "index_put_") and any(
            isinstance(i, torch.Tensor) and i.dtype == torch.bool for i in args[1])
        if name in HOST_READS or masks:  # a boolean-mask index has a data-dependent size
            self.seen.append(str(func))
        return func(*args, **(kwargs or {}))


def small_card(method: str):
    return get_method(method).card().with_config(
        {"batch_size": 24, "hidden_sizes": [16, 16], "replay_capacity": 200}, "test")


def filled_replay(num_tasks: int, sampler: str = "device") -> ReplayBuffer:
    replay = ReplayBuffer(200, 39, 4, num_tasks, torch.device("cpu"), seed=0, sampler=sampler)
    rng = np.random.default_rng(0)
    replay.add(rng.normal(size=(60, 39)), rng.uniform(-1, 1, (60, 4)), rng.normal(size=60),
               rng.normal(size=(60, 39)), np.zeros(60), np.arange(60) % num_tasks)
    return replay


@pytest.mark.parametrize("method", ["sac", "mtsac", "mhsac", "paco", "taco", "taco-online",
                                    "anil", "film", "pcgrad", "soft-module", "care", "moore"])
def test_an_update_reads_nothing_back_to_the_host(method):
    card = small_card(method)
    spec = task_spec(MT3[:1] if method == "sac" else MT3)
    agent = build_agent(card, spec, torch.device("cpu"), 0)
    replay = filled_replay(spec.num_tasks)
    layout = make_layout(np.ones(spec.num_tasks), card.config.batch_size)
    agent.update(replay.sample(layout))  # first step: optimiser state is created
    with HostReads() as reads:
        for _ in range(3):
            stats = agent.update(replay.sample(layout))
    assert reads.seen == []
    assert all(torch.is_tensor(v) and v.dim() == 0 for v in stats.values())


@pytest.mark.parametrize(("method", "mode"), [("paco", "finetune"), ("paco", "fixed-phi"),
                                              ("anil", "finetune")])
def test_a_transfer_update_reads_nothing_back_to_the_host(method, mode):
    card = small_card(method)
    source_spec = task_spec(MT3)
    source = build_agent(card, source_spec, torch.device("cpu"), 0)
    spec = source_spec.with_task("sweep", "")
    agent = build_agent(card, spec, torch.device("cpu"), 1,
                        source=TransferSource(source.state_dict(), source_spec, mode))
    replay = filled_replay(spec.num_tasks)
    layout = make_layout([0, 0, 0, 1], card.config.batch_size)
    agent.update(replay.sample(layout))
    with HostReads() as reads:
        agent.update(replay.sample(layout))  # the exploration stage (critic only)
        agent.end_exploration()
        agent.update(replay.sample(layout))
    assert reads.seen == []


# -- --compile: the compiled step computes what the eager one does ----------------------------
COMPILE_STEPS = 5
# float32 kernels fused and reordered by inductor: losses agree to ~1e-7 relative after
# 5 steps (measured); 1e-5 leaves room for another CPU, and any real error is far larger.
RTOL, ATOL = 1e-5, 1e-6


def eager_and_compiled(card, spec, source=None):
    pair = [build_agent(card, spec, torch.device("cpu"), 0, source=source) for _ in range(2)]
    assert pair[1].compile_update("default")
    return pair


# One compiled network per family, each in its smallest setting: the MLP (mtsac), the
# multi-head network through a transfer (anil: the graph recompiled when exploration
# ends) and the compositional one through a transfer (paco fixed-phi: w learns through
# composed layers while Phi stays frozen; its exploration graph left out, the recompile
# being anil's to show). Every compile costs tens of seconds on two cores; multi-head
# SAC, PaCo's full update and TaCo-online are compiled on the GPU (tests/test_cuda.py,
# scripts/device_check.sh). mtsac's case is the very graph of the compiled
# kill-and-resume test in test_runner.py (MT10, the smoke card's batch 40 and widths
# [32, 32]), which then comes from torch's on-disk cache, whichever runs second.
@compiles_on_cpu
@pytest.mark.slow
@pytest.mark.parametrize(("method", "transfer", "explore_steps"), [
    ("mtsac", None, 0), ("paco", "fixed-phi", 0), ("anil", "finetune", 2)])
def test_the_compiled_update_gives_the_eager_losses_and_parameters(method, transfer,
                                                                  explore_steps):
    card, spec, source = small_card(method), task_spec(MT3), None
    if transfer is None:
        # the exact tanh correction: mtrl's clamped one (mtsac's card) is ill-conditioned
        # where an action saturates, one rounding of tanh moving log pi by up to 0.11, and
        # inductor's tanh rounds otherwise (measured: 2.8e-3 on the third update's actor
        # loss); this test is of the compiled critic-first step, not of that formula
        card = get_method(method).card().with_config(
            {"batch_size": 40, "hidden_sizes": [32, 32], "replay_capacity": 200,
             "tanh_log_prob": "exact"}, "test")
        spec = task_spec(MT10)
    else:
        trained = build_agent(card, spec, torch.device("cpu"), 0)
        source = TransferSource(trained.state_dict(), spec, transfer)
        spec = spec.with_task("sweep", "")
    eager, compiled = eager_and_compiled(card, spec, source)
    replay = filled_replay(spec.num_tasks, sampler="host")
    layout = make_layout(np.ones(spec.num_tasks), card.config.batch_size)
    for step in range(COMPILE_STEPS):
        if transfer is not None and step == explore_steps:
            for agent in (eager, compiled):
                agent.end_exploration()  # the graph is guarded on it: recompiled here
        batch = replay.sample(layout)
        a, b = eager.update(batch), compiled.update(batch)
        for key in a:
            torch.testing.assert_close(b[key], a[key], rtol=RTOL, atol=ATOL, msg=key)
    for (name, x), (_, y) in zip(eager.state_dict()["modules"]["actor"].items(),
                                 compiled.state_dict()["modules"]["actor"].items()):
        torch.testing.assert_close(y, x, rtol=RTOL, atol=ATOL, msg=name)
    assert eager.updates == compiled.updates == COMPILE_STEPS


@compiles_on_cpu
@pytest.mark.slow
def test_a_compiled_update_is_the_same_whatever_its_process_compiled_before():
    """The same agent, batch and noise give the same compiled update bit for bit, before
    and after the process compiled the step at another batch size. torch.compile's
    default would recompile the step for any shape at the second size, and that kernel
    rounds otherwise (measured: 1.2e-10 on a weight); our steps compile for static
    shapes (methods/compiled.py), so what a run computes does not depend on the process
    it runs in (a resumed run, a stage after another, a test after others). Batch 40
    and widths [32, 32] on MT10: the graph of the test above, from torch's cache."""
    from taco_bench.runner import golden

    def compiled_run(batch_size: int) -> dict[str, torch.Tensor]:
        agent = golden.golden_agent("mtsac", 0, batch_size=batch_size, hidden_sizes=[32, 32])
        agent.compile_update("default")
        batch = golden.golden_batch(agent, 1)
        with golden.fed_noise(agent, golden.golden_noise(batch, 3, 2)):
            for _ in range(3):
                agent.update(batch)
        return golden.agent_tensors(agent)

    first = compiled_run(40)
    compiled_run(60)
    again = compiled_run(40)
    for name, tensor in first.items():
        assert torch.equal(again[name], tensor), name

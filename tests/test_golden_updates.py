"""Our update reproduces the official code's: golden fixtures replayed.

Each fixture under ``tests/data/golden/`` holds what an official implementation's update
produced from initial weights, a batch and noise draws that our code builds from seeds
(``taco_bench/runner/golden.py``; the fixture keeps their SHA-256, checked here first),
written by ``scripts/golden_mtrl.py`` (its docstring: how to fetch the official code and
regenerate). Here our update runs from the same inputs and must give the same losses,
gradient norms, parameters and temperatures.

Tolerances, and why: the two codes compute the same sums in other orders (a batched
matmul of T heads against mtrl's masked sum over every head, PyTorch's fused Adam
against its for-loop Adam, Polyak as lerp against tau p + (1 - tau) p', log pi's
Gaussian term summed in another order), so float32 rounding (2^-24 ~ 6e-8 relative per
operation) separates them, never more. After one update the losses and gradient norms
agree within rtol 1e-5 (a few hundred roundings deep; measured over mhsac, mtsac, care
and sac: at most 6.3e-7, sac's temperature gradient; anil 1.5e-7, film 1.4e-7, pcgrad
against mtrl's float64 update 7.0e-7); after ten, each update feeding the next, within
1e-4 (measured: at most 7.1e-6, mhsac's actor gradient norm; anil 8.1e-7, film 3.0e-6;
pcgrad: see below).
Parameters: an element's Adam step is lr * m / (sqrt(v) + eps), about lr = 3e-4 in size
whatever its gradient, so a gradient within rounding of zero can step either way, and
a tensor's sum moves by a few lr where a few such elements do. Every summarised value
is compared within rtol 1e-5 after one update and 1e-4 after ten, with atol 1e-6 /
1e-5 (a three-hundredth and a thirtieth of a step) for values near zero (the
zero-started biases); a sum's atol also takes rtol times the tensor's norm, the scale
its rounding has (a random walk over the elements) where a weight's sum cancels to
near zero. Measured: sums within 8.1e-7 / 1.2e-5 of max(|sum|, norm) after 1 / 10
updates (the latter a 400 x 400 weight of mhsac's actor, off by 1.2e-3: four elements'
steps), slices within 3e-8 / 9.4e-7. A real difference between the two updates is far
above these: the same fixture replayed in our joint order (the actor on the pre-step
critics) misses mtrl's first actor loss by 2.2e-3 relative
(``test_the_fixture_tells_the_update_orders_apart``).

PCGrad's reference is mtrl's update in float64 (the fixture's ``float64`` says how), and
its float32 update is kept beside it: mtrl's projection sums float32 products over the
flattened per-task gradients, turn after turn, and its result (the mean of gradients
that partly cancel) keeps that rounding, 1.4e-5 on its first critic gradient norm,
above the 1e-5 every other fixture meets; ours, from the Gram matrix, meets the float64
update at 7e-7 there (measured). Over ten updates float32 rounding of either code grows
through the projection and Adam's first steps (mtrl's float32 update is 2.3e-4 from its
float64 one at update 4, measured; ours 1.5e-4 at update 9, and closer than mtrl's
float32 at every update), so at that depth PCGrad's tolerance is the larger of the
above and the distance of mtrl's own float32 update from its float64 one
(``float32_floor``, ``float32_param_floor``): float32's rounding of this update,
measured on the official code, not a number chosen to pass.

Every golden test runs on the CPU kernels its fixture's inputs were built on
(``golden.FIXTURE_KERNELS``): elsewhere torch's initialisers and normal draws round
otherwise, the inputs are not the fixture's bytes, and no tolerance above would be the
one measured. Where this process runs other kernels (an AVX-512 machine), these tests
skip here and ``tests/test_golden_kernels.py`` runs them in a child on the fixtures'
kernels (``ATEN_CPU_CAPABILITY=avx2``), at the same tolerances.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

from taco_bench.cards.schema import CardError
from taco_bench.methods.sac import SACAgent
from taco_bench.nn.layers import xavier_zero_bias_
from taco_bench.runner import golden

# Each golden module's mark: run on the fixtures' kernels, here or in a child
# (tests/test_golden_kernels.py), never against inputs of other bytes.
ON_FIXTURE_KERNELS = pytest.mark.skipif(
    not golden.on_fixture_kernels(),
    reason=f"torch runs {torch.backends.cpu.get_cpu_capability()} kernels here and the "
           f"fixtures' inputs rebuild bit for bit on {golden.FIXTURE_KERNELS} ones: "
           "tests/test_golden_kernels.py runs this test there, in a child")
pytestmark = ON_FIXTURE_KERNELS

FIXTURES = Path(__file__).parent / "data" / "golden"
MTRL_METHODS = ("mhsac", "mtsac", "care", "sac", "pcgrad", "anil", "film")
LOSS_RTOL = {1: 1e-5, 10: 1e-4}
PARAM_TOL = {1: (1e-5, 1e-6), 10: (1e-4, 1e-5)}  # (rtol, atol) by update


def load(method: str) -> dict:
    return json.loads((FIXTURES / f"mtrl-{method}.json").read_text())


def replay(method: str, fixture: dict, **changes):
    """Our agent, batch and noise as the fixture's inputs say; then our updates, with the
    losses and gradient norms of each and every parameter after the recorded ones."""
    inputs = fixture["inputs"]
    agent = golden.golden_agent(method, inputs["weight_seed"], **changes)
    batch = golden.golden_batch(agent, inputs["batch_seed"])
    noise = golden.golden_noise(batch, inputs["updates"], inputs["noise_seed"])
    updates, after = [], {}
    held = hold_at_start(agent, fixture.get("held_at_start", ()))
    if "orders" in fixture:
        fed_orders(agent, fixture["orders"], inputs["updates"])
    with golden.fed_noise(agent, noise):
        for step in range(1, inputs["updates"] + 1):
            stats = agent.update(batch)
            updates.append({"losses": {k: stats[k].item() for k in ("critic", "actor", "alpha")},
                            "grad_norms": golden.network_grad_norms(agent)})
            if str(step) in fixture["after"]:
                after[str(step)] = {"params": {
                    name: golden.summarise(t) for name, t in golden.agent_tensors(agent).items()
                    if name not in held}, "temperatures": agent.temperatures()}
    for name, start in held.items():  # held: where the fixture's network stays mtrl's
        assert torch.equal(golden.agent_tensors(agent)[name], start), name
    return agent, batch, noise, updates, after


def hold_at_start(agent, held) -> dict[str, torch.Tensor]:
    """SAC+FiLM: the tensors named by ``held`` (FiLM's generators and task embeddings)
    get no gradient and no optimiser, so that each network stays the plain MLP that
    mtrl's update runs (the fixture's ``driven``); returns them by name, as they start."""
    kept = {}
    for name, param in agent.nets.named_parameters():
        if any(part in name for part in held):
            param.requires_grad_(False)
            kept[name] = param.detach().clone()
    if kept:
        agent.optimizers = agent.make_optimizers()
    return kept


def fed_orders(agent, orders: list, updates: int) -> None:
    """PCGrad's projection orders from the fixture: mtrl draws one [T - 1, T] shuffle per
    projected loss (pcgrad.py:158,170-178), the critic's, the actor's and the
    temperature's in each update; ours projects the critic's and the actor's (the
    temperatures are per task, so mtrl's third projection has nothing to remove: each
    task's gradient has its own entry alone). Row k of mtrl's is each task's k-th other
    task; our ``[T, S]`` order is its transpose."""
    assert len(orders) == 3 * updates, "three shuffles an update"
    by_part = {part: iter([torch.tensor(orders[3 * u + k]).T for u in range(updates)])
               for k, part in enumerate(("critic", "actor"))}
    agent.projection_order = lambda part: next(by_part[part])


@pytest.fixture(scope="module", params=MTRL_METHODS)
def replayed(request):
    fixture = load(request.param)
    return request.param, fixture, replay(request.param, fixture)


def test_the_inputs_rebuild_from_their_seeds(replayed):
    """The fixture stores seeds, not tensors: our code must rebuild the same bytes."""
    _, fixture, (_, batch, noise, _, _) = replayed
    digests = fixture["inputs"]["digests"]
    # the weights before any update: rebuilt afresh (the replayed agent has trained)
    fresh = golden.golden_agent(fixture["inputs"]["method"], fixture["inputs"]["weight_seed"])
    assert golden.digest(golden.agent_tensors(fresh)) == digests["weights"]
    assert golden.digest(golden.batch_tensors(batch)) == digests["batch"]
    assert golden.digest({"noise": noise}) == digests["noise"]


def test_the_fixture_names_its_source(replayed):
    _, fixture, _ = replayed
    assert fixture["repository"] == "facebookresearch/mtrl"
    assert len(fixture["commit"]) == 40 and fixture["regenerate"].startswith(
        "python scripts/golden_mtrl.py")
    assert "gym/__init__.py" in fixture["shims"]


def float32_floor(fixture: dict, update: int) -> float:
    """Where the reference is mtrl's update in float64 (PCGrad: FLOAT64_SHIM in the
    fixture), the relative distance of mtrl's own float32 update from it at ``update``
    (0-based), the largest over its losses and gradient norms: float32's rounding of
    this update, measured on the official code. 0 for a fixture without that run."""
    if "float32_run" not in fixture:
        return 0.0
    ref, f32 = fixture["updates"][update], fixture["float32_run"]["updates"][update]
    return max(abs(f32[kind][key] / value - 1.0) for kind in ("losses", "grad_norms")
               for key, value in ref[kind].items())


def first_update(method: str, fixture: dict, **changes) -> dict:
    """Our first update from the fixture's inputs, the card changed by ``changes``: its
    losses and each network's gradient norm (what a fixture's first update is compared
    on, where a test shows the fixture tells the card's choices apart)."""
    inputs = fixture["inputs"]
    agent = golden.golden_agent(method, inputs["weight_seed"], **changes)
    batch = golden.golden_batch(agent, inputs["batch_seed"])
    noise = golden.golden_noise(batch, inputs["updates"], inputs["noise_seed"])
    with golden.fed_noise(agent, noise[:1]):
        stats = agent.update(batch)
    return {"losses": {k: stats[k].item() for k in ("critic", "actor", "alpha")},
            "grad_norms": golden.network_grad_norms(agent)}


def assert_scalars_match(theirs: list[dict], ours: list[dict], step: int,
                         kinds: tuple[str, ...] = ("losses", "grad_norms"),
                         floor=lambda update: 0.0) -> None:
    """Each update's scalars (``kinds``: losses, gradient norms) up to ``step``, each at its
    depth's tolerance (LOSS_RTOL), or no tighter than ``floor(update)`` (PCGrad's: see
    :func:`float32_floor`)."""
    for update in range(step):
        rtol = max(LOSS_RTOL[1 if update == 0 else 10], floor(update))
        for kind in kinds:
            for key, value in theirs[update][kind].items():
                mine = ours[update][kind][key]
                assert mine == pytest.approx(value, rel=rtol), (
                    f"update {update + 1}: {kind} {key}: ours {mine!r}, official {value!r}")


def assert_params_match(theirs: dict, mine: dict, rtol: float, atol: float,
                        temperatures: bool = True) -> None:
    """The parameter summaries after an update (per-tensor sum, norm and slices) and,
    with ``temperatures``, the temperatures, within (rtol, atol)."""
    assert set(mine["params"]) == set(theirs["params"])
    for name, summary in theirs["params"].items():
        got = mine["params"][name]
        # a sum's rounding scales with the tensor's norm (each element's error adds up
        # as a random walk), not with the sum, which cancels to near 0 in a weight
        assert got["sum"] == pytest.approx(summary["sum"], rel=rtol,
                                           abs=atol + rtol * summary["norm"]), (name, "sum")
        assert got["norm"] == pytest.approx(summary["norm"], rel=rtol, abs=atol), (name, "norm")
        assert set(got["slice"]) == set(summary["slice"]), name
        for place, value in summary["slice"].items():
            assert got["slice"][place] == pytest.approx(value, rel=rtol, abs=atol), (
                name, place)
    if temperatures:
        assert mine["temperatures"] == pytest.approx(theirs["temperatures"], rel=rtol)


@pytest.mark.parametrize("step", [1, 10])
def test_losses_and_gradient_norms_match_the_official_update(replayed, step):
    _, fixture, (_, _, _, ours, _) = replayed
    # PCGrad: or no farther from mtrl's float64 update than its float32 update is
    assert_scalars_match(fixture["updates"], ours, step,
                         floor=lambda update: float32_floor(fixture, update))


def float32_param_floor(fixture: dict, step: str) -> tuple[float, float]:
    """As :func:`float32_floor`, for the parameters after ``step``: how far mtrl's float32
    update's summaries lie from its float64 update's, the largest over every tensor
    (sums relative to |sum| + norm, the scale the sum tolerance has; norms relative;
    slices absolute); (0, 0) for a fixture without that run."""
    if "float32_run" not in fixture:
        return 0.0, 0.0
    ref, f32 = fixture["after"][step]["params"], fixture["float32_run"]["after"][step]["params"]
    relative, absolute = 0.0, 0.0
    for name, summary in ref.items():
        other = f32[name]
        relative = max(relative,
                       abs(other["sum"] - summary["sum"]) / (abs(summary["sum"]) + summary["norm"]),
                       abs(other["norm"] / summary["norm"] - 1.0) if summary["norm"] else 0.0)
        absolute = max([absolute] + [abs(other["slice"][k] - v)
                                     for k, v in summary["slice"].items()])
    return relative, absolute


@pytest.mark.parametrize("step", ["1", "10"])
def test_parameters_and_temperatures_match_the_official_update(replayed, step):
    _, fixture, (_, _, _, _, after) = replayed
    rtol, atol = PARAM_TOL[int(step)]
    floor_rtol, floor_atol = float32_param_floor(fixture, step)  # PCGrad's: see there
    rtol, atol = max(rtol, floor_rtol), max(atol, floor_atol)
    assert_params_match(fixture["after"][step], after[step], rtol, atol)


def test_the_initialisation_follows_the_official_scheme_in_law(replayed):
    """The initial weights are ours (the fixture is built from them), so the scheme is
    checked against mtrl's own draw by its law: zero biases where mtrl's are, and each
    weight's spread within 10% of mtrl's draw (the torch default differs by 40% or
    more on every layer here: 1/sqrt(3 fan_in) against sqrt(2 / (fan_in + fan_out)))."""
    _, fixture, _ = replayed
    fresh = golden.golden_agent(fixture["inputs"]["method"], fixture["inputs"]["weight_seed"])
    tensors = golden.agent_tensors(fresh)
    for name, law in fixture["mtrl_init"].items():
        tensor = tensors[name]
        if law["all_zero"]:
            assert bool((tensor == 0).all()), name
        else:
            assert tensor.std().item() == pytest.approx(law["std"], rel=0.1), name
            bound = math.sqrt(6.0 / sum(tensor.shape[-2:]))  # Xavier-uniform's
            assert tensor.abs().max().item() <= bound, name


def test_the_fixture_tells_the_update_orders_apart():
    """The same inputs in the joint order miss the official actor loss by far more than
    the tolerance: the fixture can see a wrong order, so its match means something."""
    fixture = load("mhsac")
    *_, ours, _ = replay("mhsac", fixture, update_order="joint")
    theirs = fixture["updates"]
    first = abs(ours[0]["losses"]["actor"] / theirs[0]["losses"]["actor"] - 1.0)
    assert first > 100 * LOSS_RTOL[1]
    assert ours[0]["losses"]["critic"] == pytest.approx(theirs[0]["losses"]["critic"],
                                                        rel=LOSS_RTOL[1])


def test_the_clamped_tanh_correction_is_mtrls_where_actions_saturate():
    """No action saturates at the fixture's initial weights (there the exact and clamped
    forms agree to 1e-7, measured), so the first update cannot tell them apart; where
    they differ, ours is mtrl's formula, written out here from mtrl/agent/components/
    actor.py:42-43,62-66 (Gaussian log-density, then less log(relu(1 - a^2) + 1e-6))."""
    gen = torch.Generator().manual_seed(0)
    mean = 8.0 * torch.randn((3, 5, 4), generator=gen)  # most |a| within 1e-6 of 1
    log_std = -9.0 + torch.rand((3, 5, 4), generator=gen)
    noise = torch.randn((3, 5, 4), generator=gen)
    action, logp = SACAgent.squashed_sample(mean, log_std, noise, "clamped")
    pi = torch.tanh(mean + noise * log_std.exp())
    theirs = ((-0.5 * noise.pow(2) - log_std).sum(-1) - 0.5 * math.log(2 * math.pi) * 4
              - torch.log(torch.relu(1 - pi.pow(2)) + 1e-6).sum(-1))
    torch.testing.assert_close(action, pi)
    torch.testing.assert_close(logp, theirs, rtol=1e-5, atol=1e-5)
    _, exact = SACAgent.squashed_sample(mean, log_std, noise, "exact")
    assert (exact - logp).abs().max() > 10.0  # the floor: up to 13.8 a dimension apart


@pytest.mark.parametrize("method", ["paco", "soft-module"])
def test_critic_first_is_refused_where_a_method_needs_one_pass(method):
    """PaCo's maskout and Soft-Module's reweighting see every loss of one pass: a
    critic-first card for them is refused by name, not trained. (PCGrad defines it: a
    projection per phase, as mtrl's pcgrad.py projects each loss it is given.)"""
    with pytest.raises(CardError, match="'critic_first' is not defined for a method"):
        golden.golden_agent(method, 0, update_order="critic_first", batch_size=20,
                            hidden_sizes=[8, 8])


def test_xavier_refuses_a_layer_it_does_not_know():
    """A card asking for mtrl's initialisation gets it on every layer or is refused."""
    class Odd(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.scale = torch.nn.Parameter(torch.ones(3))

    with pytest.raises(ValueError, match="does not know the layer Odd"):
        xavier_zero_bias_(torch.nn.Sequential(torch.nn.Linear(2, 3), Odd()))


def first_critic_grad_norm(fixture: dict, order=None) -> float:
    """Our first update's critic gradient norm from the fixture's inputs, its critic
    projected in ``order`` (a function of the fixture's ``[T, T - 1]`` order) or, where
    ``order`` gives None, not projected."""
    inputs = fixture["inputs"]
    agent = golden.golden_agent("pcgrad", inputs["weight_seed"])
    batch = golden.golden_batch(agent, inputs["batch_seed"])
    noise = golden.golden_noise(batch, 1, inputs["noise_seed"])
    fed_orders(agent, fixture["orders"][:3], 1)
    fed = agent.projection_order
    tasks = agent.spec.num_tasks

    def projection_order(part):
        drawn = fed(part)
        if part != "critic" or order is None:
            return drawn
        chosen = order(drawn)
        return torch.empty((tasks, 0), dtype=torch.long) if chosen is None else chosen

    agent.projection_order = projection_order
    with golden.fed_noise(agent, noise):
        agent.update(batch)
    return golden.network_grad_norms(agent)["critic"]


def test_the_pcgrad_fixture_sees_the_projection_and_its_order():
    """The fixture's batch makes the tasks' critic gradients conflict from the first
    update (golden.CONFLICTING_REWARD_METHODS), each task with several others, so both
    the projection and the order of it show far above the tolerance: no projection,
    or every task's order reversed, misses mtrl's first critic gradient norm by far."""
    fixture = load("pcgrad")
    theirs = fixture["updates"][0]["grad_norms"]["critic"]
    unprojected = first_critic_grad_norm(fixture, lambda drawn: None)
    reversed_order = first_critic_grad_norm(fixture, lambda drawn: drawn.flip(1))
    assert abs(unprojected / theirs - 1.0) > 1.0  # 2.7 times mtrl's
    assert abs(reversed_order / theirs - 1.0) > 100 * LOSS_RTOL[1]
    # and mtrl's own float32 rounding of its projection is what the float64 run removes
    floor = float32_floor(fixture, 0)
    assert LOSS_RTOL[1] < floor < 100 * LOSS_RTOL[1]


@pytest.mark.parametrize("order", ["actor_first", "temperature_first"])
def test_pcgrad_refuses_an_order_it_has_no_projection_for(order):
    """PCGrad projects in the joint and the critic-first order only (mtrl's); the core's
    other orders would step unprojected gradients, so they are refused by name."""
    with pytest.raises(CardError, match=f"'{order}' is not defined for a method"):
        golden.golden_agent("pcgrad", 0, update_order=order, batch_size=20,
                            hidden_sizes=[8, 8])

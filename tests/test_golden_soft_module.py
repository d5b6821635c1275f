"""Our soft-module update reproduces RchalYang/Soft-Module's ``MTSAC.update(batch)``.

``tests/data/golden/soft-module.json`` holds what the official code's update produced,
with its own soft-modular networks, from our initial weights, our batch (MT10, 1280:
128 per task, no ended episodes: the code has no terminal mask) and our noise draws,
for 10 updates (``scripts/golden_soft_module.py``: its docstring says how to fetch the
code at the pinned commit and regenerate). Here our update runs from the same inputs
and must give the same losses (as the code logs them: the temperature-reweighted
critic and actor losses), the same gradient norms (each network's before its clip to
norm 1, and each optimiser's as it steps), parameters and temperatures.

Tolerances are those of ``tests/test_golden_updates.py`` (imported), for the reasons
its docstring gives: the two codes compute the same sums in other orders (a batched
matmul over the modules against one nn.Linear per module, the one-hot embedding as a
column lookup against a matmul with the one-hot, fused Adam against the for-loop Adam,
Polyak as lerp, log pi's Gaussian term from the noise against torch's Normal.log_prob
of the pre-tanh value), so float32 rounding separates them. Measured on this fixture:
losses and gradient norms within 1.8e-7 relative after one update and 2.3e-7 over ten;
parameters' sums within 2.2e-7 / 4.6e-7 of max(|sum|, norm) after 1 / 10 updates,
slices within 1.2e-7 / 8e-7 relative (where above 1e-3), the temperatures equal.

What rounding can do beyond that, and why the fixture's batch and noise seeds are 3
and 4, not mtrl's fixtures' 1 and 2: from those, after the first update, one current
observation puts unit 130 of the actor's first layer at exactly 0.0 before its ReLU in
the code's float32 and at 7.5e-9 in ours. That sample's share of the unit's gradient
then counts in ours only: at the second update that row's gradient differs by up to
30%, and Adam, which steps every element by about lr (3e-4) whatever its gradient's
size (the actor's are 1e-6 to 1e-4 here: the code's 3e-3 output layers), carries it on,
so that after 10 updates the actor's elements differ by up to 7.6e-5 and a 2 x 400 x
256 module weight's sum by 1.1e-2 (37 lr), three tensors outside the tolerance, while
every loss and gradient norm still agrees within 2.9e-6 and every critic within 2e-7
(measured; seeds (1, 1, 2) meet such a tie too). A machine whose kernels round
otherwise may meet one with these seeds; the failure then names actor tensors after 10
updates, with the losses agreeing.

What the fixture can see: our update in the joint order (the losses reading the
temperatures as they were before their step) misses the code's first actor loss by
3e-4 relative, with the exact tanh correction the first actor gradient norm by 8.8e-5
(``test_the_fixture_tells_the_official_choices_apart``).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import test_golden_updates as shared
import torch
from test_golden_updates import LOSS_RTOL, PARAM_TOL

from taco_bench.methods.soft_module import TORCHRL_LAST
from taco_bench.runner import golden

pytestmark = shared.ON_FIXTURE_KERNELS  # on the kernels its fixture was built on

FIXTURE = Path(__file__).parent / "data" / "golden" / "soft-module.json"
METHOD = "soft-module"
LARGE = 1000  # a tensor whose spread its draw shows: its std within 10% (7 sigma at 1000)


def load() -> dict:
    return json.loads(FIXTURE.read_text())


def inputs(fixture: dict, **changes):
    """Our agent, the batch (the code has no terminal mask, mt_sac.py:166-168: the batch
    both updates see ends no episode) and the noise, as the fixture's seeds say."""
    seeds = fixture["inputs"]
    agent = golden.golden_agent(METHOD, seeds["weight_seed"], **changes)
    batch = golden.golden_batch(agent, seeds["batch_seed"])
    batch = dataclasses.replace(batch, terminated=torch.zeros_like(batch.terminated))
    return agent, batch, golden.golden_noise(batch, seeds["updates"], seeds["noise_seed"])


def replay(fixture: dict, updates: int | None = None, **changes):
    """Our updates from the fixture's inputs: each one's losses, gradient norms (each
    network's before its clip, as clip_grad_norm_ returns it, and each optimiser's as it
    steps) and every parameter after the recorded ones."""
    agent, batch, noise = inputs(fixture, **changes)
    updates = fixture["inputs"]["updates"] if updates is None else updates
    names = {id(agent.actor): "actor", id(agent.critics[0]): "critic0",
             id(agent.critics[1]): "critic1"}
    clipped: dict[str, float] = {}
    clip = agent.clip_gradients

    def noted_clip(*networks):
        for net in networks:
            clipped[names[id(net)]] = golden.grad_norm(net.parameters())
        clip(*networks)

    agent.clip_gradients = noted_clip
    ours, after = [], {}
    with golden.fed_noise(agent, noise):
        for step in range(1, updates + 1):
            clipped.clear()
            stats = agent.update(batch)
            ours.append({"losses": {k: stats[k].item() for k in ("critic", "actor", "alpha")},
                         "grad_norms": golden.network_grad_norms(agent),
                         "clip_norms": dict(clipped)})
            if str(step) in fixture["after"]:
                after[str(step)] = {"params": {
                    name: golden.summarise(t) for name, t in golden.agent_tensors(agent).items()},
                    "temperatures": agent.temperatures()}
    return batch, noise, ours, after


@pytest.fixture(scope="module")
def fixture():
    return load()


@pytest.fixture(scope="module")
def fresh(fixture):
    """The agent before any update: its weights are the fixture's inputs."""
    return inputs(fixture)[0]


@pytest.fixture(scope="module")
def replayed(fixture):
    return replay(fixture)


def test_the_inputs_rebuild_from_their_seeds(fixture, fresh, replayed):
    """The fixture stores seeds, not tensors: our code must rebuild the same bytes."""
    batch, noise, _, _ = replayed
    digests = fixture["inputs"]["digests"]
    assert golden.digest(golden.agent_tensors(fresh)) == digests["weights"]
    assert golden.digest(golden.batch_tensors(batch)) == digests["batch"]
    assert golden.digest({"noise": noise}) == digests["noise"]


def test_the_fixture_names_its_source(fixture):
    assert fixture["repository"] == "RchalYang/Soft-Module"
    assert len(fixture["commit"]) == 40 and fixture["regenerate"].startswith(
        "python scripts/golden_soft_module.py")
    assert "gym/__init__.py" in fixture["shims"]
    assert fixture["agent_config"]["config_file"] == (
        "meta_config/mt10/modular_2_2_2_256_reweight_rand.json")


@pytest.mark.parametrize("step", [1, 10])
def test_losses_and_gradient_norms_match_the_official_update(fixture, replayed, step):
    _, _, ours, _ = replayed
    for update in range(step):
        for kind in ("losses", "grad_norms", "clip_norms"):
            assert set(ours[update][kind]) == set(fixture["updates"][update][kind]), kind
    shared.assert_scalars_match(fixture["updates"], ours, step,
                                kinds=("losses", "grad_norms", "clip_norms"))


@pytest.mark.parametrize("step", ["1", "10"])
def test_parameters_and_temperatures_match_the_official_update(fixture, replayed, step):
    _, _, _, after = replayed
    rtol, atol = PARAM_TOL[int(step)]
    shared.assert_params_match(fixture["after"][step], after[step], rtol, atol)


def test_the_initialisation_follows_the_official_scheme_in_law(fixture, fresh):
    """The initial weights are ours (the fixture is built from them), so the scheme is
    checked against the code's own draw by its law: every constant tensor (its biases
    of 0.1) the same constant, every large tensor's spread within 10% of the code's and
    its largest value within 5% of the code's (a uniform draw's bound), the small ones
    (routing-logit and output biases) within uniform_init's 3e-3 as the code's are. The
    torch default differs by 25% or more on every large weight here (1/sqrt(fan_in)
    against the code's 1/sqrt(fan_out)) and draws no constant bias."""
    tensors = golden.agent_tensors(fresh)
    laws = fixture["official_init"]
    assert set(laws) == {name for name in tensors if name != "log_alpha"
                         and not name.startswith("targets.")}
    for name, law in laws.items():
        tensor = tensors[name].double()
        if law["constant"] is not None:
            assert bool((tensor == law["constant"]).all()), name
        elif tensor.numel() >= LARGE:
            assert tensor.std().item() == pytest.approx(law["std"], rel=0.1), name
            assert tensor.abs().max().item() == pytest.approx(law["max_abs"], rel=0.05), name
        else:
            assert law["max_abs"] <= TORCHRL_LAST, name
            assert tensor.abs().max().item() <= TORCHRL_LAST, name
    for index in range(2):  # the targets start as copies of the critics (twin_sac_q.py:35-36)
        prefix = f"critics.{index}."
        for name, tensor in tensors.items():
            if name.startswith(prefix):
                target = tensors[f"targets.{index}." + name.removeprefix(prefix)]
                assert torch.equal(target, tensor), name


@pytest.mark.parametrize(("changes", "kind", "key"), [
    ({"update_order": "joint"}, "losses", "actor"),
    ({"tanh_log_prob": "exact"}, "grad_norms", "actor")])
def test_the_fixture_tells_the_official_choices_apart(fixture, changes, kind, key):
    """The same inputs in the joint order (every loss reading the temperatures as they
    were before their step), or with the exact tanh correction, miss the code's first
    update by far more than the tolerance: the fixture sees the card's choices, so its
    match means something."""
    _, _, ours, _ = replay(fixture, updates=1, **changes)
    theirs = fixture["updates"][0][kind][key]
    assert abs(ours[0][kind][key] / theirs - 1.0) > 5 * LOSS_RTOL[1]

"""Our moore update reproduces MOORE's own: its golden fixture replayed.

``tests/data/golden/moore.json`` holds what MOORE's ``MTSAC.fit`` (AhmedMagdyHendawy/
MOORE on mushroom-rl 1.9.2, its MOORE networks: orthogonal experts) produced in 10
updates from our initial weights, batch and noise draws, written by
``scripts/golden_moore.py`` (its docstring: how to fetch MOORE and regenerate). Here our
update runs from the same inputs, by the replay and the comparisons of
``tests/test_golden_updates.py``, at its tolerances (rtol 1e-5 after one update, 1e-4
after ten; its docstring says why).

Measured (this fixture, our card v3): losses and gradient norms within 5.7e-8 / 5.1e-7
relative after 1 / 10 updates (the latter the actor's gradient norm at update 6);
parameter sums within 3.1e-7 / 2.6e-5 of max(|sum|, norm), norms within 2.8e-8 / 1.8e-7,
slices within 3e-8 / 3.9e-7, temperatures equal. The fixture tells the card's choices
apart: in the joint order (the critic's targets from the actor before its step) the
first critic loss misses MOORE's by 5.0e-3; with the exact tanh correction the first
actor gradient norm misses by 4.8e-5 (at MOORE's start, std 1, actions saturate
enough for the 1e-6 floor to show).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import test_golden_updates as shared

from taco_bench.cards.schema import CardError
from taco_bench.methods.moore import MOORE
from taco_bench.runner import golden

pytestmark = shared.ON_FIXTURE_KERNELS  # on the kernels its fixture was built on

FIXTURE = Path(__file__).parent / "data" / "golden" / "moore.json"


def load() -> dict:
    return json.loads(FIXTURE.read_text())


@pytest.fixture(scope="module")
def replayed():
    fixture = load()
    return "moore", fixture, shared.replay("moore", fixture)


def test_the_inputs_rebuild_from_their_seeds(replayed):
    shared.test_the_inputs_rebuild_from_their_seeds(replayed)


def test_the_fixture_names_its_source(replayed):
    _, fixture, _ = replayed
    assert fixture["repository"] == "AhmedMagdyHendawy/MOORE"
    assert len(fixture["commit"]) == 40 and fixture["library"] == "mushroom-rl==1.9.2"
    assert fixture["regenerate"].startswith("python scripts/golden_moore.py")
    assert set(fixture["shims"]) == {"replay memories", "noise"}
    assert fixture["agent_config"]["orthogonal"] and fixture["agent_config"]["n_experts"] == 4


@pytest.mark.parametrize("step", [1, 10])
def test_losses_and_gradient_norms_match_moores_update(replayed, step):
    shared.test_losses_and_gradient_norms_match_the_official_update(replayed, step)


@pytest.mark.parametrize("step", ["1", "10"])
def test_parameters_and_temperatures_match_moores_update(replayed, step):
    shared.test_parameters_and_temperatures_match_the_official_update(replayed, step)


def test_the_initialisation_follows_moores_scheme_in_law():
    """Our initial weights are ours (the fixture is built from them), so init_scheme
    "moore" is checked against MOORE's own draw by its law: each of its tensors is
    uniform, so the two draws' standard deviations agree within 4 sigma of their
    sampling spread (the log of their ratio within 2.53 / sqrt(n): a uniform draw's
    sample std has relative variance 0.2 / n, twice for two draws). The torch default
    that the card had before misses it by a factor 2.1 to 2.4 on the task-weight layers
    and the heads' weights (checked below), where the heads' biases and the experts
    are torch.nn.Linear's in both."""
    fixture = load()
    missed = {scheme: [] for scheme in ("moore", "torch_default")}
    for scheme, names in missed.items():
        tensors = golden.agent_tensors(golden.golden_agent("moore", 0, init_scheme=scheme))
        for name, law in fixture["moore_init"].items():
            tensor = tensors[name]
            spread = 2.53 / math.sqrt(tensor.numel())
            if abs(math.log(tensor.std().item() / law["std"])) > spread:
                names.append(name)
    assert missed["moore"] == []
    assert sorted(missed["torch_default"]) == sorted(
        f"{net}.{name}" for net in ("actor", "critics.0", "critics.1")
        for name in ("task_weights.weight", "heads.weight"))


def first_update(fixture: dict, **changes) -> dict:
    return shared.first_update("moore", fixture, **changes)


@pytest.mark.parametrize(("changes", "kind", "key", "measured"), [
    ({"update_order": "joint"}, "losses", "critic", 5.0e-3),
    ({"tanh_log_prob": "exact"}, "grad_norms", "actor", 4.8e-5)])
def test_the_fixture_tells_the_cards_choices_apart(changes, kind, key, measured):
    """The card's order and tanh correction are MOORE's because the fixture sees the
    others: each misses MOORE's first update by far more than the tolerance."""
    fixture = load()
    theirs = fixture["updates"][0][kind][key]
    ours = first_update(fixture, **changes)[kind][key]
    assert abs(ours / theirs - 1.0) == pytest.approx(measured, rel=0.1)
    assert abs(ours / theirs - 1.0) > 4 * shared.LOSS_RTOL[1]


def test_actor_first_is_refused_where_a_method_needs_one_pass():
    """As critic-first is: a method with its own one-pass hooks (PaCo's maskout,
    PCGrad's projection, Soft-Module's reweighting see every loss of one pass) is refused
    an actor-first card by name, not trained otherwise."""
    small = golden.golden_agent("moore", 0, update_order="actor_first", batch_size=20,
                                hidden_sizes=[8, 8])

    class OwnWeights(MOORE):
        def chunk_weights(self, batch, losses):
            return batch.chunk_valid

    with pytest.raises(CardError, match="'actor_first' is not defined for a method with "
                                        "its own chunk_weights"):
        OwnWeights(small.config, small.spec, golden.CPU, 0)

"""Our mtsac update reproduces Meta-World+'s JAX MT-SAC: its golden fixture replayed.

``tests/data/golden/mwplus-mtsac.json`` holds what Meta-World+'s ``MTSAC.update``
(rainx0r/metaworld-algorithms, metaworld_algorithms/rl/algorithms/mtsac.py, jitted, on
jax 0.10 / flax / optax / distrax) produced in 10 updates from our mtsac's initial
weights, batch and noise draws, written by ``scripts/golden_mwplus_mtsac.py`` (its
docstring: how to fetch the code and regenerate, and every shim). It is the reference
for our mtsac's network, the one-hot appended to the observation (Meta-World's MT-SAC),
which mtrl's documented MT-SAC does not have (tests/data/golden/mtrl-mtsac.json feeds
mtrl's plain networks the one-hot as part of the observation).

The comparison is on equal settings, value by value (the script's docstring): where
their config exposes a value it is set to our card's (no gradient clipping, our
initialisation, which the replaced weights make moot anyway); where their code
hard-codes a value and our card has a field for it, ours runs with their value
(``OUR_CHANGES``: the log-std clamped to [-20, 2], the temperature loss on log alpha,
the exact tanh correction); Adam's eps (theirs 1e-5, hard-coded) and the critic loss
(theirs averages the two critics, ours sums them) have no card field, so their side is
shimmed: their optax.adam gets our 1e-8, and their critic gradient is doubled before it
(exactly the gradient of our sum), the fixture's critic loss and gradient norm doubled.

Their update ran twice (the fixture's ``bias_correction``): as it is (``as_is_run``),
and with optax's Adam bias corrections 1 - b^t computed without float32's rounding of
b = 0.999 (the reference, ``updates`` and ``after``), which is what our update is held
to: their update, its rounding of Adam's constants taken out, as the PCGrad fixture's
reference is mtrl's update in float64. Why: optax computes ``1 - decay**count`` in
float32, where 0.999 is 0.99900001287, so every early step of their Adam is off the
exact lr m_hat / sqrt(v_hat) by 6.6e-6 (step 1), 1.0e-5 (step 2), 3.6e-6 (step 3)
relative in every tensor at once (measured on optax.adam); ours (torch) computes the
corrections in double.

Tolerances: those of ``tests/test_golden_updates.py`` (rtol 1e-5 after one update,
1e-4 after ten, its atol for values near zero; its docstring says why), through its
replay and comparisons: float32 rounding of the same sums in other orders.

Measured (this fixture, our card v3 with OUR_CHANGES), against the reference: losses
and gradient norms within 1.2e-7 relative after one update, 3.6e-6 over ten (the
actor's gradient norm at update 8); parameter sums within 4.7e-7 / 2.7e-6 of
max(|sum|, norm) after 1 / 10 updates, norms within 9.7e-8 / 2.4e-7, slices within
7.5e-9 / 4.5e-8, temperatures equal; at most 2.7% of any tolerance. Against their
update as it is: 7.1e-7 after one update and 3.3e-5 over ten (the actor's gradient norm
at update 9), every parameter within 19% of its tolerance after one update; after ten
one value is out, actor.layers.2.bias's sum, 3.3e-5 off (2.36 times its tolerance of
1.4e-5), where the reference itself lies 2.36 times that tolerance from the as-is run:
the miss is their Adam's rounding through ten updates of the actor, none of ours
(``test_their_update_as_it_is``).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import test_golden_updates as shared

pytestmark = shared.ON_FIXTURE_KERNELS  # on the kernels its fixture was built on

FIXTURE = Path(__file__).parent / "data" / "golden" / "mwplus-mtsac.json"
METHOD = "mtsac"
# our card's fields set to what Meta-World+'s code hard-codes (rl/networks.py:60-63 the
# log-std clip, rl/algorithms/mtsac.py:425-428 the temperature loss on log alpha,
# distrax's Tanh bijector the exact correction)
OUR_CHANGES = {"log_std_transform": "clamp", "temperature_loss": "log_alpha",
               "tanh_log_prob": "exact"}


def load() -> dict:
    return json.loads(FIXTURE.read_text())


@pytest.fixture(scope="module")
def replayed():
    fixture = load()
    return METHOD, fixture, shared.replay(METHOD, fixture, **OUR_CHANGES)


def test_the_inputs_rebuild_from_their_seeds(replayed):
    """The card's own weights (OUR_CHANGES do not touch the initialisation), batch and
    noise rebuild to the bytes the fixture was made from."""
    shared.test_the_inputs_rebuild_from_their_seeds(replayed)


def test_the_fixture_names_its_source(replayed):
    _, fixture, _ = replayed
    assert fixture["repository"] == "rainx0r/metaworld-algorithms"
    assert len(fixture["commit"]) == 40
    assert fixture["regenerate"].startswith("python scripts/golden_mwplus_mtsac.py")
    assert set(fixture["shims"]) == {"env config", "noise", "optimisers", "parameters",
                                     "bias correction (the reference run)"}
    assert fixture["our_changes"] == OUR_CHANGES
    assert fixture["library"]["jax"] == "0.10.0"


def test_the_fixture_keeps_what_their_update_logged(replayed):
    """The fixture's critic loss and gradient norm are their own doubled (their loss
    averages the two critics, ours sums them: the script's docstring); the rest is as
    their update logs it. Their logged gradient norms are float32; the fixture's, of
    the gradients their optimisers received, float64."""
    _, fixture, _ = replayed
    for update in fixture["updates"] + fixture["as_is_run"]["updates"]:
        logged = update["logged"]
        assert update["losses"] == {"critic": 2.0 * logged["losses/qf_loss"],
                                    "actor": logged["losses/actor_loss"],
                                    "alpha": logged["losses/alpha_loss"]}
        norms = update["grad_norms"]
        assert norms["critic"] == pytest.approx(
            2.0 * logged["metrics/critic_grad_magnitude"], rel=1e-6)
        assert norms["actor"] == pytest.approx(logged["metrics/actor_grad_magnitude"],
                                               rel=1e-6)


def as_is(replayed):
    """``replayed`` with their update as it is in place of the reference."""
    method, fixture, ours = replayed
    run = fixture["as_is_run"]
    return method, {**fixture, "updates": run["updates"], "after": run["after"]}, ours


def test_their_update_as_it_is(replayed):
    """Against their update as it is, bias corrections rounded: the losses and gradient
    norms of all ten updates and every parameter after one meet it at the tolerances;
    after ten, each summarised value meets it within the tolerance or lies no farther
    from it than the reference does, plus the tolerance (their rounding, measured on
    their code: the one such value is actor.layers.2.bias's sum, module docstring)."""
    shared.test_losses_and_gradient_norms_match_the_official_update(as_is(replayed), 10)
    shared.test_parameters_and_temperatures_match_the_official_update(as_is(replayed), "1")
    _, fixture, (*_, after) = replayed
    rtol, atol = shared.PARAM_TOL[10]
    run, reference, ours = (fixture["as_is_run"]["after"]["10"]["params"],
                            fixture["after"]["10"]["params"], after["10"]["params"])
    beyond = []
    for name, summary in run.items():
        places = [("sum", summary["sum"], atol + rtol * summary["norm"]),
                  ("norm", summary["norm"], atol),
                  *((f"slice {k}", v, atol) for k, v in summary["slice"].items())]
        for what, value, floor in places:
            def get(summaries, what=what, name=name):
                entry = summaries[name]
                return (entry["slice"][what.split()[1]] if what.startswith("slice")
                        else entry[what])
            tolerance = max(rtol * abs(value), floor)
            theirs_off = abs(get(reference) - value)
            assert abs(get(ours) - value) <= tolerance + theirs_off, (name, what)
            if abs(get(ours) - value) > tolerance:
                beyond.append((name, what, round(theirs_off / tolerance, 2)))
    assert beyond == [("actor.layers.2.bias", "sum", 2.36)]


@pytest.mark.parametrize("step", [1, 10])
def test_losses_and_gradient_norms_match_meta_world_plus(replayed, step):
    shared.test_losses_and_gradient_norms_match_the_official_update(replayed, step)


@pytest.mark.parametrize("step", ["1", "10"])
def test_parameters_and_temperatures_match_meta_world_plus(replayed, step):
    shared.test_parameters_and_temperatures_match_the_official_update(replayed, step)


def first_update(fixture: dict, **changes) -> dict:
    return shared.first_update(METHOD, fixture, **{**OUR_CHANGES, **changes})


@pytest.mark.parametrize(("changes", "kind", "key", "measured"), [
    # the card's tanh rescaling of the log-std: std exp(-9) at a zero output, not 1
    ({"log_std_transform": "tanh"}, "losses", "actor", 10.7),
    # the card's loss on alpha: at the start, log alpha = 0, their loss (on log alpha) is
    # 0 and the card's -(log pi + H): missed by its size, not relatively
    ({"temperature_loss": "alpha"}, "losses", "alpha", 6.45),
    # the card's (mtrl's) clamped correction: its 1e-6 floor shows where actions near +-1
    ({"tanh_log_prob": "clamped"}, "grad_norms", "actor", 9.7e-5),
])
def test_the_fixture_tells_the_cards_own_values_apart(changes, kind, key, measured):
    """Each of OUR_CHANGES matters: with the card's own value instead, our first update
    misses Meta-World+'s by far more than the tolerance, so its match means something."""
    fixture = load()
    theirs = fixture["updates"][0][kind][key]
    ours = first_update(fixture, **changes)[kind][key]
    miss = abs(ours / theirs - 1.0) if theirs else abs(ours)
    assert miss == pytest.approx(measured, rel=0.1)
    assert miss > 4 * shared.LOSS_RTOL[1]

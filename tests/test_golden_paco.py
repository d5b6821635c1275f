"""Our PaCo update reproduces the official PaCo code's: its golden fixture replayed.

``tests/data/golden/paco.json`` holds what TToTMooN/paco-mtrl's ``PaCoMTSacAlgorithm``
on ALF (branch PaCo_ALF) computed from initial weights, a batch, noise and reset-mixing
draws that our code builds from seeds: ALF's own ``train_step``, ``calc_loss``,
``update_with_gradient`` and ``after_update``, driven by ``scripts/golden_paco.py`` (its
docstring: how to fetch ALF and regenerate, and every shim). The batch makes MT10's
task 2 explode (its rewards scaled by 20), so every update masks it out and resets its
w. Here our update runs from the same inputs, its reset mixes fed from the fixture.

Tolerances and why: after one update, every loss term, each task's maskout quantity,
every optimiser's gradient norm, every parameter and the temperatures within rtol 1e-5
(as tests/test_golden_updates.py; measured: at most 2.3e-6, a task's maskout quantity),
but for ``dqda``, 0.5 ||dQ/da||^2, whose float32 rounding is itself 1e-5 where torch runs
on one thread (as the CI's two workers do): ours there against ours in float64 misses
by 9.9e-6, on two threads by 3e-8 (ALF, on two, by 3e-8), so it is held to 1e-4. After
the second update, everything within rtol 1e-4 (measured: 1.0e-5 on one thread, 7.8e-6
on two). Which tasks explode and reset: exactly, in each of the ten updates; the
temperatures after ten within 1e-4 (measured: 3e-7). The CI replays the first two
updates (and, for each official card value set back, one); the ten are slow tests
(``-m slow``), as a PaCo update is 2.5 mhsac updates here.

The rest of the ten updates is not float32-reproducible, by anyone, and that is
measured rather than assumed: PaCo's K parameter sets start identical and each set's
gradient is a w-weighted sum of the tasks' that cancels, so hundreds of a 400 x 400
weight's elements have gradients within a few 1e-6 of zero, where AdamTF's step
lr g / (|g| + 3.2e-6) turns a rounding of g into a fraction of a step (after one update
ALF and ours hold 217 elements of the actor's second layer apart by up to 9.3e-5, a
third of a step, while the two gradients agree within 2.6e-5 of the tensor's largest;
measured), and the next updates amplify that: ours on one thread against ours on two
misses the fourth update's critic loss by 1.6e-4, and against ALF the tenth's gradient
norms by up to 6.7e-2, its parameters' norms by 6.6e-4 and sums by 6% of the norm
(measured). ``test_the_later_updates_are_chaotic_for_any_float32_code`` shows it on
ours alone.

TaCo (``tests/data/golden/taco.json``, same script): no official TaCo code is public and
the paper's TaCo is PaCo trained under a task distribution P, so its fixture is the PaCo
code's update on the batch our replay samples under TaCo's P (13 chunks of 98: pick-
place, drawer-open and peg-insert-side 196 samples each, the others 98; pick-place the
exploding task), from our taco agent (PaCo's weights: the same card values and seed).
ALF weighs every sample alike (the mean over all [T, B] entries, masked ones counted,
alf/algorithms/algorithm.py:1004-1010) and thresholds each task's mean over its own
samples (paco_mtsac.py:965-975); ours averages equal-sized chunks, so the same. Every
check above runs on it at the same tolerances, for the same reasons (measured, on one
thread and on two alike: after one update at most 2.7e-6, a task's maskout quantity,
with dqda at 4.6e-7 and the parameters' sums within 0.42 of their tolerance; after
the second 2.3e-5, dqda; the resets of all ten updates alike; the tenth's
temperatures 6e-8, while its gradient norms miss by up to 1.6e-2 as PaCo's do). That
the uneven counts are what it checks: each task weighed to one task's share misses the
first update's gradient norms by 2e-2 to 8e-2. TaCo-online's update is TaCo's at the
same P (neither class defines any of the update, their cards set PaCo's values):
shown bit for bit from the same weights on TaCo's batch.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import math
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
import test_golden_updates as shared
import torch

from taco_bench.methods.paco import AdamTF, PaCo, alf_mix_weights
from taco_bench.methods.taco import TaCo, TaCoOnline
from taco_bench.runner import golden

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "tests" / "data" / "golden"
METHODS = ("paco", "taco")  # each one's fixture: the PaCo code's update on its batch
RTOL = {1: 1e-5, 10: 1e-4}
PARAM_TOL = {1: (1e-5, 1e-6), 10: (1e-4, 1e-5)}
ALL_LOSSES = ("critic", "dqda", "neg_entropy", "alpha")
ONE_THREAD_ROUNDING = {"dqda": 1e-4}  # update 1's tolerance where float32 is coarser
FULL_UPDATES = 2  # every loss and gradient norm compared through this update


def script():
    """scripts/golden_paco.py as a module: the test builds its inputs as the script did."""
    spec = importlib.util.spec_from_file_location("golden_paco", ROOT / "scripts" /
                                                  "golden_paco.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@contextmanager
def fed_resets(agent: PaCo, draws: torch.Tensor) -> Iterator[None]:
    """The agent's reset mixes draw ``draws[0]``, ``draws[1]``, ... (one an update)."""
    it = iter(draws)
    agent.reset_draws = lambda shape: next(it).clone()
    try:
        yield
    finally:
        del agent.reset_draws


def replay(fixture: dict, updates: int, patch=None, **changes):
    """Our agent, batch, noise and reset draws as the fixture's inputs say; then our
    updates, with what each computed as ALF reports it, and every parameter after
    (``patch(agent)``, if given, first: a test's change to the update)."""
    gp, inputs = script(), fixture["inputs"]
    assert updates <= inputs["updates"]
    agent = golden.golden_agent(inputs["method"], inputs["weight_seed"], **changes)
    if patch is not None:
        patch(agent)
    batch = gp.paco_batch(agent, inputs["batch_seed"])
    noise = golden.golden_noise(batch, inputs["updates"], inputs["noise_seed"])
    draws = gp.reset_draws(agent, inputs["updates"], inputs["reset_seed"])
    seen = []
    hook = agent.after_update

    def keep(batch_, losses, weights):  # the pass's per-chunk losses, before the step
        seen.append({key: value.detach().clone() for key, value in losses.items()})
        return hook(batch_, losses, weights)

    agent.after_update = keep
    ours, after = [], {}
    with golden.fed_noise(agent, noise), fed_resets(agent, draws):
        for step in range(1, updates + 1):
            resets = agent.resets.clone()
            agent.update(batch)
            losses = seen[-1]
            per_task, _ = agent.task_losses(batch, losses, losses["maskout"])
            ours.append({
                # ALF's means over the window and the batch's samples, unmasked: the
                # chunks' mean, as every chunk holds as many (TaCo's tasks: 1 or 2 chunks)
                "losses": {"critic": losses["critic"].mean().item(),
                           "dqda": losses["dqda"].mean().item(),
                           "neg_entropy": -losses["entropy"].mean().item(),
                           "alpha": losses["alpha"].mean().item()},
                "task_loss": per_task.tolist(),
                "exploding": (agent.resets > resets).tolist(),
                "grad_norms": golden.network_grad_norms(agent)})
            if str(step) in fixture["after"]:  # the recorded updates it reaches
                after[str(step)] = {
                    "params": {name: golden.summarise(t)
                               for name, t in golden.agent_tensors(agent).items()},
                    "temperatures": agent.temperatures()}
    return agent, (batch, noise, draws), ours, after


def load(method: str) -> dict:
    return json.loads((GOLDEN / f"{method}.json").read_text())


@pytest.fixture(scope="module", params=METHODS)
def fixture(request) -> dict:
    return load(request.param)


@pytest.fixture(scope="module")
def replayed(fixture):
    """The first updates, all that the CI compares (the ten: the slow tests below)."""
    return replay(fixture, FULL_UPDATES)


@pytest.fixture(scope="module")
def replayed_ten(fixture):
    return replay(fixture, fixture["inputs"]["updates"])


def test_the_inputs_rebuild_from_their_seeds(fixture, replayed):
    _, (batch, noise, draws), _, _ = replayed
    digests = fixture["inputs"]["digests"]
    fresh = golden.golden_agent(fixture["inputs"]["method"], fixture["inputs"]["weight_seed"])
    assert golden.digest(golden.agent_tensors(fresh)) == digests["weights"]
    assert golden.digest(golden.batch_tensors(batch)) == digests["batch"]
    assert golden.digest({"noise": noise}) == digests["noise"]
    assert golden.digest({"reset_draws": draws}) == digests["reset_draws"]


def test_the_fixture_names_its_source(fixture):
    assert fixture["repository"] == "TToTMooN/paco-mtrl"
    assert fixture["alf"]["repository"] == "TToTMooN/alf"
    assert fixture["alf"]["branch"] == "PaCo_ALF"
    assert len(fixture["commit"]) == 40 and len(fixture["alf"]["commit"]) == 40
    assert fixture["regenerate"].startswith("python scripts/golden_paco.py")
    assert "cv2.py" in fixture["shims"]


def test_the_card_target_entropy_is_alfs(fixture):
    agent = golden.golden_agent(fixture["inputs"]["method"], 0, batch_size=20, hidden_sizes=[8])
    assert agent.target_entropy == pytest.approx(fixture["target_entropy"], rel=1e-8)


def _close(mine: float, theirs: float, rtol: float, what: str) -> None:
    assert mine == pytest.approx(theirs, rel=rtol), f"{what}: ours {mine!r}, ALF {theirs!r}"


def _same_resets(fixture: dict, ours: list[dict]) -> None:
    for update, (theirs, mine) in enumerate(zip(fixture["updates"], ours), 1):
        assert mine["exploding"] == theirs["exploding"], f"update {update}"
    assert any(fixture["updates"][0]["exploding"]), "the fixture exercises no reset"


def test_the_first_updates_mask_and_reset_the_tasks_alf_does(fixture, replayed):
    _same_resets(fixture, replayed[2])


@pytest.mark.slow  # ten updates of PaCo: the CI suite keeps its minutes for the two
def test_every_update_masks_and_resets_the_tasks_alf_does(fixture, replayed_ten):
    _same_resets(fixture, replayed_ten[2])
    assert len(replayed_ten[2]) == 10


@pytest.mark.parametrize("update", range(1, FULL_UPDATES + 1))
def test_losses_and_gradient_norms_match_the_official_update(fixture, replayed, update):
    _, _, ours, _ = replayed
    theirs, mine = fixture["updates"][update - 1], ours[update - 1]
    rtol = RTOL[1 if update == 1 else 10]
    for key in ALL_LOSSES:
        tol = max(rtol, ONE_THREAD_ROUNDING.get(key, 0.0)) if update == 1 else rtol
        _close(mine["losses"][key], theirs["losses"][key], tol, f"update {update}: {key}")
    for task, (a, b) in enumerate(zip(mine["task_loss"], theirs["task_loss"])):
        _close(a, b, rtol, f"update {update}: task {task}'s maskout quantity")
    for key, value in theirs["grad_norms"].items():
        _close(mine["grad_norms"][key], value, rtol, f"update {update}: {key} grad norm")


def test_parameters_match_the_official_update(fixture, replayed):
    _, _, _, after = replayed
    rtol, atol = PARAM_TOL[1]
    # the temperatures: their own test below, at the losses' tolerance
    shared.assert_params_match(fixture["after"]["1"], after["1"], rtol, atol,
                               temperatures=False)


def test_temperatures_match_the_official_update(fixture, replayed):
    assert replayed[3]["1"]["temperatures"] == pytest.approx(
        fixture["after"]["1"]["temperatures"], rel=RTOL[1])


@pytest.mark.slow
def test_the_tenth_temperatures_match_the_official_update(fixture, replayed_ten):
    assert replayed_ten[3]["10"]["temperatures"] == pytest.approx(
        fixture["after"]["10"]["temperatures"], rel=RTOL[10])


@pytest.mark.slow  # twenty updates
@pytest.mark.parametrize("fixture", ["paco"], indirect=True)  # TaCo's: PaCo's update
def test_the_later_updates_are_chaotic_for_any_float32_code(fixture, replayed_ten):
    """Why the losses, gradient norms and parameters are compared through the second
    update only: our own update, the actor's second-layer sets moved by one float32
    rounding (a relative 6e-8), misses itself by more than the ten-update tolerance by
    the tenth update, as ALF misses us."""
    _, _, ours, _ = replayed_ten
    agent = golden.golden_agent("paco", fixture["inputs"]["weight_seed"])
    with torch.no_grad():
        weight = agent.actor.layers[1].phi_weight
        weight.copy_(torch.nextafter(weight, torch.full_like(weight, math.inf)))
    gp = script()
    batch = gp.paco_batch(agent, fixture["inputs"]["batch_seed"])
    noise = golden.golden_noise(batch, 10, fixture["inputs"]["noise_seed"])
    draws = gp.reset_draws(agent, 10, fixture["inputs"]["reset_seed"])
    with golden.fed_noise(agent, noise), fed_resets(agent, draws):
        for _ in range(10):
            agent.update(batch)
    moved = golden.network_grad_norms(agent)["actor"] / ours[-1]["grad_norms"]["actor"] - 1
    assert abs(moved) > RTOL[10]


@pytest.mark.parametrize("fixture", ["paco"], indirect=True)  # TaCo's values are PaCo's
@pytest.mark.parametrize("value,old", [("critic_loss_weight", 1.0),
                                       ("actor_loss_states", "current"),
                                       ("w_reset", "dirichlet_present"),
                                       ("adam", "torch")])
def test_the_fixture_tells_each_official_value_apart(fixture, value, old):
    """Each card value that selects the code's behaviour, set back to ours before issue
    34, misses the first official update by far more than its tolerance."""
    _, _, ours, after = replay(fixture, 1, **{value: old})
    theirs = fixture["updates"][0]
    rtol, atol = PARAM_TOL[1]
    # each miss as a multiple of the tolerance it would be held to
    misses = [abs(ours[0]["losses"][k] - v) / (rtol * abs(v))
              for k, v in theirs["losses"].items() if k in ALL_LOSSES and v]
    misses += [abs(ours[0]["grad_norms"][k] - v) / (rtol * v)
               for k, v in theirs["grad_norms"].items()]
    for name, summary in fixture["after"]["1"]["params"].items():
        got = after["1"]["params"][name]
        misses.append(abs(got["sum"] - summary["sum"]) / (atol + rtol * summary["norm"]))
        misses += [abs(got["slice"][p] - v) / (atol + rtol * abs(v))
                   for p, v in summary["slice"].items()]
    assert max(misses) > 100, value


def test_alf_mix_weights_are_the_codes_normalised_draws():
    """paco_mtsac.py:826-838: rows of uniform draws over the non-exploding tasks,
    L1-normalised (torch.nn.functional.normalize, p=1); all exploding: all zero."""
    draws = torch.rand((4, 4), generator=torch.Generator().manual_seed(0))
    keep = torch.tensor([True, False, True, True])
    beta = alf_mix_weights(keep, draws)
    theirs = torch.nn.functional.normalize(draws[:, keep], p=1, dim=-1)
    torch.testing.assert_close(beta[:, keep], theirs)
    assert bool((beta[:, ~keep] == 0).all())
    assert bool((alf_mix_weights(torch.zeros(4, dtype=torch.bool), draws) == 0).all())


def test_adam_tf_is_alfs_update_rule():
    """alf/optimizers/adam_tf.py:126-149 written out: epsilon on the uncorrected sqrt(v),
    the bias correction in the step size; three steps on a fixed gradient."""
    gen = torch.Generator().manual_seed(0)
    start = torch.zeros(6)  # float32 resolves the steps themselves to 1e-11
    grads = [torch.randn(6, generator=gen) * 1e-5 for _ in range(3)]
    p = torch.nn.Parameter(start.clone())
    opt = AdamTF([p], lr=3e-4)
    m = torch.zeros(6, dtype=torch.float64)
    v = torch.zeros(6, dtype=torch.float64)
    ref = start.double()
    for t, g in enumerate(grads, 1):
        p.grad = g.clone()
        opt.step()
        m = 0.9 * m + 0.1 * g.double()
        v = 0.999 * v + 0.001 * g.double() ** 2
        ref = ref - 3e-4 * math.sqrt(1 - 0.999 ** t) / (1 - 0.9 ** t) * m / (v.sqrt() + 1e-7)
    torch.testing.assert_close(p.detach().double(), ref, rtol=0, atol=1e-10)
    # torch's Adam, its epsilon inside the bias correction, steps these gradients otherwise
    q = torch.nn.Parameter(start.clone())
    torch_adam = torch.optim.Adam([q], lr=3e-4, eps=1e-7)
    for g in grads:
        q.grad = g.clone()
        torch_adam.step()
    assert (q.detach().double() - ref).abs().max() > 1e-6


# -- TaCo: PaCo's update on the batch its P lays out ---------------------------------------
def test_the_taco_fixture_is_on_an_uneven_batch_of_tacos_p():
    """TaCo's batch is the layout our replay samples under TaCo's P (the stage loop's
    ``make_layout`` of it): 13 chunks of 98, pick-place, drawer-open and peg-insert-side
    two each; the exploding task is one of those, so the fixture holds a masked task of
    double count beside unmasked ones of double and single count."""
    fixture = load("taco")
    agent = golden.golden_agent("taco", fixture["inputs"]["weight_seed"])
    layout = golden.task_layout(agent)
    names = agent.spec.task_names
    assert fixture["inputs"]["layout"] == {
        "chunk_task": list(layout.chunk_task), "chunk_size": layout.chunk_size,
        "task_counts": layout.task_counts(len(names)).tolist()}
    doubled = {"pick-place", "drawer-open", "peg-insert-side"}
    assert layout.chunk_size == 98 and layout.num_chunks == 13
    assert layout.task_counts(len(names)).tolist() == [196 if n in doubled else 98
                                                       for n in names]
    assert names[fixture["inputs"]["exploding_task"]] in doubled
    # the weights are PaCo's (the same card values, the same seed): only the batch differs
    assert fixture["inputs"]["digests"]["weights"] == load("paco")["inputs"]["digests"]["weights"]
    assert fixture["inputs"]["digests"]["batch"] != load("paco")["inputs"]["digests"]["batch"]


def test_the_taco_fixture_tells_sample_weighting_from_task_weighting():
    """What the uneven batch checks: ours, as ALF, weighs every sample alike (a task with
    two chunks twice one with one); the same update with every task's chunks weighed to
    one task's share (each task's mean loss, averaged over the tasks) misses the first
    official update's gradient norms by far more than their tolerance."""
    fixture = load("taco")

    def per_task(agent):
        weigh = agent.chunk_weights

        def equal_tasks(batch, losses):
            chunks = torch.bincount(batch.chunk_task, minlength=agent.spec.num_tasks)
            share = batch.chunk_task.numel() / (agent.spec.num_tasks * chunks)
            return weigh(batch, losses) * share[batch.chunk_task].to(batch.chunk_valid.dtype)

        agent.chunk_weights = equal_tasks

    _, _, ours, _ = replay(fixture, 1, patch=per_task)
    theirs = fixture["updates"][0]
    # the maskout quantities are each task's mean over its own samples either way
    for a, b in zip(ours[0]["task_loss"], theirs["task_loss"]):
        _close(a, b, RTOL[1], "a task's maskout quantity")
    misses = [abs(ours[0]["grad_norms"][k] - v) / (RTOL[1] * v)
              for k, v in theirs["grad_norms"].items()]
    assert max(misses) > 100


# TaCo's and TaCo-online's own members: P (where it comes from, how it is regrouped) and
# the regrouping's bookkeeping, none of the update (losses, objective, chunk weights,
# maskout, reset, step, optimisers), which both inherit from PaCo unchanged
OWN_MEMBERS = {TaCo: {"initial_task_probs"},
               TaCoOnline: {"__init__", "task_parameters", "regroup", "propose_task_probs",
                            "state_dict", "load_state_dict"}}


@pytest.mark.parametrize("cls", [TaCo, TaCoOnline], ids=lambda c: c.name)
def test_taco_and_taco_online_define_nothing_of_the_update(cls):
    """So that TaCo's update is PaCo's on TaCo's batch, and TaCo-online's is TaCo's at
    the same P: their classes add only P's members, their cards set every value of
    PaCo's update as PaCo's does."""
    own = {name for name, value in vars(cls).items() if not isinstance(value, type) and (
        callable(value) or isinstance(value, (property, staticmethod, classmethod)))}
    assert own == OWN_MEMBERS[cls]
    assert cls.__mro__[1] is PaCo
    ours, paco = golden.golden_agent(cls.name, 0).config, golden.golden_agent("paco", 0).config
    for field in dataclasses.fields(paco):
        assert getattr(ours, field.name) == getattr(paco, field.name), field.name


def test_taco_onlines_update_is_tacos_at_the_same_p():
    """TaCo-online between regroupings is TaCo at its current P: from the same weights
    (TaCo-online's card: PaCo's values, the same seed), on the batch of TaCo's P, fed the
    same noise and reset draws, two updates leave every tensor, loss, maskout and reset
    bit for bit alike; before its first regrouping its P is uniform, PaCo's layout."""
    gp, inputs = script(), load("taco")["inputs"]
    taco = golden.golden_agent("taco", inputs["weight_seed"])
    online = golden.golden_agent("taco-online", inputs["weight_seed"])
    assert online.initial_task_probs() is None
    assert golden.task_layout(online) == golden.task_layout(golden.golden_agent("paco", 0))
    batch = gp.paco_batch(taco, inputs["batch_seed"])  # the layout of TaCo's P
    noise = golden.golden_noise(batch, 2, inputs["noise_seed"])
    draws = gp.reset_draws(taco, 2, inputs["reset_seed"])
    assert golden.digest(golden.agent_tensors(online)) == inputs["digests"]["weights"]
    seen = []
    for agent in (taco, online):
        stats = []
        with golden.fed_noise(agent, noise), fed_resets(agent, draws):
            for _ in range(2):
                stats.append(agent.update(batch))
        seen.append((golden.agent_tensors(agent), stats, agent.maskouts, agent.resets))
    (t_tensors, t_stats, t_masks, t_resets), (o_tensors, o_stats, o_masks, o_resets) = seen
    assert t_tensors.keys() == o_tensors.keys()
    for name in t_tensors:
        assert torch.equal(t_tensors[name], o_tensors[name]), name
    for a, b in zip(t_stats, o_stats):
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert torch.equal(t_masks, o_masks) and torch.equal(t_resets, o_resets)
    assert int(t_resets[inputs["exploding_task"]]) == 2  # the updates reset, alike

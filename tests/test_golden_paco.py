"""Our PaCo update reproduces the official PaCo code's: its golden fixture replayed.

``tests/data/golden/paco.json`` holds what TToTMooN/paco-mtrl's ``PaCoMTSacAlgorithm``
on ALF (branch PaCo_ALF) computed from initial weights, a batch, noise and reset-mixing
draws that our code builds from seeds: ALF's own ``train_step``, ``calc_loss``,
``update_with_gradient`` and ``after_update``, driven by ``scripts/golden_paco.py`` (its
docstring: how to fetch ALF and regenerate, and every shim). The batch makes MT10's
task 2 explode (its rewards scaled by 20), so every update masks it out and resets its
w. Here our update runs from the same inputs, its reset mixes fed from the fixture.

The fixture holds ALF's update twice, in float32 as the code runs and in float64 (every
module, input and draw; ``float64_run``), and the float64 run is the reference. Our own
update in float64 from the same inputs agrees with it exactly, up to float64's rounding:
every loss term, maskout quantity and gradient norm of all ten updates within 1e-10
(measured: 5.6e-14), the resets alike, every parameter after the first and the tenth
within 1e-10 of its norm (measured: 2.5e-12); this runs in CI. Our float32 update, what
users run, is held to it at float32 tolerances: every loss term, each task's maskout
quantity, every optimiser's gradient norm, every parameter and the temperatures within
rtol 1e-5 after one update and 1e-4 after two (measured, on one thread and on two alike:
3.7e-7 for PaCo, 3.8e-7 for TaCo, the parameters a quarter of their tolerance), and the
ten as slow tests (``-m slow``: the scalars of every update within 1e-4, measured 9.6e-7
for PaCo and 4.7e-5 for TaCo; the tenth's temperatures).

Why the reference is ALF's float64 run, not its float32 one: PaCo's K parameter sets
start identical and each set's gradient is a w-weighted sum of the tasks' that cancels,
so thousands of elements have gradients near zero, where AdamTF's step
lr g / (|g| + 3.2e-6) turns a rounding of g into a fraction of a step. Measured on the
first update against ALF's float32 run, in the actor's first two layers: every element
that differs by more than 1e-8 has |g| below 1e-3 (the 6 of the first layer with
|g| < 1e-6 by up to half a step, 1.6e-4), while the 798,000 with |g| above 1e-3 agree
within 7.5e-9. ALF's own
float32 update so misses its float64 update by 6.7e-4 within ten updates and its
parameters after one by 1.6 times the tolerance, where ours stays within both
(``test_alfs_own_float32_update_is_no_reference``). After ten float32 updates the
parameters are left to the float64 comparison: there TaCo's sums miss by 3.9e-4 of
their norm, the same amplification.

TaCo (``tests/data/golden/taco.json``, same script): no official TaCo code is public and
the paper's TaCo is PaCo trained under a task distribution P, so its fixture is the PaCo
code's update on the batch our replay samples under TaCo's P (13 chunks of 98: pick-
place, drawer-open and peg-insert-side 196 samples each, the others 98; pick-place the
exploding task), from our taco agent (PaCo's weights: the same card values and seed).
ALF weighs every sample alike (the mean over all [T, B] entries, masked ones counted,
alf/algorithms/algorithm.py:1004-1010) and thresholds each task's mean over its own
samples (paco_mtsac.py:965-975); ours averages equal-sized chunks, so the same. Every
check above runs on it at the same tolerances, for the same reasons (measured, on one
thread and on two alike, as given above). That the uneven counts are what it checks:
each task weighed to one task's share misses the first update's gradient norms by more
than 100 times their tolerance. TaCo-online's update is TaCo's at the same P (neither
class defines any of the update, their cards set PaCo's values): shown bit for bit from
the same weights on TaCo's batch.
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

pytestmark = shared.ON_FIXTURE_KERNELS  # on the kernels its fixture was built on

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "tests" / "data" / "golden"
METHODS = ("paco", "taco")  # each one's fixture: the PaCo code's update on its batch
RTOL = {1: 1e-5, 10: 1e-4}
PARAM_TOL = {1: (1e-5, 1e-6), 10: (1e-4, 1e-5)}
ALL_LOSSES = ("critic", "dqda", "neg_entropy", "alpha")
FLOAT64_RTOL = 1e-10  # our float64 update against ALF's: float64's rounding, amplified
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


@contextmanager
def default_dtype(dtype: torch.dtype) -> Iterator[None]:
    before = torch.get_default_dtype()
    torch.set_default_dtype(dtype)
    try:
        yield
    finally:
        torch.set_default_dtype(before)


def in_float64(agent: PaCo, batch, noise, draws):
    """The agent's tensors (its optimisers' too: they hold the same Parameters), the batch,
    the noise and the reset draws, made in float32 from the seeds, in float64."""
    agent.nets.double()
    floating = {field.name: getattr(batch, field.name).double()
                for field in dataclasses.fields(batch)
                if torch.is_tensor(getattr(batch, field.name))
                and getattr(batch, field.name).is_floating_point()}
    return (dataclasses.replace(batch, **floating),
            noise.double(), draws.double())


def replay(fixture: dict, updates: int, patch=None, float64: bool = False, **changes):
    """Our agent, batch, noise and reset draws as the fixture's inputs say; then our
    updates, with what each computed as ALF reports it, and every parameter after
    (``patch(agent)``, if given, first: a test's change to the update). ``float64``:
    the same inputs in float64 and every tensor the update makes too, as the fixture's
    ``float64_run`` has ALF's."""
    with default_dtype(torch.float32):
        return _replay(fixture, updates, patch, float64, **changes)


def _replay(fixture: dict, updates: int, patch, float64: bool, **changes):
    gp, inputs = script(), fixture["inputs"]
    assert updates <= inputs["updates"]
    agent = golden.golden_agent(inputs["method"], inputs["weight_seed"], **changes)
    if patch is not None:
        patch(agent)
    batch = gp.paco_batch(agent, inputs["batch_seed"])
    noise = golden.golden_noise(batch, inputs["updates"], inputs["noise_seed"])
    draws = gp.reset_draws(agent, inputs["updates"], inputs["reset_seed"])
    if float64:
        batch, noise, draws = in_float64(agent, batch, noise, draws)
        torch.set_default_dtype(torch.float64)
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


@pytest.fixture(scope="module")
def replayed64(fixture):
    """Our update in float64, every update of the fixture (13 s for PaCo's ten)."""
    return replay(fixture, fixture["inputs"]["updates"], float64=True)


def exact(fixture: dict) -> dict:
    """ALF's update in float64, the reference every comparison is to: ALF's own float32
    run (the fixture's top level) carries float32's rounding of this update, which PaCo's
    AdamTF steps amplify (the module docstring)."""
    return fixture["float64_run"]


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
    for update, (theirs, mine) in enumerate(zip(exact(fixture)["updates"], ours), 1):
        assert mine["exploding"] == theirs["exploding"], f"update {update}"
    assert any(exact(fixture)["updates"][0]["exploding"]), "the fixture exercises no reset"
    assert [u["exploding"] for u in fixture["updates"]] == [
        u["exploding"] for u in exact(fixture)["updates"]], "ALF's two runs reset alike"


def test_the_first_updates_mask_and_reset_the_tasks_alf_does(fixture, replayed):
    _same_resets(fixture, replayed[2])


@pytest.mark.slow  # ten updates of PaCo: the CI suite keeps its minutes for the two
def test_every_update_masks_and_resets_the_tasks_alf_does(fixture, replayed_ten):
    _same_resets(fixture, replayed_ten[2])
    assert len(replayed_ten[2]) == 10


@pytest.mark.parametrize("update", range(1, FULL_UPDATES + 1))
def test_losses_and_gradient_norms_match_the_official_update(fixture, replayed, update):
    _, _, ours, _ = replayed
    _scalars_match(exact(fixture)["updates"][update - 1], ours[update - 1], update)


@pytest.mark.slow
def test_every_updates_losses_and_gradient_norms_match_the_official_update(fixture,
                                                                          replayed_ten):
    _, _, ours, _ = replayed_ten
    for update in range(1, 11):
        _scalars_match(exact(fixture)["updates"][update - 1], ours[update - 1], update)


def _scalars_match(theirs: dict, mine: dict, update: int, rtol: float | None = None) -> None:
    if rtol is None:
        rtol = RTOL[1 if update == 1 else 10]
    for key in ALL_LOSSES:
        _close(mine["losses"][key], theirs["losses"][key], rtol, f"update {update}: {key}")
    for task, (a, b) in enumerate(zip(mine["task_loss"], theirs["task_loss"])):
        _close(a, b, rtol, f"update {update}: task {task}'s maskout quantity")
    for key, value in theirs["grad_norms"].items():
        _close(mine["grad_norms"][key], value, rtol, f"update {update}: {key} grad norm")


def test_parameters_match_the_official_update(fixture, replayed):
    _, _, _, after = replayed
    rtol, atol = PARAM_TOL[1]
    # the temperatures: their own test below, at the losses' tolerance
    shared.assert_params_match(exact(fixture)["after"]["1"], after["1"], rtol, atol,
                               temperatures=False)


def test_temperatures_match_the_official_update(fixture, replayed):
    assert replayed[3]["1"]["temperatures"] == pytest.approx(
        exact(fixture)["after"]["1"]["temperatures"], rel=RTOL[1])


@pytest.mark.slow
def test_the_tenth_temperatures_match_the_official_update(fixture, replayed_ten):
    assert replayed_ten[3]["10"]["temperatures"] == pytest.approx(
        exact(fixture)["after"]["10"]["temperatures"], rel=RTOL[10])


# -- float64: the same update, exactly --------------------------------------------------
def test_every_float64_update_is_alfs_float64_update(fixture, replayed64):
    """Our update and ALF's, both in float64 from the same inputs: every loss term, each
    task's maskout quantity, every optimiser's gradient norm, the resets of all ten
    updates, and every parameter and temperature after the first and the tenth agree
    within FLOAT64_RTOL (measured: 5.6e-14 for the scalars, 2.5e-12 of a tensor's norm
    for its parameters)."""
    _, _, ours, after = replayed64
    reference = exact(fixture)
    _same_resets(fixture, ours)
    for update in range(1, 11):
        _scalars_match(reference["updates"][update - 1], ours[update - 1], update,
                       rtol=FLOAT64_RTOL)
    for step in ("1", "10"):
        shared.assert_params_match(reference["after"][step], after[step], FLOAT64_RTOL,
                                   0.0)


def test_alfs_own_float32_update_is_no_reference(fixture):
    """Why the float32 comparisons are to ALF's float64 run, not to its float32 one: ALF's
    own float32 update misses its float64 update by more than the ten-update tolerance
    (PaCo's fixture: 6.7e-4, TaCo's 3.1e-4, the ninth update) and its parameters after
    the first by more than the one-update tolerance (1.6 and 2.0 times it), where ours
    stays within both (measured: 9.6e-7 and 4.7e-5 over the ten updates, a quarter of
    the tolerance after the first)."""
    reference = exact(fixture)
    worst = max(abs(run[kind][key] / value - 1.0)
                for run, ref in zip(fixture["updates"], reference["updates"])
                for kind in ("losses", "grad_norms") for key, value in ref[kind].items()
                if key != "total" and value)
    assert worst > RTOL[10]
    rtol, atol = PARAM_TOL[1]
    with pytest.raises(AssertionError):
        shared.assert_params_match(reference["after"]["1"], fixture["after"]["1"], rtol,
                                   atol, temperatures=False)


@pytest.mark.parametrize("fixture", ["paco"], indirect=True)  # TaCo's values are PaCo's
@pytest.mark.parametrize("value,old", [("critic_loss_weight", 1.0),
                                       ("actor_loss_states", "current"),
                                       ("w_reset", "dirichlet_present"),
                                       ("adam", "torch")])
def test_the_fixture_tells_each_official_value_apart(fixture, value, old):
    """Each card value that selects the code's behaviour, set back to ours before issue
    34, misses the first official update by far more than its tolerance."""
    _, _, ours, after = replay(fixture, 1, **{value: old})
    theirs = exact(fixture)["updates"][0]
    rtol, atol = PARAM_TOL[1]
    # each miss as a multiple of the tolerance it would be held to
    misses = [abs(ours[0]["losses"][k] - v) / (rtol * abs(v))
              for k, v in theirs["losses"].items() if k in ALL_LOSSES and v]
    misses += [abs(ours[0]["grad_norms"][k] - v) / (rtol * v)
               for k, v in theirs["grad_norms"].items()]
    for name, summary in exact(fixture)["after"]["1"]["params"].items():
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
    theirs = exact(fixture)["updates"][0]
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

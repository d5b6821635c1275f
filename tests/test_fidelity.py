"""Values the reference cards take from their official codes, checked where they are a
mechanism: the policy's log-std transform and bounds, and the temperature's bounds."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from test_accelerator import MT3, filled_replay

from taco_bench.loop.batch_layout import make_layout
from taco_bench.methods.registry import available_methods, get_method
from taco_bench.methods.sac import SACAgent, bounded_log_std
from taco_bench.runner.agents import build_agent, task_spec

# Each reference card's log-std as its code has it: (transform, min, max).
LOG_STD = {
    "paco": ("clamp", -10.0, 2.0),  # PaCo code: clipped_exp(-10, 2)
    "taco": ("clamp", -10.0, 2.0),
    "taco-online": ("clamp", -10.0, 2.0),
    "soft-module": ("clamp", -20.0, 2.0),  # Soft-Module continuous_policy.py
    "moore": ("clamp", -10.0, 2.0),  # MOORE's MT10 run script
    **{name: ("tanh", -20.0, 2.0)  # mtrl metaworld_actor.yaml, tanh-rescaled
       for name in ("sac", "mtsac", "mhsac", "anil", "film", "pcgrad", "care")},
}


def sac_cards():
    for name, entry in sorted(available_methods().items()):
        if issubclass(entry.load(), SACAgent):
            yield name, entry.card()


def test_every_sac_card_states_its_log_std():
    assert {name for name, _ in sac_cards()} == set(LOG_STD)
    for name, card in sac_cards():
        config = card.config
        assert (config.log_std_transform, config.log_std_min, config.log_std_max) == LOG_STD[
            name], name


@pytest.mark.parametrize("transform", ["tanh", "clamp"])
def test_each_transform_keeps_the_log_std_within_its_bounds(transform):
    config = get_method("mtsac").card().with_config(
        {"log_std_transform": transform, "log_std_min": -20.0, "log_std_max": 2.0}, "t").config
    raw = torch.linspace(-100, 100, 2001)
    out = bounded_log_std(raw, config)
    assert out.min() >= -20.0 and out.max() <= 2.0
    assert out.min() == -20.0 and out.max() == 2.0  # both bounds are reached
    zero = bounded_log_std(torch.zeros(1), config).item()
    assert zero == (0.0 if transform == "clamp" else -9.0)  # a clamp passes 0 through


@pytest.mark.parametrize("name", sorted(LOG_STD))
def test_a_fresh_policys_std_is_its_codes(name):
    """A fresh actor's raw log-std is near 0: std about 1 where the code clamps, about
    exp(mid-range) where it rescales a tanh (mtrl's [-20, 2]: 1.2e-4)."""
    card = get_method(name).card()
    spec = task_spec(MT3[:1] if name == "sac" else MT3)
    agent = build_agent(card, spec, torch.device("cpu"), 0)
    obs = torch.from_numpy(np.random.default_rng(0).normal(size=(spec.num_tasks, 64, 39))
                           ).float()
    with torch.no_grad():
        _, log_std = agent.policy(obs, agent.context(torch.arange(spec.num_tasks)))
    transform, lo, hi = LOG_STD[name]
    middle = 0.0 if transform == "clamp" else (lo + hi) / 2
    # Within 3: mtrl's Xavier-uniform start (init_scheme, issue 34) spreads a fresh raw
    # output wider than torch's default (medians -7.5 to -11.0 over 8 seeds, mtsac), and
    # 3 still tells the two transforms' middles (0 and -9) apart.
    assert abs(log_std.median().item() - middle) < 3.0, log_std.median()


def paco_agent(seed: int = 0):
    card = get_method("paco").card().with_config(
        {"batch_size": 24, "hidden_sizes": [16, 16], "replay_capacity": 200}, "t")
    return card, build_agent(card, task_spec(MT3), torch.device("cpu"), seed)


def test_paco_bounds_log_alpha_as_its_code_does():
    card, agent = paco_agent()
    assert (card.config.log_alpha_min, card.config.log_alpha_max) == (-10.0, 0.0)
    assert card.config.alpha_lr == 1e-4
    replay = filled_replay(3, "host")
    layout = make_layout(np.ones(3), card.config.batch_size)
    with torch.no_grad():  # one task above the ceiling, one below the floor
        agent.log_alpha.copy_(torch.tensor([1.0, -20.0, -1.0]))
    agent.update(replay.sample(layout))
    after = agent.log_alpha.detach()
    assert after[0] <= 0.0  # the parameter is clamped after the step
    assert after[1] < -10.0  # the floor is where it is read, not on the parameter
    assert min(agent.temperatures()) == pytest.approx(math.exp(-10.0))
    assert after[2] < 0.0 and after[2] != -1.0  # within bounds it learns as before


def test_a_stacked_update_bounds_every_seeds_log_alpha():
    card, lone = paco_agent(0)
    _, other = paco_agent(1)
    learner = type(lone).stack([lone, other])
    replays = [filled_replay(3, "host") for _ in range(2)]
    layout = make_layout(np.ones(3), card.config.batch_size)
    with torch.no_grad():
        lone.log_alpha.copy_(torch.tensor([1.0, 0.5, -1.0]))
        other.log_alpha.copy_(torch.tensor([2.0, -1.0, 0.0]))
    learner.update([replay.sample(layout) for replay in replays], [True, True])
    for agent in (lone, other):
        assert float(agent.log_alpha.detach().max()) <= 0.0


# -- PaCo's loss maskout on the PaCo code's quantity ------------------------------------
def hand_batch(seed: int = 0):
    from test_compositional import batch

    return batch(seed)


def paco_code_task_losses(agent, data, noise) -> torch.Tensor:
    """[T] the PaCo code's total loss per task, assembled here from its formula (the
    PaCo method's docstring): per sample 0.5 (delta_1^2 + delta_2^2) + 0.5 ||dQ_min/da||^2
    + alpha log pi + log alpha (-log pi - H), averaged over each task's samples."""
    tasks = data.chunk_task
    log_alpha = agent.log_alpha.detach().clamp_min(-10.0)[tasks].unsqueeze(1)  # [C, 1]
    alpha = log_alpha.exp()
    actor_ctx, critic_ctx = agent.context(tasks, "actor"), agent.context(tasks, "critic")
    target_ctx = agent.context(tasks, "target")
    with torch.no_grad():
        next_action, next_logp = agent.squashed_sample(*agent.policy(data.next_obs, actor_ctx),
                                                       noise[0])
        target_q = torch.min(*agent.q_values(agent.targets, data.next_obs, next_action,
                                             target_ctx))
        target = data.reward + agent.config.discount * (target_q - alpha * next_logp)
        q1, q2 = agent.q_values(agent.critics, data.obs, data.action, critic_ctx)
        critic = 0.5 * ((q1 - target) ** 2 + (q2 - target) ** 2)
        action, logp = agent.squashed_sample(*agent.policy(data.obs, actor_ctx), noise[1])
    action = action.clone().requires_grad_(True)
    q_min = torch.min(*agent.q_values(agent.critics, data.obs, action, critic_ctx))
    (dqda,) = torch.autograd.grad(q_min.sum(), action)
    actor = 0.5 * dqda.pow(2).sum(-1) + alpha * logp
    temperature = log_alpha * (-logp - agent.target_entropy)
    per_sample = (critic + actor + temperature).detach()  # [C, c]
    return per_sample.mean(1)  # one chunk per task here


def test_paco_thresholds_the_paco_codes_total_loss():
    from test_compositional import CONFIG, SPEC

    from taco_bench.methods.paco import PaCo

    agent = PaCo(CONFIG.__class__(**{**CONFIG.__dict__, "log_alpha_min": -10.0}), SPEC,
                 torch.device("cpu"), 0)
    data = hand_batch()
    noise = torch.randn(2, 3, 8, 4, generator=torch.Generator().manual_seed(1))
    got, present = agent.task_losses(data, agent.losses(data, noise))
    assert present.all()
    torch.testing.assert_close(got, paco_code_task_losses(agent, data, noise), rtol=1e-4,
                               atol=1e-4)


def test_a_large_q_is_decided_as_the_paco_code_decides_it():
    """Critics at Q ~ -4000 (a bias): TD errors of about 40, so the PaCo code's total is
    0.5 x 2 x 1600 plus small terms, under 3e3, while the sum of the losses we train on
    adds -Q = +4000 to it and lies far above: the code does not mask, nor do we."""
    from test_compositional import CONFIG, SPEC

    from taco_bench.methods.paco import PaCo

    agent = PaCo(CONFIG, SPEC, torch.device("cpu"), 0)
    with torch.no_grad():  # convex w: every task's composed output bias is Phi's, -4000
        agent.w.copy_(agent.w.abs() / agent.w.abs().sum(1, keepdim=True))
        for critic in (*agent.critics, *agent.targets):
            critic.layers[-1].phi_bias.fill_(-4000.0)
    data = hand_batch()
    noise = torch.randn(2, 3, 8, 4, generator=torch.Generator().manual_seed(1))
    losses = agent.losses(data, noise)
    trained_sum = (losses["critic"] + losses["actor"] + losses["alpha"]).detach()
    code_total = paco_code_task_losses(agent, data, noise)
    assert bool((trained_sum > 3e3).all()) and bool((code_total < 3e3).all())  # the premise
    exploding, _ = agent.exploding_tasks(data, losses)
    assert not exploding.any()
    agent.update(data)
    assert agent.maskouts.tolist() == [0, 0, 0]


def test_the_temperature_loss_differentiates_what_its_card_says():
    """mtrl's loss alpha (-log pi - H) and SAC's -log alpha (log pi + H) push log alpha the
    same way; mtrl's gradient is alpha times the other's."""
    from test_compositional import batch

    grads = {}
    for form in ("log_alpha", "alpha"):
        card = get_method("mtsac").card().with_config(
            {"batch_size": 24, "hidden_sizes": [16, 16], "temperature_loss": form,
             "init_temperature": 0.5}, "t")
        agent = build_agent(card, task_spec(MT3), torch.device("cpu"), 0)
        noise = torch.randn(2, 3, 8, 4, generator=torch.Generator().manual_seed(1))
        losses = agent.losses(batch(), noise)
        losses["alpha"].sum().backward()
        grads[form] = agent.log_alpha.grad.clone()
    assert {get_method(n).card().config.temperature_loss for n in ("mtsac", "film", "care")
            } == {"alpha"}
    assert get_method("paco").card().config.temperature_loss == "log_alpha"
    torch.testing.assert_close(grads["alpha"], 0.5 * grads["log_alpha"])


def test_soft_modules_gradients_are_clipped_per_network_as_its_code_clips_them():
    from taco_bench.methods.clipping import clip_grad_norms

    assert get_method("soft-module").card().config.max_grad_norm == 1.0
    big = torch.nn.Parameter(torch.zeros(3))
    big.grad = torch.tensor([30.0, 40.0, 0.0])  # norm 50
    small = torch.nn.Parameter(torch.zeros(2))
    small.grad = torch.tensor([0.3, 0.4])  # norm 0.5: left alone
    clip_grad_norms([[big], [small]], 1.0)
    torch.testing.assert_close(big.grad, torch.tensor([0.6, 0.8, 0.0]))
    torch.testing.assert_close(small.grad, torch.tensor([0.3, 0.4]))
    stacked = torch.nn.Parameter(torch.zeros(2, 2))  # two seeds: each its own norm
    stacked.grad = torch.tensor([[3.0, 4.0], [0.06, 0.08]])
    clip_grad_norms([[stacked]], 1.0, per_seed=True)
    torch.testing.assert_close(stacked.grad, torch.tensor([[0.6, 0.8], [0.06, 0.08]]))


def test_a_clipped_update_keeps_each_networks_gradient_within_the_bound():
    card = get_method("mtsac").card().with_config(
        {"batch_size": 24, "hidden_sizes": [16, 16], "max_grad_norm": 1e-3}, "t")
    agent = build_agent(card, task_spec(MT3), torch.device("cpu"), 0)
    replay = filled_replay(3, "host")
    layout = make_layout(np.ones(3), card.config.batch_size)
    agent.update(replay.sample(layout))
    for network in (agent.actor, *agent.critics):
        norm = torch.sqrt(sum(p.grad.pow(2).sum() for p in network.parameters()))
        assert float(norm) <= 1e-3 * (1 + 1e-4)

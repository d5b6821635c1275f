"""The shared SAC core: its pieces checked against independent references."""

from __future__ import annotations

import math

import pytest
import torch
from torch.distributions import Normal, TanhTransform, TransformedDistribution

from taco_bench.methods.base import Batch, TaskSpec
from taco_bench.methods.mhsac import MultiHeadSAC
from taco_bench.methods.mtsac import MTSAC
from taco_bench.methods.sac import SACAgent, SACConfig
from taco_bench.methods.sac_scratch import SACScratch
from taco_bench.nn.layers import TaskContext

SMALL = SACConfig(batch_size=24, hidden_sizes=(16, 16), replay_capacity=100)
SPEC = TaskSpec(39, 4, ("a", "b", "c"))


def make_batch(chunks=3, size=8, seed=0, terminated=0.0):
    g = torch.Generator().manual_seed(seed)
    return Batch(
        obs=torch.randn(chunks, size, 39, generator=g),
        action=torch.rand(chunks, size, 4, generator=g) * 2 - 1,
        reward=torch.rand(chunks, size, generator=g),
        next_obs=torch.randn(chunks, size, 39, generator=g),
        terminated=torch.full((chunks, size), terminated),
        chunk_task=torch.arange(chunks) % 3,
        chunk_valid=torch.ones(chunks),
    )


def test_squashed_log_prob_matches_torch_distributions():
    mean, log_std = torch.randn(50, 4), torch.rand(50, 4) - 1.5
    noise = torch.randn(50, 4)
    action, logp = SACAgent.squashed_sample(mean, log_std, noise)
    reference = TransformedDistribution(Normal(mean, log_std.exp()), [TanhTransform()])
    torch.testing.assert_close(action, torch.tanh(mean + log_std.exp() * noise))
    torch.testing.assert_close(logp, reference.log_prob(action.clamp(-0.999999, 0.999999))
                               .sum(-1), rtol=1e-3, atol=1e-3)


def test_log_std_is_bounded():
    agent = SACScratch(SMALL, SPEC, torch.device("cpu"), 0)
    for layer in agent.actor.layers:
        layer.bias.data.fill_(1e4)  # drive the raw log-std output far up
    _, log_std = agent.policy(torch.randn(2, 3, 39), TaskContext(torch.zeros(2, dtype=torch.long)))
    assert log_std.max() <= SMALL.log_std_max + 1e-6
    for layer in agent.actor.layers:
        layer.bias.data.fill_(-1e4)
    _, log_std = agent.policy(torch.randn(2, 3, 39), TaskContext(torch.zeros(2, dtype=torch.long)))
    assert log_std.min() >= SMALL.log_std_min - 1e-6


def test_deterministic_action_is_tanh_of_the_mean():
    agent = MTSAC(SMALL, SPEC, torch.device("cpu"), 0)
    obs, tasks = torch.randn(5, 39), torch.tensor([0, 1, 2, 0, 1])
    mean, _ = agent.policy(obs.unsqueeze(1), agent.context(tasks, "actor"))
    torch.testing.assert_close(agent.act(obs, tasks, deterministic=True), torch.tanh(mean[:, 0]))
    assert not torch.equal(agent.act(obs, tasks, False), agent.act(obs, tasks, False))


def test_terminal_cuts_the_bootstrap_and_truncation_does_not():
    agent = SACScratch(SMALL, SPEC, torch.device("cpu"), 0)
    noise = torch.zeros(2, 3, 8, 4)
    for layer in agent.targets[0].layers + agent.targets[1].layers:
        layer.weight.data.zero_()
        layer.bias.data.fill_(0.0)
    agent.targets[0].layers[-1].bias.data.fill_(5.0)
    agent.targets[1].layers[-1].bias.data.fill_(5.0)
    agent.log_alpha.data.fill_(-30.0)  # entropy term ~ 0
    # q1 - target for terminated (target = r) vs continuing (target = r + 0.99 * 5)
    ends = agent.losses(make_batch(terminated=1.0), noise)["critic"]
    goes_on = agent.losses(make_batch(terminated=0.0), noise)["critic"]
    assert not torch.allclose(ends, goes_on)
    batch = make_batch(terminated=1.0)
    ctx = agent.context(batch.chunk_task, "critic")
    q1, q2 = agent.q_values(agent.critics, batch.obs, batch.action, ctx)
    expected = ((q1 - batch.reward) ** 2 + (q2 - batch.reward) ** 2).mean(1)
    torch.testing.assert_close(ends, expected)


def test_each_loss_reaches_only_its_own_parameters():
    agent = MultiHeadSAC(SMALL, SPEC, torch.device("cpu"), 0)
    batch, noise = make_batch(), torch.randn(2, 3, 8, 4)
    losses = agent.losses(batch, noise)
    losses["actor"].sum().backward()
    assert all(p.grad is None for p in agent.critics.parameters())
    assert any(p.grad is not None for p in agent.actor.parameters())
    assert agent.log_alpha.grad is None
    agent.actor.zero_grad(set_to_none=True)
    losses = agent.losses(batch, noise)
    losses["critic"].sum().backward()
    assert all(p.grad is None for p in agent.actor.parameters())
    losses = agent.losses(batch, noise)
    agent.critics.zero_grad(set_to_none=True)
    losses["alpha"].sum().backward()
    assert agent.log_alpha.grad is not None
    assert all(p.grad is None for p in agent.actor.parameters())


def test_temperature_is_per_task_and_moves_only_for_tasks_in_the_batch():
    agent = MTSAC(SMALL, SPEC, torch.device("cpu"), 0)
    batch = make_batch()
    batch.chunk_task = torch.tensor([0, 0, 2])
    before = agent.log_alpha.detach().clone()
    agent.update(batch)
    after = agent.log_alpha.detach()
    assert after[0] != before[0] and after[2] != before[2]
    assert after[1] == before[1]
    assert len(agent.temperatures()) == 3


def test_filler_chunks_do_not_train():
    agent = SACScratch(SMALL, SPEC, torch.device("cpu"), 0)
    batch = make_batch()
    batch.chunk_valid = torch.zeros(3)
    before = [p.detach().clone() for p in agent.critics.parameters()]
    agent.update(batch)
    assert all(torch.equal(a, b) for a, b in zip(before, agent.critics.parameters()))


def test_target_critics_follow_by_polyak():
    agent = SACScratch(SMALL, SPEC, torch.device("cpu"), 0)
    online = [p.detach().clone() for p in agent.critics.parameters()]
    target = [p.detach().clone() for p in agent.targets.parameters()]
    agent.soft_update_targets()
    for o, t, new in zip(online, target, agent.targets.parameters()):
        torch.testing.assert_close(new, t + SMALL.tau * (o - t))


def test_state_dict_round_trip_restores_behaviour():
    first = MTSAC(SMALL, SPEC, torch.device("cpu"), 0)
    first.update(make_batch())
    second = MTSAC(SMALL, SPEC, torch.device("cpu"), 1)
    second.load_state_dict(first.state_dict())
    batch = make_batch(seed=3)
    a, b = first.update(batch), second.update(batch)
    for key in a:
        torch.testing.assert_close(a[key], b[key])


@pytest.mark.parametrize("cls", [SACScratch, MTSAC, MultiHeadSAC])
def test_target_entropy_is_minus_action_dim(cls):
    assert cls(SMALL, SPEC, torch.device("cpu"), 0).target_entropy == -4.0
    assert math.isclose(SMALL.discount, 0.99)


def test_the_sampling_stream_is_its_own_and_no_other_seeds_initialisation():
    """Issue 36: a method's noise comes from the seed plan (cards.seeding.sampling_seed),
    not ``seed + 1``, which was the initialisation stream of the next method seed."""
    from taco_bench.cards.seeding import sampling_seed

    seed = 7
    agent = MTSAC(SMALL, SPEC, torch.device("cpu"), seed)
    drawn = agent.noise(torch.Size([64]))
    ours = torch.randn(64, generator=torch.Generator().manual_seed(sampling_seed(seed)))
    torch.testing.assert_close(drawn, ours, rtol=0, atol=0)
    for other in (seed, seed + 1):  # neither its own nor the next seed's init stream
        assert not torch.equal(drawn, torch.randn(64, generator=torch.Generator().manual_seed(
            other)))
    assert not {sampling_seed(s) for s in range(1000)} & set(range(1001))  # no small seed

"""The Phi w algebra of compositional layers, and PaCo's maskout, w-reset and transfer."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from taco_bench.methods.base import Batch, TaskSpec, TransferSource
from taco_bench.methods.paco import PaCo, PaCoConfig, simplex_weights
from taco_bench.methods.taco import TaCo, TaCoOnline, TaCoOnlineConfig, group_probabilities
from taco_bench.nn.layers import (
    CompositionalLinear,
    MultiHeadLinear,
    OneHotInputLinear,
    TaskContext,
)

DOUBLE = torch.float64


def layer(in_dim=5, out_dim=3, k=4, seed=0):
    torch.manual_seed(seed)
    module = CompositionalLinear(in_dim, out_dim, k).to(DOUBLE)
    with torch.no_grad():  # distinct sets (they start identical, as in PaCo)
        module.phi_weight.normal_()
        module.phi_bias.normal_()
    return module


def forward(module, x, w, tasks=None):
    tasks = torch.zeros(w.shape[0], dtype=torch.long) if tasks is None else tasks
    return module(x, TaskContext(chunk_task=tasks, w=w))


seeds = st.integers(0, 2**16)


@settings(max_examples=30, deadline=None)
@given(seeds, st.floats(-3, 3), st.floats(-3, 3))
def test_composition_is_linear_in_w(seed, a, b):
    g = torch.Generator().manual_seed(seed)
    module = layer(seed=seed % 7)
    x = torch.randn(2, 6, 5, generator=g, dtype=DOUBLE)
    w1, w2 = torch.randn(2, 4, generator=g, dtype=DOUBLE), torch.randn(2, 4, generator=g,
                                                                          dtype=DOUBLE)
    combined = forward(module, x, a * w1 + b * w2)
    torch.testing.assert_close(combined, a * forward(module, x, w1) + b * forward(module, x, w2))


@settings(max_examples=20, deadline=None)
@given(seeds, st.integers(0, 3))
def test_one_hot_w_selects_one_parameter_set(seed, k):
    module = layer(seed=seed % 5)
    x = torch.randn(1, 7, 5, generator=torch.Generator().manual_seed(seed), dtype=DOUBLE)
    w = torch.zeros(1, 4, dtype=DOUBLE)
    w[0, k] = 1.0
    expected = x[0] @ module.phi_weight[k] + module.phi_bias[k]
    torch.testing.assert_close(forward(module, x, w)[0], expected)


@settings(max_examples=20, deadline=None)
@given(seeds, st.lists(st.integers(0, 2), min_size=1, max_size=6), st.integers(1, 5))
def test_grouped_forward_equals_per_sample_reference(seed, chunk_task, size):
    g = torch.Generator().manual_seed(seed)
    module = layer(seed=seed % 3)
    task_w = torch.randn(3, 4, generator=g, dtype=DOUBLE)
    tasks = torch.tensor(chunk_task)
    x = torch.randn(len(chunk_task), size, 5, generator=g, dtype=DOUBLE)
    grouped = forward(module, x, task_w[tasks], tasks)
    for c, t in enumerate(chunk_task):
        weight = sum(task_w[t, k] * module.phi_weight[k] for k in range(4))
        bias = sum(task_w[t, k] * module.phi_bias[k] for k in range(4))
        for i in range(size):
            torch.testing.assert_close(grouped[c, i], x[c, i] @ weight + bias)


def test_multi_head_and_one_hot_layers_match_their_definitions():
    torch.manual_seed(0)
    heads = MultiHeadLinear(5, 3, 4).to(DOUBLE)
    tasks = torch.tensor([2, 0, 3])
    x = torch.randn(3, 4, 5, dtype=DOUBLE)
    out = heads(x, TaskContext(tasks))
    for c, t in enumerate(tasks):
        torch.testing.assert_close(out[c], x[c] @ heads.weight[t] + heads.bias[t])
    one_hot = OneHotInputLinear(5, 3, 4).to(DOUBLE)
    out = one_hot(x, TaskContext(tasks))
    for c, t in enumerate(tasks):
        augmented = torch.cat([x[c], torch.eye(4, dtype=DOUBLE)[t].expand(4, 4)], dim=1)
        torch.testing.assert_close(out[c], augmented @ one_hot.weight + one_hot.bias)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.booleans(), min_size=2, max_size=10).filter(any), seeds)
def test_reset_weights_lie_on_the_simplex_of_valid_tasks(valid, seed):
    mask = torch.tensor(valid)
    beta = simplex_weights(mask, 7, torch.Generator().manual_seed(seed))
    assert torch.all(beta >= 0)
    torch.testing.assert_close(beta.sum(1), torch.ones(7))
    assert torch.all(beta[:, ~mask] == 0)


# -- PaCo agents -------------------------------------------------------------------------
CONFIG = PaCoConfig(batch_size=24, hidden_sizes=(16, 16), replay_capacity=100)
SPEC = TaskSpec(39, 4, ("a", "b", "c"))


def batch(seed=0, chunks=3, size=8):
    g = torch.Generator().manual_seed(seed)
    return Batch(obs=torch.randn(chunks, size, 39, generator=g),
                 action=torch.rand(chunks, size, 4, generator=g) * 2 - 1,
                 reward=torch.rand(chunks, size, generator=g),
                 next_obs=torch.randn(chunks, size, 39, generator=g),
                 terminated=torch.zeros(chunks, size), chunk_task=torch.arange(chunks),
                 chunk_valid=torch.ones(chunks))


def test_paco_starts_like_the_official_code():
    agent = PaCo(CONFIG, SPEC, torch.device("cpu"), 0)
    for module in (agent.actor, *agent.critics):
        for lay in module.layers:
            assert torch.equal(lay.phi_weight, lay.phi_weight[:1].expand_as(lay.phi_weight))
    assert agent.w.shape == (3, 5) and agent.critic_w is agent.w  # one shared W
    assert abs(float(agent.w.detach().std()) - 1.0) < 0.6


def test_an_exploding_task_is_masked_and_reset_and_the_others_train():
    agent = PaCo(CONFIG, SPEC, torch.device("cpu"), 0)
    data = batch()
    data.reward[1] = 1e4  # task b's critic loss explodes (>> 3e3)
    w_before = agent.w.detach().clone()
    phi_before = [p.detach().clone() for p in agent.actor.parameters()]
    agent.update(data)
    assert agent.maskouts.tolist() == [0, 1, 0]
    assert agent.resets.tolist() == [0, 1, 0]
    # b's new w is a convex combination of a's and c's w (as they are after the step,
    # when the reset runs), and of nothing else
    combo = agent.w.detach()[1]
    a, c = agent.w.detach()[0], agent.w.detach()[2]
    beta = torch.linalg.lstsq(torch.stack([a, c]).T, combo.unsqueeze(1)).solution.squeeze()
    torch.testing.assert_close(beta[0] * a + beta[1] * c, combo, atol=1e-5, rtol=1e-5)
    assert torch.all(beta >= -1e-6) and abs(float(beta.sum()) - 1.0) < 1e-5
    # a and c trained normally
    assert not torch.equal(agent.w.detach()[0], w_before[0])
    assert any(not torch.equal(p, q) for p, q in zip(agent.actor.parameters(), phi_before))
    # and training goes on
    stats = agent.update(batch(seed=1))
    assert torch.isfinite(stats["critic"])


def test_maskout_gradient_equals_the_masked_sum_of_task_losses():
    agent = PaCo(CONFIG, SPEC, torch.device("cpu"), 0)
    data = batch()
    data.reward[2] = 1e4
    noise = torch.randn(2, 3, 8, 4)
    first, _ = agent.loss_and_backward(data, noise)
    exploding, _ = agent.exploding_tasks(data, first)
    assert bool(exploding[2])
    masked = [p.grad.clone() for p in agent.actor.parameters()]
    for p in agent.actor.parameters():
        p.grad = None
    losses = agent.losses(data, noise)
    keep = (~exploding).double()
    ((losses["critic"] + losses["actor"] + losses["alpha"]) * keep).sum().div(3).backward()
    for got, expected in zip(masked, [p.grad for p in agent.actor.parameters()]):
        torch.testing.assert_close(got, expected)


def source_state():
    source = PaCo(CONFIG, SPEC, torch.device("cpu"), 0)
    for seed in range(3):
        source.update(batch(seed))
    return source, source.state_dict()


@pytest.mark.parametrize("mode", ["finetune", "fixed-phi"])
def test_transfer_copies_the_policys_phi_exactly_and_no_critic(mode):
    source, state = source_state()
    agent = PaCo.from_source(CONFIG, SPEC.with_task("d"), TransferSource(state, SPEC, mode),
                             torch.device("cpu"), 5)
    assert agent.spec.task_names == ("a", "b", "c", "d")
    for mine, theirs in zip(agent.actor.state_dict().values(), source.actor.state_dict().values()):
        assert torch.equal(mine, theirs)
    for mine, theirs in zip(agent.critics.parameters(), source.critics.parameters()):
        assert not torch.equal(mine, theirs)
    assert torch.equal(agent.w.detach()[:3], source.w.detach())
    new = agent.w.detach()[3]
    beta = torch.linalg.lstsq(source.w.detach().T, new.unsqueeze(1)).solution.squeeze()
    assert torch.all(beta >= -1e-5) and abs(float(beta.sum()) - 1.0) < 1e-4


def test_fixed_phi_leaves_phi_bit_identical():
    _, state = source_state()
    agent = PaCo.from_source(CONFIG, SPEC.with_task("d"), TransferSource(state, SPEC, "fixed-phi"),
                             torch.device("cpu"), 5)
    agent.end_exploration()
    phi = [p.detach().clone() for p in agent.actor.parameters()]
    w_new = agent.w.detach()[3].clone()
    for seed in range(4):
        data = batch(seed, chunks=1)
        data.chunk_task = torch.tensor([3])
        agent.update(data)
    assert all(torch.equal(a, b) for a, b in zip(phi, agent.actor.parameters()))
    assert not torch.equal(agent.w.detach()[3], w_new)  # only w_new (and the critic) learn


def test_exploration_stage_trains_only_the_critic_with_pi_explore():
    _, state = source_state()
    agent = PaCo.from_source(CONFIG, SPEC.with_task("d"), TransferSource(state, SPEC, "finetune"),
                             torch.device("cpu"), 5)
    actor = [p.detach().clone() for p in agent.actor.parameters()]
    w = agent.w.detach().clone()
    critic = [p.detach().clone() for p in agent.critics.parameters()]
    actions = agent.explore(np.zeros((2, 39)), np.array([3, 3]))
    assert actions.shape == (2, 4) and np.all(np.abs(actions) <= 1)
    data = batch(chunks=1)
    data.chunk_task = torch.tensor([3])
    agent.update(data)
    assert all(torch.equal(a, b) for a, b in zip(actor, agent.actor.parameters()))
    assert torch.equal(w, agent.w.detach())
    assert any(not torch.equal(a, b) for a, b in zip(critic, agent.critics.parameters()))
    agent.end_exploration()
    assert agent.explore(np.zeros((2, 39)), np.array([3, 3])) is None
    agent.update(data)
    assert any(not torch.equal(a, b) for a, b in zip(actor, agent.actor.parameters()))


def test_taco_distribution_doubles_the_three_hard_tasks():
    from taco_bench.cards.tasksets import load_task_set
    from taco_bench.methods.registry import get_method

    card = get_method("taco").card()
    spec = TaskSpec(39, 4, load_task_set("mt10").tasks)
    probs = dict(zip(spec.task_names, TaCo(card.config.__class__(
        **{**card.config.__dict__, "batch_size": 26, "hidden_sizes": (8,)}), spec,
        torch.device("cpu"), 0).initial_task_probs()))
    for task, p in probs.items():
        expected = 2 / 13 if task in ("pick-place", "peg-insert-side", "drawer-open") else 1 / 13
        assert p == pytest.approx(expected)


def test_group_probabilities_balance_groups():
    groups, probs = group_probabilities(np.array([0, 0, 1, -1, 1, 1]))
    assert groups == [[0, 1], [2, 4, 5], [3]]
    np.testing.assert_allclose(probs, [1 / 6, 1 / 6, 1 / 9, 1 / 3, 1 / 9, 1 / 9])
    assert probs.sum() == pytest.approx(1.0)


def test_taco_online_regroups_with_dbscan_on_theta():
    config = TaCoOnlineConfig(batch_size=24, hidden_sizes=(16, 16), replay_capacity=100,
                              regroup_interval=100)
    agent = TaCoOnline(config, SPEC, torch.device("cpu"), 0)
    with torch.no_grad():  # a and b nearly the same task, c far away
        agent.w[1] = agent.w[0] + 1e-3
        agent.w[2] = agent.w[0] + 10.0
        for lay in agent.actor.layers:
            lay.phi_weight.normal_()
    assert agent.propose_task_probs(50) is None
    probs, record = agent.propose_task_probs(100)
    assert record["groups"] == [["a", "b"], ["c"]]
    np.testing.assert_allclose(probs, [0.25, 0.25, 0.5])
    assert agent.propose_task_probs(150) is None and agent.next_regroup == 200


def test_the_method_says_where_its_w_is_and_plot_asks_it(tmp_path):
    """plot's PCA of w reads a run's checkpoint through its method's task_weights: TaCo
    inherits PaCo's, and a method without one is never opened (its file here is junk)."""
    from taco_bench import plot
    from taco_bench.store.checkpoint import save_checkpoint

    agent = PaCo(CONFIG, SPEC, torch.device("cpu"), 0)
    np.testing.assert_array_equal(PaCo.task_weights(agent.state_dict()),
                                  agent.w.detach().numpy())
    save_checkpoint(tmp_path / "checkpoint.pt", {"agent": agent.state_dict()})
    for method in ("paco", "taco", "taco-online"):
        np.testing.assert_array_equal(plot._w_of(method, tmp_path), agent.w.detach().numpy())
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "checkpoint.pt").write_bytes(b"not a checkpoint")
    assert plot._w_of("mtsac", tmp_path / "junk") is None
    assert plot._w_of("tests:not-installed", tmp_path) is None
    assert plot._w_of("paco", tmp_path / "junk" / "no-run") is None

"""The reference student files (solutions/) against hand-computed values of the graded contract."""

import copy

import numpy as np
import pytest
import torch

from conftest import make_transitions, random_batch
from offrl.networks import GaussianPolicy, ValueNet


# ------------------------------------------------------------------------------------ filtered BC
def test_trajectory_returns_by_hand(reference):
    rewards = np.array([1.0, 2.0, -1.0, 5.0, 0.5, 0.5])
    ends = np.array([0, 1, 0, 1, 0, 1], bool)
    assert reference.filtered_bc.trajectory_returns(rewards, ends).tolist() == [3.0, 4.0, 1.0]


def test_filter_top_trajectories_keeps_whole_episodes_in_order_with_earlier_tie(reference):
    # returns: ep0 = 3, ep1 = 5, ep2 = 5, ep3 = 1
    data = make_transitions([1, 2, 5, 2, 3, 1], ends=[1, 2, 4, 5])
    top = reference.filtered_bc.filter_top_trajectories
    assert top(data, 50).rewards.tolist() == [5, 2, 3]  # k = 2: ep1 and ep2
    assert top(data, 25).rewards.tolist() == [5]        # k = 1: tie 5 = 5, the earlier episode wins
    assert top(data, 1).rewards.tolist() == [5]         # k = max(1, ceil(0.04)) = 1
    assert top(data, 51).rewards.tolist() == [1, 2, 5, 2, 3]  # k = ceil(2.04) = 3, dataset order
    assert len(top(data, 100)) == len(data)


def test_bc_loss_is_mean_negative_log_likelihood(reference):
    torch.manual_seed(0)
    policy = GaussianPolicy(3, 2, hidden=16)
    obs, act = torch.randn(5, 3), torch.rand(5, 2) * 2 - 1
    dist = torch.distributions.Normal(policy.mean(obs), policy.std())
    expected = -dist.log_prob(act).sum(-1).mean()
    assert torch.allclose(reference.filtered_bc.bc_loss(policy, obs, act), expected, atol=1e-6)


# -------------------------------------------------------------------------------------------- AWR
def test_discounted_returns_to_go_by_hand_and_stop_at_episode_ends(reference):
    rewards = np.array([1.0, 1.0, 1.0, 2.0, 3.0])
    ends = np.array([0, 0, 1, 0, 1], bool)
    got = reference.awr.discounted_returns_to_go(rewards, ends, 0.5)
    assert np.allclose(got, [1 + 0.5 + 0.25, 1 + 0.5, 1, 2 + 1.5, 3])
    assert np.allclose(reference.awr.discounted_returns_to_go(rewards, ends, 0.0), rewards)


def test_value_mse_loss_by_hand(reference):
    value = ValueNet(2, hidden=8)
    obs = torch.zeros(3, 2)
    v0 = value(obs)[0].item()
    returns = torch.tensor([v0 + 1.0, v0 - 2.0, v0])
    assert reference.awr.value_mse_loss(value, obs, returns).item() == pytest.approx(5.0 / 3, rel=1e-5)


def test_awr_weights_divide_by_temperature_clip_and_detach(reference):
    adv = torch.tensor([0.0, 1.0, -1.0, 10.0], requires_grad=True)
    w = reference.awr.awr_weights(adv, temperature=0.5, max_weight=100.0)
    assert torch.allclose(w, torch.tensor([1.0, np.exp(2.0), np.exp(-2.0), 100.0], dtype=torch.float32), rtol=1e-6)
    assert not w.requires_grad


def test_weighted_bc_loss_by_hand(reference):
    torch.manual_seed(1)
    policy = GaussianPolicy(3, 2, hidden=16)
    obs, act = torch.randn(4, 3), torch.rand(4, 2) * 2 - 1
    w = torch.tensor([0.0, 1.0, 2.0, 3.0])
    expected = -(w * policy.log_prob(obs, act)).mean()
    assert torch.allclose(reference.awr.weighted_bc_loss(policy, obs, act, w), expected)
    loss = reference.awr.weighted_bc_loss(policy, obs, act, torch.ones(4))
    assert torch.allclose(loss, reference.filtered_bc.bc_loss(policy, obs, act))


# -------------------------------------------------------------------------------------------- IQL
def test_expectile_loss_by_hand(reference):
    loss = reference.iql.expectile_loss(torch.tensor([1.0, -1.0, 2.0, 0.0]), 0.9)
    assert torch.allclose(loss, torch.tensor([0.9, 0.1, 3.6, 0.0]))
    u = torch.randn(7, 3)
    assert torch.allclose(reference.iql.expectile_loss(u, 0.5), 0.5 * u ** 2)


def test_iql_value_loss_is_mean_expectile_of_target_minus_v(reference):
    v = torch.tensor([0.0, 0.0], requires_grad=True)
    loss = reference.iql.iql_value_loss(v, torch.tensor([1.0, -1.0]), 0.7)
    assert loss.item() == pytest.approx((0.7 + 0.3) / 2)
    loss.backward()
    assert torch.allclose(v.grad, torch.tensor([-0.7, 0.3]))


def test_iql_q_target_stops_only_at_terminals_and_carries_no_gradient(reference):
    next_v = torch.tensor([10.0, 10.0], requires_grad=True)
    y = reference.iql.iql_q_target(torch.tensor([-1.0, 0.0]), torch.tensor([0.0, 1.0]), next_v, 0.9)
    assert torch.allclose(y, torch.tensor([8.0, 0.0])) and not y.requires_grad
    y_bool = reference.iql.iql_q_target(torch.tensor([-1.0, 0.0]), torch.tensor([False, True]), next_v, 0.9)
    assert torch.allclose(y_bool, y)


def test_iql_q_loss_sums_two_means(reference):
    q1, q2, y = torch.tensor([1.0, 2.0]), torch.tensor([0.0, 0.0]), torch.tensor([0.0, 1.0])
    assert reference.iql.iql_q_loss(q1, q2, y).item() == pytest.approx((1 + 1) / 2 + (0 + 1) / 2)


def test_soft_update_is_polyak_in_place(reference):
    target, source = torch.nn.Linear(2, 2), torch.nn.Linear(2, 2)
    before = [p.clone() for p in target.parameters()]
    weight_object = target.weight
    reference.iql.soft_update(target, source, 0.25)
    for old, new, src in zip(before, target.parameters(), source.parameters()):
        assert torch.allclose(new, 0.75 * old + 0.25 * src)
    assert target.weight is weight_object


def test_iql_update_follows_the_official_order(reference):
    """Rebuild one update by hand from the same start: V step, actor with V_new, Q with V_new(s'), targets."""
    torch.manual_seed(0)
    cfg = reference.iql.IQLConfig(hidden=32, tau=0.1)
    agent = reference.iql.IQL(4, 2, cfg)
    manual = copy.deepcopy(agent)
    batch = random_batch()
    metrics = agent.update(batch)

    s, a, r, s2, d = batch.observations, batch.actions, batch.rewards, batch.next_observations, batch.terminals
    with torch.no_grad():
        target_q = torch.min(*manual.q_target(s, a))
    v_loss = (torch.abs(cfg.expectile - (target_q - manual.value(s) < 0).float())
              * (target_q - manual.value(s)) ** 2).mean()
    manual.value_optimizer.zero_grad(); v_loss.backward(); manual.value_optimizer.step()
    with torch.no_grad():
        w = torch.exp((target_q - manual.value(s)) / cfg.temperature).clamp(max=cfg.max_weight)
    pi_loss = -(w * manual.policy.log_prob(s, a)).mean()
    manual.policy_optimizer.zero_grad(); pi_loss.backward(); manual.policy_optimizer.step()
    with torch.no_grad():
        y = r + cfg.gamma * (1 - d) * manual.value(s2)
    q1, q2 = manual.q(s, a)
    q_loss = ((q1 - y) ** 2).mean() + ((q2 - y) ** 2).mean()
    manual.q_optimizer.zero_grad(); q_loss.backward(); manual.q_optimizer.step()
    with torch.no_grad():
        for pt, p in zip(manual.q_target.parameters(), manual.q.parameters()):
            pt.mul_(1 - cfg.tau).add_(cfg.tau * p)

    assert metrics["value_loss"] == pytest.approx(v_loss.item(), rel=1e-5)
    assert metrics["policy_loss"] == pytest.approx(pi_loss.item(), rel=1e-5)
    assert metrics["q_loss"] == pytest.approx(q_loss.item(), rel=1e-5)
    for net in ("value", "policy", "q", "q_target"):
        for p, m in zip(getattr(agent, net).parameters(), getattr(manual, net).parameters()):
            assert torch.allclose(p, m, atol=1e-6), net


def test_iql_targets_move_slowly_and_losses_stay_finite(reference):
    torch.manual_seed(0)
    agent = reference.iql.IQL(4, 2, reference.iql.IQLConfig(hidden=32))
    start = [p.clone() for p in agent.q_target.parameters()]
    for k in range(20):
        metrics = agent.update(random_batch(seed=k))
    assert all(np.isfinite(v) for v in metrics.values())
    moved = sum((p - s).abs().sum().item() for p, s in zip(agent.q_target.parameters(), start))
    online = sum((p - s).abs().sum().item() for p, s in zip(agent.q.parameters(), start))
    assert 0 < moved < online


def test_awr_update_fits_value_toward_returns(reference):
    torch.manual_seed(0)
    agent = reference.awr.AWR(4, 2, reference.awr.AWRConfig(hidden=32, lr=1e-2))
    batch = random_batch()
    batch.returns = torch.full((32,), -5.0)
    first = agent.update(batch)["value_loss"]
    for _ in range(100):
        last = agent.update(batch)["value_loss"]
    assert last < 0.05 * first

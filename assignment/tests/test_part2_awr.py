"""Part 2: advantage-weighted regression (HOMEWORK.md section 2)."""

import numpy as np
import torch

from offrl.networks import GaussianPolicy, ValueNet


def test_part2a_returns_to_go_by_hand(student):
    rewards = np.array([1.0, 1.0, 1.0, 2.0, 3.0])
    ends = np.array([0, 0, 1, 0, 1], dtype=bool)
    got = student.awr.discounted_returns_to_go(rewards, ends, 0.5)
    assert isinstance(got, np.ndarray) and got.shape == (5,)
    assert np.allclose(got, [1.75, 1.5, 1.0, 3.5, 3.0]), "R_t = r_t + gamma R_{t+1}, restarting at episode ends"


def test_part2a_gamma_zero_and_no_leak_across_episodes(student):
    rewards = np.array([1.0, 100.0])
    ends = np.array([True, True])
    assert np.allclose(student.awr.discounted_returns_to_go(rewards, ends, 0.99), [1.0, 100.0]), \
        "the next episode's rewards must not leak into this one's return"
    assert np.allclose(student.awr.discounted_returns_to_go(np.array([1.0, 2.0]), np.array([False, True]), 0.0),
                       [1.0, 2.0])


def test_part2b_value_mse_loss(student):
    value = ValueNet(2, hidden=8)
    obs = torch.zeros(3, 2)
    v0 = value(obs)[0].item()
    loss = student.awr.value_mse_loss(value, obs, torch.tensor([v0 + 1.0, v0 - 2.0, v0]))
    assert loss.shape == () and abs(loss.item() - 5.0 / 3) < 1e-4, "mean((V(s) - R)^2)"


def test_part2c_weights_divide_clip_and_detach(student):
    adv = torch.tensor([0.0, 1.0, -1.0, 10.0], requires_grad=True)
    w = student.awr.awr_weights(adv, temperature=0.5, max_weight=100.0)
    expected = torch.tensor([1.0, float(np.exp(2.0)), float(np.exp(-2.0)), 100.0])
    assert w.shape == (4,) and torch.allclose(w, expected, rtol=1e-5), \
        "w = min(exp(A / temperature), max_weight): the temperature divides"
    assert not w.requires_grad, "the weights must carry no gradient (detach A)"


def test_part2d_weighted_bc_loss(student):
    torch.manual_seed(1)
    policy = GaussianPolicy(3, 2, hidden=16)
    obs, act = torch.randn(4, 3), torch.rand(4, 2) * 2 - 1
    w = torch.tensor([0.0, 1.0, 2.0, 3.0])
    loss = student.awr.weighted_bc_loss(policy, obs, act, w)
    assert loss.shape == ()
    assert torch.allclose(loss, -(w * policy.log_prob(obs, act)).mean(), atol=1e-6), "-mean(w * log pi(a|s))"

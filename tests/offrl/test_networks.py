"""The given networks: shapes, log-probabilities, deterministic actions, independent twin critics."""

import io
import math

import torch

from offrl.networks import GaussianPolicy, TwinQ, ValueNet, adam


def test_policy_log_prob_is_a_diagonal_gaussian_around_a_tanh_mean():
    torch.manual_seed(0)
    policy = GaussianPolicy(4, 2, hidden=32)
    with torch.no_grad():
        policy.log_std.copy_(torch.tensor([-0.5, 0.3]))
    obs, act = torch.randn(7, 4), torch.rand(7, 2) * 2 - 1
    mean = torch.tanh(policy.mean_net(obs))
    expected = torch.distributions.Normal(mean, torch.tensor([-0.5, 0.3]).exp()).log_prob(act).sum(-1)
    assert policy.log_prob(obs, act).shape == (7,)
    assert torch.allclose(policy.log_prob(obs, act), expected, atol=1e-5)
    assert torch.equal(policy.act(obs, deterministic=True), mean.detach())


def test_policy_log_std_is_state_independent_and_clamped():
    policy = GaussianPolicy(3, 2, hidden=8)
    with torch.no_grad():
        policy.log_std.fill_(-50.0)
    assert torch.allclose(policy.std(), torch.full((2,), math.exp(-5.0)))
    assert torch.isfinite(policy.log_prob(torch.zeros(2, 3), torch.ones(2, 2))).all()


def test_stochastic_actions_stay_in_bounds_and_vary():
    torch.manual_seed(0)
    policy = GaussianPolicy(3, 2, hidden=8)
    a = policy.act(torch.zeros(500, 3), deterministic=False)
    assert a.shape == (500, 2) and a.abs().max() <= 1.0 and a.std() > 0.1


def test_value_and_twin_q_shapes_and_independence():
    torch.manual_seed(0)
    v, q = ValueNet(4, hidden=16), TwinQ(4, 2, hidden=16)
    obs, act = torch.randn(5, 4), torch.randn(5, 2)
    assert v(obs).shape == (5,)
    q1, q2 = q(obs, act)
    assert q1.shape == q2.shape == (5,) and not torch.allclose(q1, q2)
    assert torch.equal(q.q1(obs, act), q1) and torch.equal(q.q2(obs, act), q2)
    q1.sum().backward()  # gradient of Q1 reaches only the first member's weights
    for layer in (m for m in q.net if hasattr(m, "weight")):
        assert layer.weight.grad[0].abs().sum() > 0 and layer.weight.grad[1].abs().sum() == 0


def test_twin_q_members_match_plain_linear_layers():
    torch.manual_seed(0)
    q = TwinQ(3, 1, hidden=8)
    x = torch.randn(6, 4)
    layers = [m for m in q.net if hasattr(m, "weight")]
    h = x
    for i, layer in enumerate(layers):
        h = h @ layer.weight[1] + layer.bias[1, 0]
        if i < len(layers) - 1:
            h = torch.relu(h)
    assert torch.allclose(q(x[:, :3], x[:, 3:])[1], h.squeeze(-1), atol=1e-6)


def test_adam_steps_downhill():
    net = ValueNet(2, hidden=8)
    opt = adam(net, 1e-2)
    x, y = torch.randn(64, 2), torch.randn(64)
    first = ((net(x) - y) ** 2).mean().item()
    for _ in range(200):
        loss = ((net(x) - y) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < first


def test_adam_is_torch_fused_adam_and_resumes_from_its_state_dict():
    """adam() is torch.optim.Adam on the fused kernel with torch's defaults: a run resumed from its saved
    state_dict takes the same steps bit for bit, a parameter that gets no gradient (log_std: the loss uses only
    the mean) stays put, and the learning rate may be changed between steps through param_groups (as the grader
    does)."""
    torch.manual_seed(0)
    net = GaussianPolicy(3, 2, hidden=16)
    opt = adam(net, 1e-2)
    assert isinstance(opt, torch.optim.Adam) and opt.defaults["fused"]
    assert opt.defaults["betas"] == (0.9, 0.999) and opt.defaults["eps"] == 1e-8 and opt.defaults["weight_decay"] == 0
    x, y = torch.randn(32, 3), torch.rand(32, 2) * 2 - 1

    def train(net, opt, rates):
        for lr in rates:
            opt.param_groups[0]["lr"] = lr
            opt.zero_grad()
            ((net.mean(x) - y) ** 2).mean().backward()
            opt.step()

    train(net, opt, (1e-2, 1e-2, 0.0))
    resumed = GaussianPolicy(3, 2, hidden=16)
    resumed.load_state_dict(net.state_dict())
    resumed_opt = adam(resumed, 1e-2)
    saved = io.BytesIO()  # through a file, as a checkpoint: an in-memory state_dict shares its tensors
    torch.save(opt.state_dict(), saved)
    saved.seek(0)
    resumed_opt.load_state_dict(torch.load(saved, weights_only=True))
    train(net, opt, (3e-3, 3e-3))
    train(resumed, resumed_opt, (3e-3, 3e-3))
    assert net.log_std.grad is None and torch.equal(net.log_std, torch.zeros(2))
    for a, b in zip(net.parameters(), resumed.parameters()):
        assert torch.equal(a, b)

"""Part 10 (optional): fitted Q evaluation (HOMEWORK.md section 10): `python -m pytest tests -k part10`."""

import copy

import torch

from conftest import one_of, random_batch, unlike_targets
from offrl.networks import GaussianPolicy, QNet


class FixedPolicy:
    """A policy whose actions are known: the deterministic action (`act(obs)`) is `action`, a sample is its
    negative (so a part that samples where it must use the deterministic action gets other numbers)."""

    def __init__(self, action):
        self.action = torch.as_tensor(action, dtype=torch.float32)

    def act(self, obs, deterministic=True):
        return (self.action if deterministic else -self.action).expand(obs.shape[0], -1).clone()

    def mean(self, obs):
        return self.act(obs)


def _q(seed=0, obs_dim=4, act_dim=2):
    torch.manual_seed(seed)
    return QNet(obs_dim, act_dim, hidden=16)


def test_part10a_fqe_target_uses_the_policys_deterministic_next_action(student):
    fqe = student.fqe
    q_target, policy = _q(), FixedPolicy([0.5, -0.25])
    next_obs = torch.randn(3, 4)
    rewards, terminals = torch.tensor([-1.0, -1.0, 0.0]), torch.tensor([0.0, 0.0, 1.0])
    y = fqe.fqe_target(q_target, policy, rewards, terminals, next_obs, 0.9)
    with torch.no_grad():
        expected = rewards + 0.9 * (1 - terminals) * q_target(next_obs, policy.action.expand(3, -1))
    assert y.shape == (3,) and torch.allclose(y, expected, atol=1e-6), \
        "y = r + gamma (1 - terminal) Q'(s', pi(s')) with pi(s') = policy.act(s') (deterministic)"
    assert not y.requires_grad, "the TD target must carry no gradient"


def test_part10b_fqe_update_fits_q_toward_the_target_and_moves_the_target_network(student):
    fqe = student.fqe
    torch.manual_seed(0)
    policy = GaussianPolicy(4, 2, hidden=16)
    config = fqe.FQEConfig(hidden=16, tau=0.5)
    agent = unlike_targets(fqe.FQE(4, 2, policy, config))
    before = {name: [p.detach().clone() for p in getattr(agent, name).parameters()] for name in ("q", "q_target")}
    policy_before = copy.deepcopy(policy.state_dict())
    batch = random_batch(32)

    @torch.no_grad()
    def loss_before(q_next):
        y = batch.rewards + config.gamma * (1 - batch.terminals) * q_next(batch.next_observations,
                                                                           policy.act(batch.next_observations))
        return (agent.q(batch.observations, batch.actions) - y).pow(2).mean().item()

    expected, with_online_network = loss_before(agent.q_target), loss_before(agent.q)
    metrics = agent.update(batch)
    one_of(metrics["q_loss"], expected,
           [("HOMEWORK.md section 10: the target y uses the target network (self.q_target), not the online one",
             with_online_network)],
           "HOMEWORK.md section 10: q_loss = mean (Q(s, a) - y)^2 before the step, y from fqe_target with "
           "self.q_target")
    assert any(not torch.equal(a, b) for a, b in zip(before["q"], agent.q.parameters())), "Q must take a step"
    for old, target, online in zip(before["q_target"], agent.q_target.parameters(), agent.q.parameters()):
        assert torch.allclose(target, 0.5 * old + 0.5 * online, atol=1e-6), \
            "soft update after the Q step: theta' <- (1 - tau) theta' + tau theta"
    assert all(torch.equal(policy_before[k], v) for k, v in policy.state_dict().items()), \
        "FQE evaluates a fixed policy: its parameters must not change"


def test_part10c_fqe_estimate_is_the_mean_q_of_the_policys_action_at_the_initial_states(student):
    fqe = student.fqe
    q, policy = _q(1), FixedPolicy([-0.5, 0.75])
    initial_obs = torch.randn(6, 4)
    got = fqe.fqe_estimate(q, policy, initial_obs)
    with torch.no_grad():
        expected = q(initial_obs, policy.action.expand(6, -1)).mean().item()
    assert isinstance(got, float), "return a Python float (float(tensor))"
    assert abs(got - expected) < 1e-5, "mean over the initial states of Q(s0, pi(s0))"

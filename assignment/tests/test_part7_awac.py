"""Part 7 (optional): advantage-weighted actor-critic (HOMEWORK.md section 7)."""

import math

import torch

from conftest import one_of, random_batch, scripted_noise, unlike_targets
from offrl.networks import TwinQ


class ScriptedPolicy:
    """A policy whose actions are known: `act(obs, deterministic=False)` gives sampled_action, the mean gives
    zeros (so a part that uses the mean where it must sample gets other numbers)."""

    def __init__(self, sampled_action):
        self.sampled_action = torch.as_tensor(sampled_action, dtype=torch.float32)

    def act(self, obs, deterministic=True):
        if deterministic:
            return torch.zeros(obs.shape[0], self.sampled_action.shape[0])
        return self.sampled_action.expand(obs.shape[0], -1).clone()

    def mean(self, obs):
        return self.act(obs)


def _critics(seed=0, obs_dim=4, act_dim=2):
    torch.manual_seed(seed)
    return TwinQ(obs_dim, act_dim, hidden=16)


def test_part7a_critic_target_samples_the_policy_at_s_next(student):
    awac = student.awac
    q_target, policy = _critics(), ScriptedPolicy([0.5, -0.5])
    next_obs = torch.randn(3, 4)
    rewards, terminals = torch.tensor([-1.0, -1.0, 0.0]), torch.tensor([0.0, 0.0, 1.0])
    y = awac.awac_critic_target(q_target, policy, rewards, terminals, next_obs, 0.9)
    with torch.no_grad():
        next_q = torch.min(*q_target(next_obs, policy.sampled_action.expand(3, -1)))
    expected = rewards + 0.9 * (1 - terminals) * next_q
    assert y.shape == (3,) and torch.allclose(y, expected, atol=1e-6), \
        "y = r + gamma (1 - terminal) min(Q1', Q2')(s', a') with a' = policy.act(s', deterministic=False)"
    assert not y.requires_grad, "the TD target must carry no gradient"


def test_part7b_advantage_against_the_policys_own_actions(student):
    awac = student.awac
    q, policy = _critics(1), ScriptedPolicy([-0.25, 0.75])
    obs, act = torch.randn(5, 4), torch.rand(5, 2) * 2 - 1
    adv = awac.awac_advantages(q, policy, obs, act, num_samples=3)
    with torch.no_grad():
        expected = torch.min(*q(obs, act)) - torch.min(*q(obs, policy.sampled_action.expand(5, -1)))
    assert adv.shape == (5,) and torch.allclose(adv, expected, atol=1e-5), \
        "A = min(Q1, Q2)(s, a) - mean_k min(Q1, Q2)(s, a_k), a_k = policy.act(s, deterministic=False)"
    assert not adv.requires_grad, "the advantages must carry no gradient"


def _agent(awac, **config):
    torch.manual_seed(0)
    return awac.AWAC(4, 2, awac.AWACConfig(hidden=16, **config))


def test_part7c_update_trains_critics_and_policy_and_targets_slowly(student):
    awac = student.awac
    agent = unlike_targets(_agent(awac))
    start = {name: [p.clone() for p in getattr(agent, name).parameters()] for name in ("policy", "q", "q_target")}
    metrics = agent.update(random_batch())
    assert {"q_loss", "policy_loss"} <= set(metrics) and all(math.isfinite(v) for v in metrics.values())
    for name in ("policy", "q"):
        assert any(not torch.equal(p, s) for p, s in zip(getattr(agent, name).parameters(), start[name])), \
            f"AWAC.update must take a gradient step on {name}"
    for target, online, old in zip(agent.q_target.parameters(), agent.q.parameters(), start["q_target"]):
        assert torch.allclose(target, (1 - 0.005) * old + 0.005 * online, atol=1e-6), \
            "after the critic step, theta' <- (1 - tau) theta' + tau theta (tau = 0.005)"


def test_part7c_critic_step_regresses_on_the_target_critics(student):
    """Target critics unlike the online ones, the policy's samples a fixed function of the state: q_loss is the
    critics' TD error before the step, toward y from the target critics."""
    awac = student.awac
    agent = unlike_targets(_agent(awac))
    scripted_noise(agent.policy)
    batch = random_batch()

    @torch.no_grad()
    def critic_loss(critics):
        next_act = agent.policy.act(batch.next_observations, deterministic=False)
        y = batch.rewards + agent.config.gamma * (1 - batch.terminals) * torch.min(
            *critics(batch.next_observations, next_act))
        q1, q2 = agent.q(batch.observations, batch.actions)
        return ((q1 - y).pow(2).mean() + (q2 - y).pow(2).mean()).item()

    expected, with_online_critics = critic_loss(agent.q_target), critic_loss(agent.q)
    one_of(agent.update(batch)["q_loss"], expected,
           [("HOMEWORK.md section 7: the critics' target y uses the target critics (self.q_target), not the online "
             "ones", with_online_critics)],
           "HOMEWORK.md section 7: q_loss = mean (Q1 - y)^2 + mean (Q2 - y)^2 before the critic step, y from "
           "awac_critic_target with self.q_target")


def test_part7c_policy_step_clones_the_datas_actions(student):
    awac = student.awac
    """With every advantage the same the weights are all equal: the policy step is then BC on the batch."""
    agent = _agent(awac, temperature=1e6)
    batch = random_batch()
    before = -agent.policy.log_prob(batch.observations, batch.actions).mean().item()
    for _ in range(30):
        agent.update(batch)
    after = -agent.policy.log_prob(batch.observations, batch.actions).mean().item()
    assert after < before, "the policy step maximizes the weighted log-likelihood of the data's actions"

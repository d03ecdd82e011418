"""Part 8 (optional): conservative Q-learning (HOMEWORK.md section 8)."""

import math

import torch

from conftest import random_batch


def test_part8a_penalty_by_hand(student):
    cql = student.cql
    q_data = torch.tensor([1.0, 0.0])
    q_sampled = torch.tensor([[1.0, 1.0], [0.0, 2.0]])
    log_proposal = torch.tensor([[0.0, 0.0], [0.0, 1.0]])
    got = cql.cql_penalty(q_data, q_sampled, log_proposal)
    expected = ((math.log(2 * math.e) - 1.0) + math.log(1.0 + math.e)) / 2
    assert got.shape == () and abs(got.item() - expected) < 1e-5, \
        "mean_b [ logsumexp_k (q_sampled[b, k] - log_proposal[b, k]) - q_data[b] ]"


def test_part8a_penalty_pushes_sampled_q_down_and_data_q_up(student):
    cql = student.cql
    q_data = torch.zeros(3, requires_grad=True)
    q_sampled = torch.zeros(3, 4, requires_grad=True)
    cql.cql_penalty(q_data, q_sampled, torch.zeros(3, 4)).backward()
    assert torch.allclose(q_data.grad, torch.full((3,), -1 / 3)), "-Q(s, a_data) averaged over the batch"
    assert torch.allclose(q_sampled.grad, torch.full((3, 4), 1 / 12)), \
        "the gradient of a logsumexp is a softmax over the samples, averaged over the batch"


def _agent(cql, **config):
    torch.manual_seed(0)
    return cql.CQL(4, 2, cql.CQLConfig(hidden=16, **config))


def test_part8b_update_trains_critics_and_policy_and_targets_slowly(student):
    cql = student.cql
    agent = _agent(cql)
    start = {name: [p.clone() for p in getattr(agent, name).parameters()] for name in ("policy", "q", "q_target")}
    metrics = agent.update(random_batch())
    assert {"q_loss", "cql_penalty", "policy_loss"} <= set(metrics)
    assert all(math.isfinite(v) for v in metrics.values())
    for name in ("policy", "q"):
        assert any(not torch.equal(p, s) for p, s in zip(getattr(agent, name).parameters(), start[name])), \
            f"CQL.update must take a gradient step on {name}"
    for target, online, old in zip(agent.q_target.parameters(), agent.q.parameters(), start["q_target"]):
        assert torch.allclose(target, (1 - 0.005) * old + 0.005 * online, atol=1e-6), \
            "after the critic step, theta' <- (1 - tau) theta' + tau theta (tau = 0.005)"


def test_part8b_alpha_pulls_q_of_other_actions_below_q_of_the_data(student):
    cql = student.cql
    """Many updates on one batch: with a large alpha the critics rate random actions well below the data's."""
    batch = random_batch()
    gaps = {}
    for alpha in (0.0, 5.0):
        agent = _agent(cql, alpha=alpha, lr=3e-3)
        for _ in range(60):
            agent.update(batch)
        with torch.no_grad():
            data = torch.min(*agent.q(batch.observations, batch.actions)).mean()
            other = torch.min(*agent.q(batch.observations, torch.rand_like(batch.actions) * 2 - 1)).mean()
        gaps[alpha] = (data - other).item()
    assert gaps[5.0] > gaps[0.0] + 0.1, f"Q(data) - Q(random actions): {gaps} (alpha weighs the penalty)"

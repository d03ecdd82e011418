"""Part 8 (optional): conservative Q-learning (HOMEWORK.md section 8)."""

import math

import torch

from conftest import one_of, random_batch, scripted_noise, unlike_targets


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


@torch.no_grad()
def _critic_step_by_hand(agent, batch, seed):
    """CQL's critic step as HOMEWORK.md section 8 fixes it, and as each of its natural slips would make it: the
    reported cql_penalty and q_loss of each."""
    cfg, (B, A), K = agent.config, batch.actions.shape, agent.config.num_samples
    s, a, s_next = batch.observations, batch.actions, batch.next_observations
    torch.manual_seed(seed)
    uniform = torch.rand(K * B, A) * 2 - 1  # row k * B + b: state b's k-th sample, as in s.repeat(K, 1)
    states = s.repeat(K, 1)
    policy_act, log_pi = agent.policy.sample(states)
    q_data, q_uniform, q_policy = agent.q(s, a), agent.q(states, uniform), agent.q(states, policy_act)

    def by_state(flat):  # [2K * B] -> [B, 2K], row b holding state b's samples
        return flat.view(2 * K, B).T

    def in_order(flat):  # the slip: [2K * B] -> [B, 2K] row after row, mixing the states
        return flat.view(B, 2 * K)

    def penalty(log_uniform_sign=-1, q_rows=by_state, log_rows=by_state, of_both=sum):
        log_mu = torch.cat([torch.full((K * B,), log_uniform_sign * A * math.log(2.0)), log_pi])
        return of_both([(torch.logsumexp(q_rows(torch.cat([q_uniform[i], q_policy[i]])) - log_rows(log_mu), dim=1)
                         - q_data[i]).mean().item() for i in (0, 1)])

    def td(critics, next_act):
        y = batch.rewards + cfg.gamma * (1 - batch.terminals) * torch.min(*critics(s_next, next_act))
        return sum((q - y).pow(2).mean().item() for q in q_data)

    unclamped = agent.policy.sample(s_next)[0]
    return {"penalty": penalty(), "q_in_order": penalty(q_rows=in_order),
            "both_in_order": penalty(q_rows=in_order, log_rows=in_order),
            "plus_log_2": penalty(log_uniform_sign=1), "mean": penalty(of_both=lambda x: sum(x) / 2),
            "q_loss": td(agent.q_target, unclamped) + cfg.alpha * penalty(),
            "online": td(agent.q, unclamped) + cfg.alpha * penalty(),
            "clamped": td(agent.q_target, unclamped.clamp(-1, 1)) + cfg.alpha * penalty()}


def test_part8b_critic_step_penalizes_the_handouts_samples(student):
    """Target critics unlike the online ones, K = 4 samples per state, the policy's samples a fixed function of
    the state and torch seeded before the update: the reported penalty and q_loss are the handout's."""
    agent = unlike_targets(_agent(student.cql, alpha=2.0))
    scripted_noise(agent.policy)
    batch = random_batch()
    by_hand = _critic_step_by_hand(agent, batch, seed=3)
    torch.manual_seed(3)
    metrics = agent.update(batch)
    section = "HOMEWORK.md section 8b: "
    in_order = section + ("row k * B + b of the K * B samples belongs to state b (as in s.repeat(K, 1)): a critic's "
                          "values .view(K, B).T, not .view(B, K)")
    one_of(metrics["cql_penalty"], by_hand["penalty"],
           [(in_order, by_hand["q_in_order"]), (in_order, by_hand["both_in_order"]),
            (section + "the uniform proposal's log density is log mu = -A log 2, subtracted from Q",
             by_hand["plus_log_2"]),
            (section + "the reported cql_penalty is the sum of the two critics' penalties, not their mean",
             by_hand["mean"])],
           section + "cql_penalty = the sum over both critics of cql_penalty(Q_i(s, a), Q_i at K uniform and K policy "
           "actions per state, log mu), the uniform actions from one torch.rand(K * B, A) * 2 - 1")
    one_of(metrics["q_loss"], by_hand["q_loss"],
           [(section + "the TD target y uses the target critics (self.q_target), not the online ones",
             by_hand["online"]),
            (section + "the target's next action is self.policy.sample(s'), unclamped", by_hand["clamped"])],
           section + "q_loss = mean (Q1 - y)^2 + mean (Q2 - y)^2 + alpha * cql_penalty before the critic step, y from "
           "the target critics")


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

"""Conservative Q-learning for continuous actions (HOMEWORK.md section 8, optional). Kumar, Zhou, Tucker &
Levine, 2020 (CQL(H) on an actor-critic).

An off-policy actor-critic trained on the data alone overestimates: its actor seeks the actions where Q
is wrongly high, and no new data ever corrects them. CQL adds one term to each critic's TD loss: push Q
down on actions from a wide proposal (uniform and the policy's own), up on the data's actions:

    y        = r + gamma (1 - terminal) min(Q1', Q2')(s', a'),   a' ~ pi(.|s')          (no gradient)
    penalty  = E_s [ log sum_k exp(Q(s, a_k) - log mu(a_k | s)) - Q(s, a_data) ],  a_k ~ mu
    L_Qi     = E_D [ (Q_i(s, a) - y)^2 ] + alpha * penalty(Q_i)                          (i = 1, 2)
    L_pi     = E_s [ beta log pi(a~|s) - min(Q1, Q2)(s, a~) ],   a~ ~ pi(.|s), reparameterized
    theta'  <- (1 - tau) theta' + tau theta

mu is half uniform on [-1, 1]^A (log mu = -A log 2) and half the policy (log mu = log pi). alpha is CQL's
one hyperparameter: 0 gives back the unconstrained actor-critic (`--algo actor_critic`), a large alpha a
critic that only trusts the data's actions.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import torch

from offrl.data import Batch, BatchSampler, Transitions
from offrl.networks import GaussianPolicy, TwinQ, adam


def cql_penalty(q_data: torch.Tensor, q_sampled: torch.Tensor, log_proposal: torch.Tensor) -> torch.Tensor:
    """mean_b [ logsumexp_k (q_sampled[b, k] - log_proposal[b, k]) - q_data[b] ].

    Args:
        q_data: [B] one critic at the data's (s, a).
        q_sampled: [B, K] the same critic at K sampled actions of each state.
        log_proposal: [B, K] the log-density of each sampled action under the distribution it came from.
    Returns:
        A scalar tensor (gradient to the critic through q_data and q_sampled).
    """
    # BEGIN SOLUTION
    # TASK (Part 8a, HOMEWORK.md section 8): the CQL penalty: for each state b, a soft maximum of Q over the
    # sampled actions, logsumexp over k of (q_sampled[b, k] - log_proposal[b, k]), minus Q at the data's action
    # q_data[b]; then the mean over b. Return a scalar tensor.
    # HINT: torch.logsumexp(x, dim=1) is the numerically safe log(sum(exp(x))) over each row.
    return (torch.logsumexp(q_sampled - log_proposal, dim=1) - q_data).mean()
    # END SOLUTION


@dataclass
class CQLConfig:
    gamma: float = 0.99
    alpha: float = 1.0          # weight of the conservative penalty: CQL's one hyperparameter
    num_samples: int = 4        # K uniform and K policy actions per state in the penalty
    entropy: float = 0.1        # beta, the actor's entropy bonus: with none the policy's std collapses, its samples
                                # get a huge log pi, and the importance-weighted penalty no longer reaches them
    tau: float = 0.005
    hidden: int = 256
    layers: int = 2
    lr: float = 3e-4
    batch_size: int = 256


class CQL:
    def __init__(self, obs_dim: int, act_dim: int, config: CQLConfig, device: str | torch.device = "cpu"):
        self.config, self.device = config, torch.device(device)
        self.policy = GaussianPolicy(obs_dim, act_dim, config.hidden, config.layers).to(self.device)
        self.q = TwinQ(obs_dim, act_dim, config.hidden, config.layers).to(self.device)
        self.q_target = copy.deepcopy(self.q).requires_grad_(False)
        self.policy_optimizer = adam(self.policy, config.lr)
        self.q_optimizer = adam(self.q, config.lr)

    def sampler(self, data: Transitions, seed: int) -> BatchSampler:
        return BatchSampler(data, self.config.batch_size, seed, self.device)

    def update(self, batch: Batch) -> dict[str, float]:
        """One CQL step: the critics (TD + alpha * penalty), then the actor, then the target critics."""
        # BEGIN SCAFFOLD
        cfg = self.config
        s, a, r, s_next, done = (batch.observations, batch.actions, batch.rewards,
                                 batch.next_observations, batch.terminals)
        B, A, K = a.shape[0], a.shape[1], cfg.num_samples
        # END SCAFFOLD
        # BEGIN SOLUTION
        # TASK (Part 8b, HOMEWORK.md section 8): one CQL update, three steps:
        # (1) critics: y = r + gamma (1 - terminal) min(Q1', Q2')(s', a') with a' ~ pi(.|s') from self.policy.sample
        #     and the target critics, no gradient. Sample K uniform actions in [-1, 1]^A (log density -A log 2) and
        #     K policy actions (self.policy.sample, no gradient) for each state; evaluate both critics on them
        #     ([B, 2K] each) and add alpha * cql_penalty (Part 8a) of each critic to its TD loss; one step of
        #     self.q_optimizer on the sum. With cfg.alpha == 0 (the unconstrained actor-critic) skip the penalty
        #     (report it as 0).
        # (2) actor: a~ ~ pi(.|s) reparameterized (self.policy.sample(s) keeps the gradient);
        #     L_pi = mean(cfg.entropy * log pi(a~|s) - min(Q1, Q2)(s, a~)); one step of self.policy_optimizer.
        # (3) soft update of self.q_target toward self.q at rate cfg.tau, in place.
        # Uncomment the given lines and the return (define q_loss, penalty, policy_loss, q_data = min(Q1, Q2)(s, a)
        # and q_policy = min(Q1, Q2)(s, a~)).
        # HINT: sample for all K at once on s.repeat(K, 1) ([K*B, S]); a critic's K*B values .view(K, B).T are
        #   [B, K], with state b's samples in row b. torch.rand(K * B, A) * 2 - 1 is uniform on [-1, 1]^A.

        # (1) critic step: TD on the policy's next action, plus the conservative penalty.
        with torch.no_grad():
            next_act, _ = self.policy.sample(s_next)
            y = r + cfg.gamma * (1.0 - done) * torch.min(*self.q_target(s_next, next_act))
        q1, q2 = self.q(s, a)
        q_loss = (q1 - y).pow(2).mean() + (q2 - y).pow(2).mean()
        penalty = torch.zeros(())
        if cfg.alpha > 0:  # alpha = 0, the unconstrained actor-critic: no penalty to compute
            with torch.no_grad():
                repeated = s.repeat(K, 1)
                uniform = torch.rand(K * B, A, device=s.device) * 2 - 1
                policy_act, policy_log_prob = self.policy.sample(repeated)
                log_proposal = torch.cat([torch.full((K, B), -A * math.log(2.0), device=s.device),
                                          policy_log_prob.view(K, B)]).T
            q1_sampled, q2_sampled = self.q(torch.cat([repeated, repeated]), torch.cat([uniform, policy_act]))
            penalty = (cql_penalty(q1, q1_sampled.view(2 * K, B).T, log_proposal)
                       + cql_penalty(q2, q2_sampled.view(2 * K, B).T, log_proposal))
            q_loss = q_loss + cfg.alpha * penalty
        self.q_optimizer.zero_grad()
        q_loss.backward()
        self.q_optimizer.step()

        # (2) actor step: maximize the critics on the policy's own actions.
        new_act, log_prob = self.policy.sample(s)
        q_policy = torch.min(*self.q(s, new_act))
        policy_loss = (cfg.entropy * log_prob - q_policy).mean()
        self.policy_optimizer.zero_grad()
        policy_loss.backward()
        self.policy_optimizer.step()

        # (3) Polyak update of both target critics.
        with torch.no_grad():
            for target_param, param in zip(self.q_target.parameters(), self.q.parameters()):
                target_param.lerp_(param, cfg.tau)
            q_data = torch.min(q1, q2)
        # END SOLUTION
        # BEGIN SCAFFOLD
        return {"q_loss": q_loss.item(), "cql_penalty": penalty.item(), "policy_loss": policy_loss.item(),
                "mean_q_data": q_data.mean().item(), "mean_q_policy": q_policy.mean().item()}
        # END SCAFFOLD

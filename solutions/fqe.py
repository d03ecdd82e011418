"""Fitted Q evaluation (HOMEWORK.md section 10, optional). Le, Voloshin & Yue, 2019; Paine et al., 2020.

The true objective of a policy needs rollouts. FQE estimates it from the data alone: fit Q^pi, the value
of the fixed policy pi being evaluated, by TD regression whose next action is pi's own, then read the
estimate off the initial states:

    y     = r + gamma (1 - terminal) Q'(s', pi(s'))      (pi's deterministic action; Q' the target network)
    L_Q   = E_D [ (Q(s, a) - y)^2 ]                       (the data's (s, a, r, s'), whoever acted)
    theta' <- (1 - tau) theta' + tau theta
    J(pi) ~ (1/N) sum_i Q(s0_i, pi(s0_i))                 (the estimated discounted return from s0)

Only pi is ever queried off the data's actions, at s' and s0: where pi leaves the data, Q there has no
data to fit and the estimate can be far off (the lecture: "there's no general, reliable way to evaluate
offline").
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch

from offrl.data import Batch, BatchSampler, Transitions
from offrl.networks import GaussianPolicy, QNet, adam


@torch.no_grad()
def fqe_target(q_target: QNet, policy: GaussianPolicy, rewards: torch.Tensor, terminals: torch.Tensor,
               next_obs: torch.Tensor, gamma: float) -> torch.Tensor:
    """y = r + gamma (1 - terminal) Q'(s', pi(s')) with the policy's deterministic action, no gradient.

    Args:
        q_target: the target network, `q_target(obs, act) -> [B]`.
        policy: the policy evaluated; `policy.act(obs)` is its deterministic action [B, A].
        rewards, terminals: [B]; next_obs: [B, S].
    Returns:
        [B] TD targets.
    """
    # BEGIN SOLUTION
    # TASK (Part 10a, HOMEWORK.md section 10): the TD target of the evaluated policy,
    # y = r + gamma (1 - terminal) Q'(s', pi(s')), with pi's deterministic action at s' (not the data's next
    # action). Return [B], no gradient.
    # HINT: policy.act(next_obs) is pi(s') ([B, A]); cast terminals with .to(rewards.dtype) before 1 - terminals.
    next_q = q_target(next_obs, policy.act(next_obs))
    return rewards + gamma * (1.0 - terminals.to(rewards.dtype)) * next_q
    # END SOLUTION


@torch.no_grad()
def fqe_estimate(q: QNet, policy: GaussianPolicy, initial_obs: torch.Tensor) -> float:
    """J(pi) ~ mean_i Q(s0_i, pi(s0_i)): the estimated discounted return from the initial states.

    Args:
        q: the fitted network; policy: the policy evaluated; initial_obs: [N, S].
    Returns:
        A Python float.
    """
    # BEGIN SOLUTION
    # TASK (Part 10c, HOMEWORK.md section 10): the estimate of the policy's discounted return, the mean over
    # the N initial states of Q(s0, pi(s0)) with pi's deterministic action. Return a Python float.
    # HINT: float(tensor.mean()) turns a one-element tensor into a float.
    return float(q(initial_obs, policy.act(initial_obs)).mean())
    # END SOLUTION


@dataclass
class FQEConfig:
    gamma: float = 0.99
    tau: float = 0.005
    hidden: int = 256
    layers: int = 2
    lr: float = 3e-4
    batch_size: int = 256


class FQE:
    """Fits Q^pi of a fixed `policy` (never trained here) from the data."""

    def __init__(self, obs_dim: int, act_dim: int, policy: GaussianPolicy, config: FQEConfig,
                 device: str | torch.device = "cpu"):
        self.config, self.device = config, torch.device(device)
        self.policy = policy.to(self.device).eval().requires_grad_(False)
        self.q = QNet(obs_dim, act_dim, config.hidden, config.layers).to(self.device)
        self.q_target = copy.deepcopy(self.q).requires_grad_(False)
        self.q_optimizer = adam(self.q, config.lr)

    def sampler(self, data: Transitions, seed: int) -> BatchSampler:
        return BatchSampler(data, self.config.batch_size, seed, self.device)

    def update(self, batch: Batch) -> dict[str, float]:
        """One FQE step: TD regression of Q on the policy's next action, then the soft update of Q'."""
        # BEGIN SCAFFOLD
        cfg = self.config
        s, a, r, s_next, done = (batch.observations, batch.actions, batch.rewards,
                                 batch.next_observations, batch.terminals)
        # END SCAFFOLD
        # BEGIN SOLUTION
        # TASK (Part 10b, HOMEWORK.md section 10): one FQE update, two steps:
        # (1) y = fqe_target (Part 10a) from self.q_target and self.policy; L_Q = mean (Q(s, a) - y)^2 of self.q
        #     on the data's actions; one step of self.q_optimizer.
        # (2) soft update of self.q_target toward self.q at rate cfg.tau, in place.
        # Uncomment the given lines (they unpack the batch) and the return (define q_loss, y).
        # HINT: for the soft update, pair the target network's parameters with the online ones (zip of the two
        #   .parameters()) and move each target one in place with its lerp_ method, under torch.no_grad().
        y = fqe_target(self.q_target, self.policy, r, done, s_next, cfg.gamma)
        q_loss = (self.q(s, a) - y).pow(2).mean()
        self.q_optimizer.zero_grad()
        q_loss.backward()
        self.q_optimizer.step()
        with torch.no_grad():
            for target_param, param in zip(self.q_target.parameters(), self.q.parameters()):
                target_param.lerp_(param, cfg.tau)
        # END SOLUTION
        # BEGIN SCAFFOLD
        return {"q_loss": q_loss.item(), "mean_target_q": y.mean().item()}
        # END SCAFFOLD

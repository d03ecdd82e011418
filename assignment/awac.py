"""Advantage-weighted actor-critic (HOMEWORK.md section 7, optional). Nair, Gupta, Dalal & Levine, 2020.

AWR's policy extraction with advantages from a critic learned by TD instead of Monte-Carlo returns. The
critic's target and the baseline of the advantage use actions sampled from the policy itself, so unlike
IQL, AWAC may query Q on actions the data never shows (the lecture: "possibly querying OOD actions"):

    y    = r + gamma (1 - terminal) min(Q1', Q2')(s', a'),   a' ~ pi(.|s')     (no gradient)
    L_Q  = E_D [ (Q1(s, a) - y)^2 ] + E_D [ (Q2(s, a) - y)^2 ]
    A    = min(Q1, Q2)(s, a) - (1/K) sum_k min(Q1, Q2)(s, a_k),   a_k ~ pi(.|s)  (no gradient)
    L_pi = - E_D [ min(exp(A / alpha), w_max) log pi(a | s) ]
    theta' <- (1 - tau) theta' + tau theta

The TD backup lets value flow across trajectories, as in IQL; the policy stays close to the data because
it only ever clones the data's actions, reweighted.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch

from awr import awr_weights, weighted_bc_loss  # noqa: F401 (for the parts you write)
from offrl.data import Batch, BatchSampler, Transitions
from offrl.networks import GaussianPolicy, TwinQ, adam


@torch.no_grad()
def awac_critic_target(q_target: TwinQ, policy: GaussianPolicy, rewards: torch.Tensor, terminals: torch.Tensor,
                       next_obs: torch.Tensor, gamma: float) -> torch.Tensor:
    """y = r + gamma (1 - terminal) min(Q1', Q2')(s', a') with one a' ~ pi(.|s'), no gradient.

    Args:
        q_target: the target critics, `q_target(obs, act) -> (q1, q2)`, each [B].
        policy: `policy.act(obs, deterministic=False) -> [B, A]` samples a'.
        rewards, terminals: [B]; next_obs: [B, S].
    Returns:
        [B] TD targets.
    """
    # TODO (Part 7a, HOMEWORK.md section 7): the TD target y = r + gamma (1 - terminal) min(Q1', Q2')(s', a')
    # with one action a' ~ pi(.|s') sampled from the policy (not the data's next action). Return [B], no gradient.
    # HINT: policy.act(next_obs, deterministic=False) samples a' ([B, A]); torch.min(*q_target(next_obs, a'))
    #   is min(Q1', Q2'); cast terminals with .to(rewards.dtype) before 1 - terminals.
    raise NotImplementedError("Part 7a (awac_critic_target) is not implemented yet: see HOMEWORK.md section 7.")


@torch.no_grad()
def awac_advantages(q: TwinQ, policy: GaussianPolicy, obs: torch.Tensor, act: torch.Tensor,
                    num_samples: int = 1) -> torch.Tensor:
    """A(s, a) = min(Q1, Q2)(s, a) - (1/K) sum_k min(Q1, Q2)(s, a_k), a_k ~ pi(.|s), online critics, no gradient.

    Args:
        q: the online critics; policy: samples a_k with `act(obs, deterministic=False)`.
        obs: [B, S]; act: [B, A], the data's actions; num_samples: K >= 1.
    Returns:
        [B] advantages.
    """
    # TODO (Part 7b, HOMEWORK.md section 7): the advantage of the data's action over the policy's own:
    # A = min(Q1, Q2)(s, a) - mean over K samples a_k ~ pi(.|s) of min(Q1, Q2)(s, a_k), with the online critics
    # q. obs [B, S], act [B, A]; return [B], no gradient.
    # HINT: draw the K samples in one call on obs repeated K times (obs.repeat(num_samples, 1), [K*B, S]), then
    #   .view(num_samples, B) the K*B values of min Q and average over dim 0.
    raise NotImplementedError("Part 7b (awac_advantages) is not implemented yet: see HOMEWORK.md section 7.")


@dataclass
class AWACConfig:
    gamma: float = 0.99
    temperature: float = 1 / 3  # alpha
    max_weight: float = 100.0
    num_samples: int = 1        # K, policy actions in the advantage's baseline
    tau: float = 0.005
    hidden: int = 256
    layers: int = 2
    lr: float = 3e-4
    batch_size: int = 256


class AWAC:
    def __init__(self, obs_dim: int, act_dim: int, config: AWACConfig, device: str | torch.device = "cpu"):
        self.config, self.device = config, torch.device(device)
        self.policy = GaussianPolicy(obs_dim, act_dim, config.hidden, config.layers).to(self.device)
        self.q = TwinQ(obs_dim, act_dim, config.hidden, config.layers).to(self.device)
        self.q_target = copy.deepcopy(self.q).requires_grad_(False)
        self.policy_optimizer = adam(self.policy, config.lr)
        self.q_optimizer = adam(self.q, config.lr)

    def sampler(self, data: Transitions, seed: int) -> BatchSampler:
        return BatchSampler(data, self.config.batch_size, seed, self.device)

    def update(self, batch: Batch) -> dict[str, float]:
        """One AWAC step: the critics, then the policy with the new critics, then the target critics."""
        # cfg = self.config
        # s, a, r, s_next, done = (batch.observations, batch.actions, batch.rewards,
        #                          batch.next_observations, batch.terminals)
        # TODO (Part 7c, HOMEWORK.md section 7): one AWAC update, three steps:
        # (1) critics: y = awac_critic_target (Part 7a) from self.q_target; L_Q = mean (Q1 - y)^2 + mean (Q2 - y)^2
        #     of self.q(s, a); one step of self.q_optimizer.
        # (2) policy, with the critics just updated: A = awac_advantages (Part 7b, self.q, cfg.num_samples);
        #     w = awr_weights (Part 2c, cfg.temperature, cfg.max_weight); L_pi = weighted_bc_loss (Part 2d);
        #     one step of self.policy_optimizer.
        # (3) soft update of self.q_target toward self.q at rate cfg.tau, in place.
        # Uncomment the given lines (they unpack the batch) and the return (define q_loss, policy_loss, weights, y).
        # HINT: for the soft update, pair the target critics' parameters with the online ones (zip of the two
        #   .parameters()) and move each target one in place with its lerp_ method, under torch.no_grad().
        raise NotImplementedError("Part 7c (AWAC.update) is not implemented yet: see HOMEWORK.md section 7.")
        # return {"q_loss": q_loss.item(), "policy_loss": policy_loss.item(), "mean_weight": weights.mean().item(),
        #         "mean_target_q": y.mean().item()}

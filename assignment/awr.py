"""Advantage-weighted regression with Monte-Carlo advantages (HOMEWORK.md section 2).

Each update fits a value function to the discounted returns-to-go of the data, then clones the data's
actions weighted by how much better than average they turned out:

    R_t  = sum_{k=t}^{T} gamma^(k-t) r_k                    (Monte Carlo, within t's episode)
    L_V  = E_D [ (V(s_t) - R_t)^2 ]
    A_t  = R_t - V(s_t)
    w_t  = min(exp(A_t / alpha), w_max)                       (alpha: the temperature; no gradient)
    L_pi = - E_D [ w_t * log pi(a_t | s_t) ]

A small temperature alpha concentrates the weights on the best actions; a large one gives back BC.
The returns never cross an episode's end, so value cannot flow from one trajectory into another.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from offrl.data import Batch, BatchSampler, Transitions
from offrl.networks import GaussianPolicy, ValueNet, adam


def discounted_returns_to_go(rewards: np.ndarray, episode_ends: np.ndarray, gamma: float) -> np.ndarray:
    """R_t = sum_{k=t}^{end of t's episode} gamma^(k-t) r_k, for every t.

    Args:
        rewards: [N]; episode_ends: [N] bool, True at each episode's last transition.
        gamma: discount in [0, 1].
    Returns:
        [N] float array. No bootstrap at truncations: the sum stops at the episode's last reward.
    """
    # TODO (Part 2a, HOMEWORK.md section 2): for every t, R_t = sum_{k=t}^{T} gamma^(k-t) r_k, where T is the
    # last transition of t's episode (the first index >= t at which episode_ends is True): the sum never
    # crosses an episode's end and nothing is bootstrapped. rewards and episode_ends are [N]; return a float
    # array of shape [N].
    # HINT: sweep t from N-1 down to 0 with the recursion R_t = r_t + gamma * R_{t+1}, restarting the running
    #   sum from 0 wherever episode_ends[t] is True (R_{t+1} belongs to the next episode there).
    raise NotImplementedError("Part 2a (discounted_returns_to_go) is not implemented yet: see HOMEWORK.md section 2.")


def value_mse_loss(value: torch.nn.Module, obs: torch.Tensor, returns: torch.Tensor) -> torch.Tensor:
    """mean_i (V(s_i) - R_i)^2.

    Args:
        value: `value(obs) -> [B]`.
        obs: [B, S]; returns: [B].
    Returns:
        A scalar tensor.
    """
    # TODO (Part 2b, HOMEWORK.md section 2): the value loss L_V = (1/B) sum_i (V(s_i) - R_i)^2 with V(s) =
    # value(obs) ([B]) and R = returns ([B]), as a scalar tensor with its gradient to the value network.
    # HINT: square the difference elementwise and average it (torch.nn.functional.mse_loss does the same);
    #   value(obs) is already [B], so nothing needs a squeeze.
    raise NotImplementedError("Part 2b (value_mse_loss) is not implemented yet: see HOMEWORK.md section 2.")


def awr_weights(advantages: torch.Tensor, temperature: float, max_weight: float = 100.0) -> torch.Tensor:
    """w = min(exp(A / temperature), max_weight), detached from the graph.

    The temperature divides the advantage (the lecture's alpha; IQL's beta is 1 / alpha).

    Args:
        advantages: [B].
        temperature: alpha > 0.
        max_weight: clip for numerical stability.
    Returns:
        [B] weights that carry no gradient.
    """
    # TODO (Part 2c, HOMEWORK.md section 2): the advantage weights w = min(exp(A / alpha), w_max), elementwise,
    # with A = advantages ([B]), alpha = temperature and w_max = max_weight; shape [B]. The weights carry no
    # gradient (HOMEWORK.md section 0, conventions): through w, a change of A must not reach the loss.
    # HINT: start from advantages.detach(), divide by the temperature, torch.exp, then .clamp(max=max_weight).
    raise NotImplementedError("Part 2c (awr_weights) is not implemented yet: see HOMEWORK.md section 2.")


def weighted_bc_loss(policy: GaussianPolicy, obs: torch.Tensor, act: torch.Tensor,
                     weights: torch.Tensor) -> torch.Tensor:
    """- mean_i w_i * log pi(a_i | s_i).

    Args:
        policy: has `policy.log_prob(obs, act) -> [B]`.
        obs: [B, S]; act: [B, A]; weights: [B].
    Returns:
        A scalar tensor.
    """
    # TODO (Part 2d, HOMEWORK.md section 2): the weighted BC loss L_pi = -(1/B) sum_i w_i log pi(a_i | s_i)
    # (obs [B, S], act [B, A], weights w [B], given without gradient), as a scalar tensor.
    # HINT: multiply policy.log_prob(obs, act) ([B]) elementwise by weights, then take minus the mean.
    raise NotImplementedError("Part 2d (weighted_bc_loss) is not implemented yet: see HOMEWORK.md section 2.")


@dataclass
class AWRConfig:
    gamma: float = 0.99
    temperature: float = 1 / 3  # alpha
    max_weight: float = 100.0
    hidden: int = 256
    layers: int = 2
    lr: float = 3e-4
    batch_size: int = 256


class AWR:
    def __init__(self, obs_dim: int, act_dim: int, config: AWRConfig, device: str | torch.device = "cpu"):
        self.config, self.device = config, torch.device(device)
        self.policy = GaussianPolicy(obs_dim, act_dim, config.hidden, config.layers).to(self.device)
        self.value = ValueNet(obs_dim, config.hidden, config.layers).to(self.device)
        self.policy_optimizer = adam(self.policy, config.lr)
        self.value_optimizer = adam(self.value, config.lr)

    def sampler(self, data: Transitions, seed: int) -> BatchSampler:
        returns = discounted_returns_to_go(data.rewards, data.episode_ends, self.config.gamma)
        return BatchSampler(data, self.config.batch_size, seed, self.device, returns=returns)

    def update(self, batch: Batch) -> dict[str, float]:
        cfg = self.config
        # (1) value: regress V(s) on the Monte-Carlo return.
        value_loss = value_mse_loss(self.value, batch.observations, batch.returns)
        self.value_optimizer.zero_grad()
        value_loss.backward()
        self.value_optimizer.step()

        # (2) policy: advantage-weighted regression with A = R - V(s).
        with torch.no_grad():
            advantages = batch.returns - self.value(batch.observations)
        weights = awr_weights(advantages, cfg.temperature, cfg.max_weight)
        policy_loss = weighted_bc_loss(self.policy, batch.observations, batch.actions, weights)
        self.policy_optimizer.zero_grad()
        policy_loss.backward()
        self.policy_optimizer.step()
        return {"value_loss": value_loss.item(), "policy_loss": policy_loss.item(),
                "mean_weight": weights.mean().item()}

"""Behavior cloning and filtered behavior cloning (HOMEWORK.md section 1).

Behavior cloning fits the policy to every action in the data by maximum likelihood:

    L_BC(theta) = - E_{(s, a) ~ D} [ log pi_theta(a | s) ]

Filtered BC ("%BC") first keeps only the best episodes, the top `top_percent` by undiscounted return
R(tau) = sum_t r_t, and then runs BC on them. It is the baseline offline RL has to beat: it can copy the
best trajectory in the data, but it cannot join parts of different trajectories (stitching).
With top_percent = 100 it is plain BC.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from offrl.data import Batch, BatchSampler, Transitions, episode_slices
from offrl.networks import GaussianPolicy, adam


def trajectory_returns(rewards: np.ndarray, episode_ends: np.ndarray) -> np.ndarray:
    """Undiscounted return of each episode, in dataset order.

        R(tau_i) = sum_{t in episode i} r_t

    Args:
        rewards: [N] rewards, episodes stored one after another.
        episode_ends: [N] bool, True at the last transition of each episode.
    Returns:
        [E] float array, one return per episode.
    """
    # BEGIN SOLUTION
    # TASK (Part 1a, HOMEWORK.md section 1): the undiscounted return R(tau_i) = sum of r_t over the
    # transitions t of episode i, for every episode i. Episodes are stored one after another: episode i ends at
    # the i-th True of episode_ends ([N] bool) and the next one starts right after it. rewards is [N].
    # Return a float array of shape [E] (E = the number of episodes), in dataset order; N = 0 gives shape [0].
    # HINT: np.add.reduceat(values, starts) sums values[starts[i]:starts[i + 1]] for every i (the last run goes
    #   to the end). The starts are index 0 and every index just after an episode end (np.flatnonzero).
    # HINT: np.add.reduceat fails on an empty array: handle N = 0 before calling it.
    rewards = np.asarray(rewards, dtype=np.float64)
    if len(rewards) == 0:
        return np.zeros(0)
    first_steps = np.flatnonzero(np.concatenate([[True], np.asarray(episode_ends[:-1], dtype=bool)]))
    return np.add.reduceat(rewards, first_steps)
    # END SOLUTION


def filter_top_trajectories(data: Transitions, top_percent: float) -> Transitions:
    """Keep the whole episodes with the k highest returns, k = max(1, ceil(E * top_percent / 100)).

    Ties are broken in favour of the earlier episode; the kept episodes stay in dataset order.

    Args:
        data: the dataset, N transitions in E episodes.
        top_percent: in (0, 100].
    Returns:
        A `Transitions` with only the kept episodes' transitions (use `data.select(mask)`).
    """
    # BEGIN SOLUTION
    # TASK (Part 1b, HOMEWORK.md section 1): keep the k = max(1, ceil(E * top_percent / 100)) episodes with the
    # highest returns R(tau) (Part 1a), each one whole; of two episodes with equal returns the earlier one
    # ranks higher. Return data.select(mask) with mask a bool array of shape [N], True on every transition of
    # a kept episode (so the kept episodes stay in dataset order).
    # HINT: rank the episodes by sorting -returns with np.argsort(..., kind="stable"): a stable sort keeps equal
    #   returns in dataset order, so the earlier episode wins a tie; reversing an ascending sort would put the
    #   later episode first. The first k indices of that order are the episodes to keep.
    # HINT: offrl.data.episode_slices(data.episode_ends) gives one slice of transition indices per episode, in
    #   order: set the mask on the slices of the kept episodes. math.ceil rounds up.
    returns = trajectory_returns(data.rewards, data.episode_ends)
    k = max(1, math.ceil(len(returns) * top_percent / 100))
    order = np.argsort(-returns, kind="stable")  # stable: equal returns keep dataset order
    keep_episode = np.zeros(len(returns), dtype=bool)
    keep_episode[order[:k]] = True
    mask = np.zeros(len(data), dtype=bool)
    for i, episode in enumerate(episode_slices(data.episode_ends)):
        mask[episode] = keep_episode[i]
    return data.select(mask)
    # END SOLUTION


def bc_loss(policy: GaussianPolicy, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
    """Negative log-likelihood of the data's actions: -mean_i log pi(a_i | s_i).

    Args:
        policy: has `policy.log_prob(obs, act) -> [B]`.
        obs: [B, S]; act: [B, A].
    Returns:
        A scalar tensor.
    """
    # BEGIN SOLUTION
    # TASK (Part 1c, HOMEWORK.md section 1): the BC loss L_BC = -(1/B) sum_i log pi(a_i | s_i) over the batch
    # (obs [B, S], act [B, A]), as a scalar tensor that keeps its graph (it is backpropagated).
    # HINT: policy.log_prob(obs, act) gives the [B] log-likelihoods; the loss is minus their mean.
    return -policy.log_prob(obs, act).mean()
    # END SOLUTION


@dataclass
class FilteredBCConfig:
    top_percent: float = 10.0  # 100 = plain BC
    hidden: int = 256
    layers: int = 2
    lr: float = 3e-4
    batch_size: int = 256


class FilteredBC:
    """Filtered BC: BC on the top `top_percent` of episodes by return."""

    def __init__(self, obs_dim: int, act_dim: int, config: FilteredBCConfig, device: str | torch.device = "cpu"):
        self.config, self.device = config, torch.device(device)
        self.policy = GaussianPolicy(obs_dim, act_dim, config.hidden, config.layers).to(self.device)
        self.policy_optimizer = adam(self.policy, config.lr)

    def sampler(self, data: Transitions, seed: int) -> BatchSampler:
        kept = filter_top_trajectories(data, self.config.top_percent)
        return BatchSampler(kept, self.config.batch_size, seed, self.device)

    def update(self, batch: Batch) -> dict[str, float]:
        loss = bc_loss(self.policy, batch.observations, batch.actions)
        self.policy_optimizer.zero_grad()
        loss.backward()
        self.policy_optimizer.step()
        return {"bc_loss": loss.item()}

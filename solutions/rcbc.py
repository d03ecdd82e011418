"""Return-conditioned behavior cloning (HOMEWORK.md section 9, optional). Conditional imitation as in
RvS (Emmons et al., 2021) and the Decision Transformer (Chen et al., 2021), with an MLP policy.

Clone the data's actions, each told the return that followed it; at test time pass in a high return:

    R_t  = sum_{k=t}^{T} r_k                                  (undiscounted return-to-go in t's episode)
    L_pi = - E_D [ log pi(a_t | [s_t, R_t / c]) ]              (c: a fixed scale)
    test: a_t = pi([s_t, (R_target - sum_{k<t} r_k) / c])      (the target falls by each reward received)

No value function and no bootstrapping: the policy can only repeat what some trajectory did after a
return like the one it is asked for. The lecture's question: can this approach do data stitching?
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from awr import discounted_returns_to_go
from offrl.data import Batch, BatchSampler, Transitions
from offrl.networks import GaussianPolicy, adam


def condition_on_return(obs: torch.Tensor, returns_to_go: torch.Tensor, scale: float) -> torch.Tensor:
    """The policy's input [s, R / c].

    Args:
        obs: [B, S]; returns_to_go: [B]; scale: c > 0.
    Returns:
        [B, S + 1]: each observation with its scaled return-to-go appended as the last column.
    """
    # BEGIN SOLUTION
    # TASK (Part 9a, HOMEWORK.md section 9): append the scaled return-to-go R / c as one more column of the
    # observations: obs [B, S] and returns_to_go [B] give [B, S + 1], row i = (obs[i], returns_to_go[i] / scale).
    # HINT: torch.cat along dim=1 needs both parts 2-D: returns_to_go.unsqueeze(1) is [B, 1]; cast it to
    #   obs.dtype.
    return torch.cat([obs, (returns_to_go.to(obs.dtype) / scale).unsqueeze(1)], dim=1)
    # END SOLUTION


def rcbc_loss(policy: GaussianPolicy, obs: torch.Tensor, returns_to_go: torch.Tensor, act: torch.Tensor,
              scale: float) -> torch.Tensor:
    """- mean_i log pi(a_i | [s_i, R_i / c]).

    Args:
        policy: `policy.log_prob(inputs [B, S + 1], act) -> [B]`.
        obs: [B, S]; returns_to_go: [B]; act: [B, A]; scale: c.
    Returns:
        A scalar tensor.
    """
    # BEGIN SOLUTION
    # TASK (Part 9b, HOMEWORK.md section 9): the return-conditioned BC loss, -(1/B) sum_i log pi(a_i | [s_i, R_i / c]),
    # with the inputs from condition_on_return (Part 9a). Return a scalar tensor.
    # HINT: policy.log_prob takes the conditioned inputs [B, S + 1] in place of the observations.
    return -policy.log_prob(condition_on_return(obs, returns_to_go, scale), act).mean()
    # END SOLUTION


@dataclass
class RCBCConfig:
    return_scale: float = 100.0  # c: returns-to-go are divided by it before they reach the network
    target_return: float = 0.0   # R_target at test time (0: the goal at once, more than any episode gets)
    hidden: int = 256
    layers: int = 2
    lr: float = 3e-4
    batch_size: int = 256


class RCBC:
    def __init__(self, obs_dim: int, act_dim: int, config: RCBCConfig, device: str | torch.device = "cpu"):
        self.config, self.device = config, torch.device(device)
        self.policy = GaussianPolicy(obs_dim + 1, act_dim, config.hidden, config.layers).to(self.device)
        self.policy_optimizer = adam(self.policy, config.lr)

    def sampler(self, data: Transitions, seed: int) -> BatchSampler:
        returns = discounted_returns_to_go(data.rewards, data.episode_ends, 1.0)
        return BatchSampler(data, self.config.batch_size, seed, self.device, returns=np.asarray(returns))

    def update(self, batch: Batch) -> dict[str, float]:
        loss = rcbc_loss(self.policy, batch.observations, batch.returns, batch.actions, self.config.return_scale)
        self.policy_optimizer.zero_grad()
        loss.backward()
        self.policy_optimizer.step()
        return {"policy_loss": loss.item()}

    def policy_input(self, obs: torch.Tensor, received: torch.Tensor) -> torch.Tensor:
        """What the policy sees at test time: the target return less the rewards received so far."""
        return condition_on_return(obs, self.config.target_return - received, self.config.return_scale)

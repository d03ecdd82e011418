"""Implicit Q-learning (HOMEWORK.md section 3). Kostrikov, Nair & Levine, 2021.

IQL never evaluates Q on an action outside the dataset. V(s) is fitted by expectile regression to the
target Q of the data's actions, so for expectile tau > 0.5 it approaches the value of the best action the
data shows in s; Q is fitted by TD to r + gamma V(s'); the policy is extracted by advantage weighting:

    L_V  = E_D [ L_tau( min(Q1', Q2')(s, a) - V(s) ) ],   L_tau(u) = |tau - 1[u < 0]| u^2
    y    = r + gamma (1 - terminal) V(s')                  (no gradient)
    L_Q  = E_D [ (Q1(s, a) - y)^2 ] + E_D [ (Q2(s, a) - y)^2 ]
    L_pi = - E_D [ min(exp((min(Q1', Q2')(s, a) - V(s)) / alpha), w_max) log pi(a | s) ]
    theta' <- (1 - tau_target) theta' + tau_target theta     (target Q networks Q1', Q2')

TD backups carry value across trajectories: this is what lets IQL stitch.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch

from awr import awr_weights, weighted_bc_loss  # noqa: F401 (for the parts you write)
from offrl.data import Batch, BatchSampler, Transitions
from offrl.networks import GaussianPolicy, TwinQ, ValueNet, adam


def expectile_loss(diff: torch.Tensor, expectile: float) -> torch.Tensor:
    """Asymmetric squared loss of expectile regression, elementwise.

        L_tau(u) = |tau - 1[u < 0]| * u^2,   u = target - prediction

    With tau > 0.5 an underestimate (u > 0) costs more than an overestimate, so the fitted V(s) moves
    toward the upper expectile of Q(s, a) over the data's actions. tau = 0.5 gives half the squared error.

    Args:
        diff: u, any shape.
        expectile: tau in (0, 1).
    Returns:
        The elementwise loss, same shape as diff (no reduction).
    """
    # TODO (Part 3a, HOMEWORK.md section 3): the expectile loss L_tau(u) = |tau - 1[u < 0]| u^2, elementwise,
    # with u = diff (any shape) and tau = expectile: u^2 weighted by tau where u >= 0 and by (1 - tau) where
    # u < 0. Return a tensor of diff's shape (no mean, no sum).
    # HINT: (diff < 0) is a bool tensor: cast it to diff's dtype with .to(diff.dtype) before the arithmetic, or
    #   pick the weight with torch.where(diff < 0, 1 - expectile, expectile).
    raise NotImplementedError("Part 3a (expectile_loss) is not implemented yet: see HOMEWORK.md section 3.")


def iql_value_loss(v: torch.Tensor, target_q: torch.Tensor, expectile: float) -> torch.Tensor:
    """mean( L_tau(target_q - v) ).

    Args:
        v: [B] V(s), with gradient; target_q: [B] min of the target Qs at the data's (s, a), no gradient.
    Returns:
        A scalar tensor.
    """
    # TODO (Part 3b, HOMEWORK.md section 3): the value loss L_V = mean over the batch of L_tau(target_q - v)
    # (L_tau: Part 3a, tau = expectile), with v = V(s) [B] (with gradient) and target_q = min(Q1', Q2')(s, a)
    # [B]. Return a scalar tensor.
    # HINT: u is target minus prediction (target_q - v, not v - target_q); call your expectile_loss on it and
    #   average with .mean().
    raise NotImplementedError("Part 3b (iql_value_loss) is not implemented yet: see HOMEWORK.md section 3.")


def iql_q_target(rewards: torch.Tensor, terminals: torch.Tensor, next_v: torch.Tensor,
                 gamma: float) -> torch.Tensor:
    """y = r + gamma * (1 - terminal) * V(s'), detached.

    Args:
        rewards, terminals, next_v: [B] (terminals as 0/1 floats or bools).
    Returns:
        [B] TD targets with no gradient. A timeout is not a terminal: it still bootstraps.
    """
    # TODO (Part 3c, HOMEWORK.md section 3): the TD target y = r + gamma (1 - terminal) V(s') for each
    # transition, from rewards, terminals (0/1 floats or bools) and next_v = V(s'), all [B]. Return [B], with
    # no gradient. A timeout is not a terminal: it still bootstraps (HOMEWORK.md section 0, data).
    # HINT: 1 - a bool tensor fails in torch: cast terminals with .to(next_v.dtype) first. End with .detach()
    #   (or compute under torch.no_grad()).
    raise NotImplementedError("Part 3c (iql_q_target) is not implemented yet: see HOMEWORK.md section 3.")


def iql_q_loss(q1: torch.Tensor, q2: torch.Tensor, q_target: torch.Tensor) -> torch.Tensor:
    """mean((q1 - y)^2) + mean((q2 - y)^2).

    Args:
        q1, q2: [B] the two critics at the data's (s, a); q_target: [B] the TD target y.
    Returns:
        A scalar tensor.
    """
    # TODO (Part 3d, HOMEWORK.md section 3): the critics' loss L_Q = mean_i (Q1_i - y_i)^2 + mean_i (Q2_i - y_i)^2
    # with q1, q2 [B] the two critics at the data's (s, a) and y = q_target [B]. Return a scalar tensor.
    # HINT: one mean squared error per critic, and their sum (not their average).
    raise NotImplementedError("Part 3d (iql_q_loss) is not implemented yet: see HOMEWORK.md section 3.")


@torch.no_grad()
def soft_update(target: torch.nn.Module, source: torch.nn.Module, tau: float) -> None:
    """Polyak averaging in place: theta' <- (1 - tau) theta' + tau theta, for every parameter."""
    # TODO (Part 3e, HOMEWORK.md section 3): Polyak averaging, theta' <- (1 - tau) theta' + tau theta, for every
    # parameter theta' of target and the matching parameter theta of source (same architecture, same order).
    # In place: the target's own parameter tensors change, source stays as it is, nothing is returned.
    # HINT: zip(target.parameters(), source.parameters()) pairs them up. The function runs under no_grad, so
    #   in-place ops work: mul_ by (1 - tau), then add_ the source parameter with alpha=tau (or lerp_).
    raise NotImplementedError("Part 3e (soft_update) is not implemented yet: see HOMEWORK.md section 3.")


@dataclass
class IQLConfig:
    gamma: float = 0.99
    expectile: float = 0.7      # tau of L_tau
    temperature: float = 1 / 3  # alpha (IQL's beta = 1 / alpha)
    max_weight: float = 100.0
    tau: float = 0.005          # target network update rate
    hidden: int = 256
    layers: int = 2
    lr: float = 3e-4
    batch_size: int = 256


class IQL:
    def __init__(self, obs_dim: int, act_dim: int, config: IQLConfig, device: str | torch.device = "cpu"):
        self.config, self.device = config, torch.device(device)
        self.policy = GaussianPolicy(obs_dim, act_dim, config.hidden, config.layers).to(self.device)
        self.value = ValueNet(obs_dim, config.hidden, config.layers).to(self.device)
        self.q = TwinQ(obs_dim, act_dim, config.hidden, config.layers).to(self.device)
        self.q_target = copy.deepcopy(self.q).requires_grad_(False)
        self.policy_optimizer = adam(self.policy, config.lr)
        self.value_optimizer = adam(self.value, config.lr)
        self.q_optimizer = adam(self.q, config.lr)

    def sampler(self, data: Transitions, seed: int) -> BatchSampler:
        return BatchSampler(data, self.config.batch_size, seed, self.device)

    def update(self, batch: Batch) -> dict[str, float]:
        """One IQL step, in the official order: V, then the policy with the new V, then Q, then targets."""
        # cfg = self.config
        # s, a, r, s_next, done = (batch.observations, batch.actions, batch.rewards,
        #                          batch.next_observations, batch.terminals)
        # TODO (Part 3f, HOMEWORK.md section 3): one IQL update on the batch: the four steps of section 3, in the
        # order of section 0, each minimizing its loss with one step of its own optimizer.
        # (1) V: L_V (Part 3b, tau = cfg.expectile) with target_q = min(Q1', Q2')(s, a) from the target critics
        #     self.q_target, no gradient into them; optimizer self.value_optimizer.
        # (2) policy, with the V just updated: A = target_q - V(s), no gradient; w = the AWR weights (Part 2c,
        #     cfg.temperature, cfg.max_weight); L_pi = weighted BC (Part 2d); optimizer self.policy_optimizer.
        # (3) Q, with the V just updated: y = r + gamma (1 - terminal) V(s') (Part 3c, cfg.gamma) and L_Q
        #     (Part 3d) of the critics self.q at (s, a); optimizer self.q_optimizer.
        # (4) soft update of both target critics self.q_target toward self.q at rate cfg.tau (Part 3e).
        # Uncomment the given lines above (they unpack the batch) and the return below (it reports value_loss,
        # policy_loss, q_loss, the mean of the weights and the mean of target_q: define those names).
        # HINT: one optimizer step: the optimizer's zero_grad(), the loss's backward(), the optimizer's step().
        #   Compute target_q, the advantages and V(s') under torch.no_grad().
        # HINT: self.q_target(s, a) and self.q(s, a) each return the pair (Q1, Q2), each [B]; torch.min of the two
        #   is elementwise. Call self.value(s) again after the V step: the policy step needs the new V.
        raise NotImplementedError("Part 3f (IQL.update) is not implemented yet: see HOMEWORK.md section 3.")
        # return {"value_loss": value_loss.item(), "policy_loss": policy_loss.item(), "q_loss": q_loss.item(),
        #         "mean_weight": weights.mean().item(), "mean_target_q": target_q.mean().item()}

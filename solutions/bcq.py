"""Batch-constrained deep Q-learning for continuous actions. Fujimoto, Meger & Precup, 2019 (as in the
authors' code, github.com/sfujim/BCQ).

An actor-critic trained on the data alone overestimates the actions the data never shows. BCQ only ever
evaluates actions close to the data's: a generative model G_omega(s) of the behavior's actions proposes
them, a small perturbation xi_phi nudges each within [-Phi, Phi], and the critic picks the best of n:

    G_omega = (E, D), a conditional VAE:   E(s, a) -> (mu, sigma),   z = mu + sigma eps,   a_rec = D(s, z)
    L_VAE   = E_D [ |a_rec - a|^2 ] + 0.5 KL( N(mu, sigma^2) || N(0, I) )
    a~(s)   = clip( a_G + xi_phi(s, a_G), -1, 1 ),   a_G = D(s, z), z ~ clip(N(0, I), -0.5, 0.5),
              xi_phi(s, a) = Phi tanh(f_phi(s, a)) in [-Phi, Phi]
    Q_lam   = lambda min(Q1', Q2') + (1 - lambda) max(Q1', Q2')               (soft clipped double Q)
    y       = r + gamma (1 - terminal) max_j Q_lam(s', a_j),   a_j = a~'(s'), j = 1..n    (no gradient)
    L_Qi    = E_D [ (Q_i(s, a) - y)^2 ]                                        (i = 1, 2)
    L_xi    = - E_s [ Q1(s, a~(s)) ]                                           (trains xi_phi only)
    theta' <- (1 - tau) theta' + tau theta    (target critics Q1', Q2' and target perturbation xi_phi')
    pi(s)   = argmax_{a_j} Q1(s, a_j),   a_j = a~(s), j = 1..n

a~' is a~ with the target perturbation xi_phi'. Phi is BCQ's one constraint: Phi = 0 gives an argmax over
actions the VAE proposes (close to behavior cloning's with the best of n), Phi = 2 lets xi reach any action
of [-1, 1]^A (an unconstrained actor-critic). lambda = 1 is the clipped double-Q target of TD3; BCQ's 0.75
keeps some of the max to penalize uncertainty less harshly.

The policy's deterministic action (`BCQPolicy.act(obs)`, what evaluation runs) decodes a fixed set of n
latents, the same for every state: `fixed_latents(n, latent_dim)`, n draws of clip(N(0, I), -0.5, 0.5) from
a generator seeded with the constant LATENT_SEED. So an evaluation never draws from torch's global random
stream (training's numbers do not depend on how often it evaluates), and each row's action depends on that
row alone (the kit's evaluation runs episodes in fixed rows of one batch). The authors draw fresh latents at
every decision (`act(obs, deterministic=False)` does).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
from torch import nn

from offrl.data import Batch, BatchSampler, Transitions
from offrl.networks import TwinQ, adam, mlp

LATENT_CLIP = 0.5  # |z| at most this when sampling from the prior: D is only trusted near the data's codes
LOG_SIGMA_MIN, LOG_SIGMA_MAX = -4.0, 15.0  # the encoder's log sigma, clamped as in the authors' code
LATENT_SEED = 0  # the fixed latents of the deterministic policy


def vae_loss(reconstruction: torch.Tensor, act: torch.Tensor, mu: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """BCQ's VAE loss, as in the authors' code (HOMEWORK.md section 12):

        L_VAE = mean_{b, j} (D(s, z)_bj - a_bj)^2 + 0.5 KL,
        KL    = mean_{b, l} -0.5 (1 + log sigma_bl^2 - mu_bl^2 - sigma_bl^2)    (KL to N(0, I), averaged)

    Args:
        reconstruction: [B, A] D(s, z) with z = mu + sigma eps; act: [B, A] the data's actions;
        mu, sigma: [B, L] the encoder's mean and standard deviation at (s, a).
    Returns:
        A scalar tensor, with the gradient of every input.
    """
    # BEGIN SOLUTION
    # TASK (Part 12a, HOMEWORK.md section 12): the reconstruction's squared error averaged over the batch and the
    # action's dimensions, plus half the KL divergence of N(mu, sigma^2) from N(0, I), itself averaged (not summed)
    # over the batch and the latent dimensions. Return a scalar tensor.
    # HINT: log sigma^2 is sigma.pow(2).log(); both means are plain .mean() over every element.
    kl = (-0.5 * (1 + sigma.pow(2).log() - mu.pow(2) - sigma.pow(2))).mean()
    return (reconstruction - act).pow(2).mean() + 0.5 * kl
    # END SOLUTION


def perturbed_action(act: torch.Tensor, raw: torch.Tensor, phi: float) -> torch.Tensor:
    """a~ = clip(a + xi, -1, 1) with xi = Phi tanh(raw) in [-Phi, Phi]^A (HOMEWORK.md section 12).

    Args:
        act: [B, A] the actions to perturb (the VAE's samples); raw: [B, A] the perturbation network's output
        f_phi(s, a); phi: Phi >= 0, the largest change of each action dimension.
    Returns:
        [B, A] the perturbed actions, in the action box [-1, 1]^A, with the gradient of raw (and act).
    """
    # BEGIN SOLUTION
    # TASK (Part 12b, HOMEWORK.md section 12): squash raw into [-Phi, Phi] with Phi tanh, add it to the action,
    # then clip the sum to [-1, 1]. [B, A].
    # HINT: torch.tanh, then .clamp(-1.0, 1.0) on the sum (not on xi).
    return (act + phi * torch.tanh(raw)).clamp(-1.0, 1.0)
    # END SOLUTION


def bcq_target(rewards: torch.Tensor, terminals: torch.Tensor, next_q1: torch.Tensor, next_q2: torch.Tensor,
               gamma: float, lam: float) -> torch.Tensor:
    """BCQ's TD target with the soft clipped double Q (HOMEWORK.md section 12):

        Q_lam = lambda min(Q1', Q2') + (1 - lambda) max(Q1', Q2')       (per sampled action)
        y     = r + gamma (1 - terminal) max_j Q_lam(s', a_j)            (no gradient)

    Args:
        rewards, terminals: [B] (terminals as 0/1 floats or bools).
        next_q1, next_q2: [B, n] the target critics at the n perturbed sampled actions a_j of each s'.
        gamma: the discount; lam: lambda in [0, 1].
    Returns:
        [B] TD targets with no gradient.
    """
    # BEGIN SOLUTION
    # TASK (Part 12c, HOMEWORK.md section 12): for each of the n samples the lambda-weighted mix of the two
    # critics' min and max, then the best of the n per state, then the TD target; detached, [B].
    # HINT: torch.min / torch.max of two tensors are elementwise; .max(dim=1).values picks the best sample.
    #   Cast terminals with .to(rewards.dtype) so that bools work too.
    mixed = lam * torch.min(next_q1, next_q2) + (1.0 - lam) * torch.max(next_q1, next_q2)
    return (rewards + gamma * (1.0 - terminals.to(rewards.dtype)) * mixed.max(dim=1).values).detach()
    # END SOLUTION


def fixed_latents(n: int, latent_dim: int, seed: int = LATENT_SEED) -> torch.Tensor:
    """[n, L] n draws of clip(N(0, I), -0.5, 0.5) from their own generator: the same set at every call."""
    generator = torch.Generator().manual_seed(seed)
    return torch.randn(n, latent_dim, generator=generator).clamp(-LATENT_CLIP, LATENT_CLIP)


class ConditionalVAE(nn.Module):
    """G_omega: encoder E(s, a) -> (mu, sigma), decoder D(s, z) -> a in (-1, 1)^A (a tanh)."""

    def __init__(self, obs_dim: int, act_dim: int, latent_dim: int, hidden: int = 256, layers: int = 2):
        super().__init__()
        self.latent_dim = latent_dim
        self.encoder = mlp(obs_dim + act_dim, 2 * latent_dim, hidden, layers)
        self.decoder = mlp(obs_dim + latent_dim, act_dim, hidden, layers)

    def encode(self, obs: torch.Tensor, act: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(mu, sigma), each [B, L]."""
        mu, log_sigma = self.encoder(torch.cat([obs, act], dim=-1)).chunk(2, dim=-1)
        return mu, log_sigma.clamp(LOG_SIGMA_MIN, LOG_SIGMA_MAX).exp()

    def decode(self, obs: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """D(s, z): [B, A]."""
        return torch.tanh(self.decoder(torch.cat([obs, z], dim=-1)))

    def prior_sample(self, rows: int, like: torch.Tensor) -> torch.Tensor:
        """[rows, L] z ~ clip(N(0, I), -0.5, 0.5), from torch's global generator (training's samples)."""
        z = torch.randn(rows, self.latent_dim, device=like.device, dtype=like.dtype)
        return z.clamp(-LATENT_CLIP, LATENT_CLIP)

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(D(s, mu + sigma eps), mu, sigma) with eps ~ N(0, I), reparameterized."""
        mu, sigma = self.encode(obs, act)
        return self.decode(obs, mu + sigma * torch.randn_like(sigma)), mu, sigma


class Perturbation(nn.Module):
    """a~ = clip(a + xi_phi(s, a), -1, 1), xi_phi = Phi tanh(f_phi(s, a)) in [-Phi, Phi]^A."""

    def __init__(self, obs_dim: int, act_dim: int, phi: float, hidden: int = 256, layers: int = 2):
        super().__init__()
        self.phi = phi
        self.net = mlp(obs_dim + act_dim, act_dim, hidden, layers)

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return perturbed_action(act, self.net(torch.cat([obs, act], dim=-1)), self.phi)


class BCQPolicy(nn.Module):
    """pi(s) = argmax_j Q1(s, a~_j): the VAE (only its decoder acts; the encoder comes along so that the policy's
    state is all that acting and training need), the perturbation and the twin critic, shared with the agent."""

    def __init__(self, vae: ConditionalVAE, perturbation: Perturbation, q: TwinQ, num_samples: int):
        super().__init__()
        self.vae, self.perturbation, self.q = vae, perturbation, q
        # not saved with the policy: rebuilt from LATENT_SEED, the same for every policy of this size
        self.register_buffer("latents", fixed_latents(num_samples, vae.latent_dim), persistent=False)

    def candidates(self, obs: torch.Tensor, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(a_G, a~) at matching rows of obs [N, S] and z [N, L]: the decoded and the perturbed actions."""
        decoded = self.vae.decode(obs, z)
        return decoded, self.perturbation(obs, decoded)

    @torch.no_grad()
    def act(self, obs: torch.Tensor, deterministic: bool = True) -> torch.Tensor:
        """[B, A] the best by Q1 of n perturbed decoded actions of each state. Deterministic: the fixed latents
        (`self.latents`, the same n for every row; no draw from torch's global generator); else n fresh ones
        per row, as in the authors' code."""
        rows, n = obs.shape[0], self.latents.shape[0]
        repeated = obs.repeat_interleave(n, dim=0)  # row b's candidates are rows b*n .. b*n + n - 1
        if deterministic:
            z = self.latents.to(obs.dtype).repeat(rows, 1)
        else:
            z = self.vae.prior_sample(rows * n, obs)
        _, actions = self.candidates(repeated, z)
        best = self.q.q1(repeated, actions).view(rows, n).argmax(dim=1)
        return actions.view(rows, n, -1)[torch.arange(rows, device=obs.device), best]


@dataclass
class BCQConfig:
    gamma: float = 0.99
    tau: float = 0.005          # target critics' and target perturbation's update rate
    lam: float = 0.75           # lambda of the soft clipped double-Q target
    phi: float = 0.05           # Phi, the largest perturbation of each action dimension (actions in [-1, 1])
    num_samples: int = 10       # n sampled actions per state, in the target and in the policy's argmax
    latent_dim: int = 0         # the VAE's latent size; 0: twice the action's, as in the authors' code
    hidden: int = 256
    layers: int = 2
    lr: float = 3e-4            # every network's Adam step size (the VAE's too)
    batch_size: int = 256


class BCQ:
    def __init__(self, obs_dim: int, act_dim: int, config: BCQConfig, device: str | torch.device = "cpu"):
        self.config, self.device = config, torch.device(device)
        latent_dim = config.latent_dim or 2 * act_dim
        self.vae = ConditionalVAE(obs_dim, act_dim, latent_dim, config.hidden, config.layers).to(self.device)
        self.perturbation = Perturbation(obs_dim, act_dim, config.phi, config.hidden, config.layers).to(self.device)
        self.perturbation_target = copy.deepcopy(self.perturbation).requires_grad_(False)
        self.q = TwinQ(obs_dim, act_dim, config.hidden, config.layers).to(self.device)
        self.q_target = copy.deepcopy(self.q).requires_grad_(False)
        self.policy = BCQPolicy(self.vae, self.perturbation, self.q, config.num_samples).to(self.device)
        self.vae_optimizer = adam(self.vae, config.lr)
        self.perturbation_optimizer = adam(self.perturbation, config.lr)
        self.q_optimizer = adam(self.q, config.lr)

    def sampler(self, data: Transitions, seed: int) -> BatchSampler:
        return BatchSampler(data, self.config.batch_size, seed, self.device)

    def update(self, batch: Batch) -> dict[str, float]:
        """One BCQ step, in the authors' order: the VAE, the critics, the perturbation, then the targets."""
        cfg = self.config
        s, a, r, s_next, done = (batch.observations, batch.actions, batch.rewards,
                                 batch.next_observations, batch.terminals)
        B, n = a.shape[0], cfg.num_samples

        # (1) VAE step: reconstruct the data's actions, keep the codes near the prior.
        reconstruction, mu, sigma = self.vae(s, a)
        loss_vae = vae_loss(reconstruction, a, mu, sigma)
        self.vae_optimizer.zero_grad()
        loss_vae.backward()
        self.vae_optimizer.step()

        # (2) critic step: the best of n perturbed sampled actions at s', soft clipped double Q.
        with torch.no_grad():
            repeated = s_next.repeat_interleave(n, dim=0)  # state b's samples are rows b*n .. b*n + n - 1
            next_act = self.perturbation_target(repeated, self.vae.decode(repeated, self.vae.prior_sample(B * n, s)))
            next_q1, next_q2 = self.q_target(repeated, next_act)
            y = bcq_target(r, done, next_q1.view(B, n), next_q2.view(B, n), cfg.gamma, cfg.lam)
        q1, q2 = self.q(s, a)
        q_loss = (q1 - y).pow(2).mean() + (q2 - y).pow(2).mean()
        self.q_optimizer.zero_grad()
        q_loss.backward()
        self.q_optimizer.step()

        # (3) perturbation step: move each sampled action (within Phi) toward a higher Q1.
        with torch.no_grad():
            sampled = self.vae.decode(s, self.vae.prior_sample(B, s))
        q_policy = self.q.q1(s, self.perturbation(s, sampled))
        actor_loss = -q_policy.mean()
        self.perturbation_optimizer.zero_grad()
        actor_loss.backward()
        self.perturbation_optimizer.step()

        # (4) Polyak update of the target critics and the target perturbation.
        with torch.no_grad():
            for target, source in ((self.q_target, self.q), (self.perturbation_target, self.perturbation)):
                for target_param, param in zip(target.parameters(), source.parameters()):
                    target_param.lerp_(param, cfg.tau)
            q_data = torch.min(q1, q2)
        return {"vae_loss": loss_vae.item(), "q_loss": q_loss.item(),
                "actor_loss": actor_loss.item(), "mean_q_data": q_data.mean().item(),
                "mean_q_policy": q_policy.mean().item(), "mean_target_q": y.mean().item()}

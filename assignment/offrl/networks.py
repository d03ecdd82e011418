"""The given networks: Gaussian policy with a tanh mean, state-value V(s), twin Q(s, a).

    pi(a|s) = N(a; tanh(mu_theta(s)), diag(exp(log_std))^2),  log_std a free vector (state-independent)
"""

from __future__ import annotations

import math

import torch
from torch import nn

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


def mlp(in_dim: int, out_dim: int, hidden: int, layers: int = 2) -> nn.Sequential:
    dims = [in_dim] + [hidden] * layers
    blocks = []
    for a, b in zip(dims[:-1], dims[1:]):
        blocks += [nn.Linear(a, b), nn.ReLU(inplace=True)]  # in place: no extra [B, hidden] tensor per layer
    return nn.Sequential(*blocks, nn.Linear(dims[-1], out_dim))


class GaussianPolicy(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 256, layers: int = 2):
        super().__init__()
        self.mean_net = mlp(obs_dim, act_dim, hidden, layers)
        self.log_std = nn.Parameter(torch.zeros(act_dim))

    def mean(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.mean_net(obs))

    def std(self) -> torch.Tensor:
        return self.log_std.clamp(LOG_STD_MIN, LOG_STD_MAX).exp()

    def log_prob(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """log pi(a|s), summed over action dimensions: [B]."""
        log_std = self.log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)
        return _standard_log_density((act - self.mean(obs)) / log_std.exp(), log_std)

    def noise(self, obs: torch.Tensor) -> torch.Tensor:
        """eps ~ N(0, I), [B, A]: every sampled action's randomness (the grader swaps it for known values)."""
        return torch.randn(obs.shape[0], self.log_std.shape[0], device=obs.device, dtype=obs.dtype)

    def sample(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """a ~ pi(.|s) by reparameterization, a = mean(s) + std * eps (gradient flows into the policy), and
        log pi(a|s): ([B, A], [B]). Not clipped to [-1, 1], so that log pi is the density of a itself."""
        log_std = self.log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)
        eps = self.noise(obs)
        return self.mean(obs) + log_std.exp() * eps, _standard_log_density(eps, log_std)

    @torch.no_grad()
    def act(self, obs: torch.Tensor, deterministic: bool = True) -> torch.Tensor:
        if deterministic:
            return self.mean(obs)
        return self.sample(obs)[0].clamp(-1.0, 1.0)


def _standard_log_density(z: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    """log N(a; mu, diag(std^2)) summed over the action's dimensions, from z = (a - mu) / std: [B]."""
    return (-0.5 * z.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)


class ValueNet(nn.Module):
    def __init__(self, obs_dim: int, hidden: int = 256, layers: int = 2):
        super().__init__()
        self.net = mlp(obs_dim, 1, hidden, layers)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """V(s): [B]."""
        return self.net(obs).squeeze(-1)


class QNet(nn.Module):
    """One Q(s, a) network (fitted Q evaluation's critic): `forward(obs, act)` returns [B]."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 256, layers: int = 2):
        super().__init__()
        self.net = mlp(obs_dim + act_dim, 1, hidden, layers)

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([obs, act], dim=-1)).squeeze(-1)


class EnsembleLinear(nn.Module):
    """`members` independent linear layers evaluated in one batched matmul: [M, B, in] -> [M, B, out]."""

    def __init__(self, members: int, in_dim: int, out_dim: int):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(members, in_dim, out_dim))
        self.bias = nn.Parameter(torch.empty(members, 1, out_dim))
        bound = 1.0 / math.sqrt(in_dim)  # nn.Linear's default initialization, per member
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class TwinQ(nn.Module):
    """Two independent Q(s, a) networks computed together. `forward` returns (q1, q2), each [B]."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 256, layers: int = 2):
        super().__init__()
        dims = [obs_dim + act_dim] + [hidden] * layers
        blocks = []
        for a, b in zip(dims[:-1], dims[1:]):
            blocks += [EnsembleLinear(2, a, b), nn.ReLU(inplace=True)]
        self.net = nn.Sequential(*blocks, EnsembleLinear(2, dims[-1], 1))

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat([obs, act], dim=-1).unsqueeze(0).expand(2, -1, -1)
        q = self.net(x).squeeze(-1)
        return q[0], q[1]

    def q1(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return self(obs, act)[0]

    def q2(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return self(obs, act)[1]


def adam(module: nn.Module, lr: float) -> torch.optim.Adam:
    """Adam (Kingma & Ba, 2015) over a module's parameters with torch's defaults, on torch's fused kernel
    (the kit's optimizer for every network)."""
    return torch.optim.Adam(module.parameters(), lr=lr, fused=True)

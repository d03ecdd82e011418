"""Deterministic evaluation of a policy on the dataset's task, and the D4RL-style normalized score.

    normalized score = 100 * (return - random return) / (reference return - random return)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from offrl.data import Normalizer


@dataclass
class Evaluation:
    returns: np.ndarray             # [episodes]
    successes: np.ndarray           # [episodes] bool
    paths: list[np.ndarray] = field(default_factory=list)  # per episode, [T+1, 2] positions (x, y)

    @property
    def mean_return(self) -> float:
        return float(self.returns.mean())

    @property
    def success_rate(self) -> float:
        return float(self.successes.mean())


def normalized_score(mean_return: float, ref_min: float, ref_max: float) -> float:
    return 100.0 * (mean_return - ref_min) / (ref_max - ref_min)


def rollout(env, act, episodes: int, seed: int) -> Evaluation:
    """Run `act(obs) -> action` for whole episodes; episode i is reset with seed `seed + i`."""
    returns, successes, paths = [], [], []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        path, total, success, done = [obs[:2].copy()], 0.0, False, False
        while not done:
            obs, reward, terminated, truncated, info = env.step(act(obs))
            path.append(obs[:2].copy())
            total += reward
            success = success or bool(info.get("success", terminated))
            done = terminated or truncated
        returns.append(total)
        successes.append(success)
        paths.append(np.asarray(path))
    return Evaluation(np.asarray(returns), np.asarray(successes), paths)


def evaluate_policy(policy: torch.nn.Module, env, normalizer: Normalizer, episodes: int, seed: int,
                    device: torch.device | str = "cpu") -> Evaluation:
    """The policy's deterministic action (its mean) on normalized observations, as in training."""
    def act(obs: np.ndarray) -> np.ndarray:
        x = torch.as_tensor(normalizer(obs), device=device).unsqueeze(0)
        return policy.act(x, deterministic=True).squeeze(0).cpu().numpy()

    was_training = policy.training
    policy.eval()
    try:
        return rollout(env, act, episodes, seed)
    finally:
        policy.train(was_training)

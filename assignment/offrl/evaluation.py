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
    rewards: list[np.ndarray] = field(default_factory=list)  # per episode, [T] rewards
    initial_observations: np.ndarray | None = None  # [episodes, S]

    @property
    def mean_return(self) -> float:
        return float(self.returns.mean())

    @property
    def success_rate(self) -> float:
        return float(self.successes.mean())

    def discounted_returns(self, gamma: float) -> np.ndarray:
        """[episodes] sum_t gamma^t r_t of each episode."""
        return np.array([np.sum(r * gamma ** np.arange(len(r))) for r in self.rewards])


def normalized_score(mean_return: float, ref_min: float, ref_max: float) -> float:
    return 100.0 * (mean_return - ref_min) / (ref_max - ref_min)


def rankdata(x) -> np.ndarray:
    """Ranks from 0, ties sharing their mean rank."""
    x = np.asarray(x, dtype=float)
    order = np.argsort(x, kind="stable")
    ranks = np.empty(len(x))
    ranks[order] = np.arange(len(x))
    for value in np.unique(x):
        tied = x == value
        ranks[tied] = ranks[tied].mean()
    return ranks


def spearman(a, b) -> float:
    """Spearman's rank correlation; 0 where either side is constant."""
    ra, rb = rankdata(a), rankdata(b)
    if ra.std() == 0 or rb.std() == 0:
        return 0.0
    return float(np.corrcoef(ra, rb)[0, 1])


EVAL_ENVS = 10  # episodes run side by side in an evaluation: each a MuJoCo env, made once per training run


def run_episodes(envs: list, act, episodes: int, seed: int) -> Evaluation:
    """Whole episodes, `len(envs)` at a time; episode i is reset with seed `seed + i`.

    `act(obs [n, S], episode [n], received [n]) -> actions [n, A]` is called once per decision with the
    observations of the n episodes still running, their indices (in episode order) and the rewards each has
    received so far."""
    returns, successes = np.zeros(episodes), np.zeros(episodes, dtype=bool)
    paths: list[np.ndarray] = []
    rewards: list[np.ndarray] = []
    initial = []
    for first in range(0, episodes, len(envs)):
        wave = dict(zip(range(first, min(first + len(envs), episodes)), envs))
        obs = {i: env.reset(seed=seed + i)[0] for i, env in wave.items()}
        initial += [obs[i] for i in wave]
        trace = {i: [o[:2].copy()] for i, o in obs.items()}
        received = {i: [] for i in wave}
        while obs:
            running = list(obs)
            actions = act(np.stack([obs[i] for i in running]), np.asarray(running), returns[running])
            for i, action in zip(running, actions):
                obs[i], reward, terminated, truncated, info = wave[i].step(action)
                trace[i].append(obs[i][:2].copy())
                received[i].append(reward)
                returns[i] += reward
                successes[i] |= bool(info.get("success", False))  # an env without a goal never succeeds
                if terminated or truncated:
                    del obs[i]
        paths += [np.asarray(trace[i]) for i in wave]
        rewards += [np.asarray(received[i], dtype=np.float64) for i in wave]
    return Evaluation(returns, successes, paths, rewards, np.stack(initial))


def rollout(env, act, episodes: int, seed: int) -> Evaluation:
    """Episodes one after another in one env, `act(obs [S]) -> action [A]`; episode i is reset with seed `seed + i`."""
    return run_episodes([env], lambda obs, _, __: act(obs[0])[None], episodes, seed)


def evaluate_policy(policy: torch.nn.Module, envs, normalizer: Normalizer, episodes: int, seed: int,
                    device: torch.device | str = "cpu", policy_input=None) -> Evaluation:
    """The policy's deterministic action (its mean) on normalized observations, as in training, with all
    running episodes in one batch.

    `policy_input(obs [n, S], received [n]) -> [n, S']`, given, makes the policy's input from the normalized
    observations and the rewards each episode has received so far (a return-conditioned policy's target).

    `envs`: one env or a list of up to EVAL_ENVS (`make_eval_envs`). The policy always gets EVAL_ENVS rows,
    episode i in row i % EVAL_ENVS: a matrix kernel picks its blocking by the number of rows and may treat the
    last rows apart, so with a fixed count and a fixed row each episode's actions, and so its result, are
    the same however many envs run it and whichever episodes run beside it.
    """
    envs = list(envs) if isinstance(envs, (list, tuple)) else [envs]
    if not 1 <= len(envs) <= EVAL_ENVS:
        raise ValueError(f"evaluate_policy takes 1 to {EVAL_ENVS} envs, got {len(envs)}")
    rows = np.zeros((EVAL_ENVS, normalizer.mean.shape[-1]), dtype=np.float32)
    rewards_so_far = np.zeros(EVAL_ENVS, dtype=np.float32)

    def act(obs: np.ndarray, episode: np.ndarray, received: np.ndarray) -> np.ndarray:
        slot = episode % EVAL_ENVS
        rows[slot] = normalizer(obs)
        inputs = torch.as_tensor(rows, device=device)
        if policy_input is not None:
            rewards_so_far[slot] = received
            inputs = policy_input(inputs, torch.as_tensor(rewards_so_far, device=device))
        return policy.act(inputs, deterministic=True)[slot].cpu().numpy()

    was_training = policy.training
    policy.eval()
    try:
        return run_episodes(envs, act, episodes, seed)
    finally:
        policy.train(was_training)

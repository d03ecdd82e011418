"""Online fine-tuning's own pieces (HOMEWORK.md section 11, optional). Nair et al., 2020 (AWAC); Kostrikov et
al., 2021 (IQL, "online fine-tuning"); Ball et al., 2023 (RLPD, symmetric sampling).

Offline RL stops at the data; fine-tuning lets the offline agent act. Every environment step adds one
transition to an online buffer D_on, and every update learns from a batch that mixes D_on with the
offline data D at a fixed ratio (`offrl.finetune` runs the loop with these functions):

    a_t ~ pi(. | s_t)                                   (a sample: the exploration the offline data cannot give)
    D_on <- D_on + (s_t, a_t, r_t, s_t+1, terminal_t, timeout_t)
    batch = n_on rows of D_on + (B - n_on) rows of D,   n_on = round(f B) once |D_on| >= round(f B), else 0

The agent's update is the offline one, unchanged (IQL's here, `iql.py`): what changes is the data it sees.
A terminal (the episode really ended) stops the bootstrap; a timeout (the time limit cut it) does not, in
D_on as in D.
"""

from __future__ import annotations

import numpy as np
import torch

from offrl.data import Normalizer
from offrl.networks import GaussianPolicy


def online_count(online_size: int, batch_size: int, online_fraction: float, has_offline: bool) -> int:
    """How many of a batch's B rows come from the online buffer D_on: the switch from offline to online updates.

        n_on = round(f * B) with offline data D,   n_on = B from scratch (no D)
        n_on  if |D_on| >= n_on,  else 0

    Until D_on holds n_on transitions the batches come from D alone, so fine-tuning's first updates are
    offline ones; from scratch, 0 means that no update can run yet.

    Args:
        online_size: |D_on|, the transitions collected so far.
        batch_size: B.
        online_fraction: f in [0, 1], the share of each batch from D_on.
        has_offline: whether there is offline data D (False: online from scratch).
    Returns:
        n_on, a Python int in [0, B].
    """
    # BEGIN SOLUTION
    # TASK (Part 11a, HOMEWORK.md section 11): the number of the batch's rows drawn from D_on. With offline
    # data it is round(f * B) (Python's round), from scratch all B; and 0 while D_on holds fewer transitions
    # than that. Return a Python int.
    # HINT: int(round(online_fraction * batch_size)); compare online_size with it.
    wanted = int(round(online_fraction * batch_size)) if has_offline else batch_size
    return wanted if online_size >= wanted else 0
    # END SOLUTION


def mixed_batch(offline: torch.Tensor | None, online: torch.Tensor, batch_size: int, n_online: int,
                generator: torch.Generator) -> torch.Tensor:
    """B rows of transitions: n_on from D_on, then B - n_on from D, each drawn uniformly with replacement.

        i_on  ~ U{0, ..., |D_on| - 1}^(n_on)      then      i_off ~ U{0, ..., |D| - 1}^(B - n_on)
        batch = [D_on[i_on]; D[i_off]]

    Each draw is one `torch.randint(len(rows), (count,), generator=generator)` call, the online one first (a
    draw of 0 rows takes nothing from the generator, so it may be skipped or not).

    Args:
        offline: D as rows [N_off, W] (None from scratch; then n_online == batch_size).
        online: D_on as rows [N_on, W].
        batch_size: B; n_online: n_on (`online_count`).
        generator: the sampler's torch.Generator (both draws use it).
    Returns:
        [B, W]: the online rows first, then the offline ones.
    """
    # BEGIN SOLUTION
    # TASK (Part 11b, HOMEWORK.md section 11): draw n_on row indices of `online` uniformly with replacement,
    # then B - n_on of `offline`, each with one torch.randint(len(rows), (count,), generator=generator) call
    # (online first), and return the chosen rows stacked, the online ones first: [B, W].
    # HINT: rows[indices] picks rows; torch.cat([...]) stacks the two parts (skip a part of 0 rows, or not).
    parts = [online[torch.randint(len(online), (n_online,), generator=generator)]] if n_online else []
    if n_online < batch_size:
        parts.append(offline[torch.randint(len(offline), (batch_size - n_online,), generator=generator)])
    return torch.cat(parts)
    # END SOLUTION


@torch.no_grad()
def exploration_action(policy: GaussianPolicy, obs: torch.Tensor) -> torch.Tensor:
    """a_t ~ pi(. | s_t): the action the agent takes online, a sample of the policy (not its mean), no gradient.

    Args:
        policy: the agent's policy; `policy.act(obs, deterministic=False)` samples [B, A] for obs [B, S].
        obs: s_t, one normalized observation [S].
    Returns:
        [A], one sampled action.
    """
    # BEGIN SOLUTION
    # TASK (Part 11c, HOMEWORK.md section 11): one action sampled from pi(.|s_t) for the single observation
    # obs [S] (deterministic=False: evaluation uses the mean, exploration does not). Return [A].
    # HINT: the policy takes a batch: obs[None] is [1, S], and [0] takes the one row back out.
    return policy.act(obs[None], deterministic=False)[0]
    # END SOLUTION


def buffer_transition(normalizer: Normalizer, obs: np.ndarray, action: np.ndarray, reward: float,
                      next_obs: np.ndarray, terminated: bool, truncated: bool) -> tuple:
    """What one environment step adds to D_on, in the offline data's conventions:

        s = normalize(obs),  s' = normalize(next_obs)        (the inputs the offline agent learned on)
        terminal = terminated                              (the episode ended: no bootstrap from s')
        timeout  = truncated and not terminated            (the time limit cut it: bootstrap from s')

    Args:
        normalizer: the offline run's `Normalizer` (`normalizer(x)` normalizes an observation).
        obs, next_obs: the environment's raw observations [S] before and after the step.
        action: a_t [A]; reward: r_t; terminated, truncated: what `env.step` returned.
    Returns:
        (s, a, r, s', terminal, timeout): arrays [S], [A], [S], a float and two bools.
    """
    # BEGIN SOLUTION
    # TASK (Part 11d, HOMEWORK.md section 11): the transition as D_on stores it: both observations
    # normalized with `normalizer`, the reward as a float, terminal = terminated and timeout = truncated and
    # not terminated (a step that does both is a terminal). Return the 6-tuple (s, a, r, s', terminal, timeout).
    # HINT: bool(...) and float(...) make plain Python values.
    terminal = bool(terminated)
    return (normalizer(obs), np.asarray(action, np.float32), float(reward), normalizer(next_obs), terminal,
            bool(truncated) and not terminal)
    # END SOLUTION

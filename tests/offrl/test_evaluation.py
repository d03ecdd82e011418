"""Evaluation: episodes batched over several envs give each episode the result it gets alone."""

import numpy as np
import pytest
import torch

from offrl.data import Normalizer, load_metadata
from offrl.evaluation import EVAL_ENVS, evaluate_policy, normalized_score, rollout
from offrl.maze import PointMazeTask, make_task_env
from offrl.networks import GaussianPolicy
from offrl.train import make_eval_envs
from support import DATASET


def _same(a, b) -> None:
    assert np.array_equal(a.returns, b.returns) and np.array_equal(a.successes, b.successes)
    assert len(a.paths) == len(b.paths) and all(np.array_equal(p, q) for p, q in zip(a.paths, b.paths))


def _policy(hidden: int = 128, push_left: float = 0.0) -> GaussianPolicy:
    torch.manual_seed(1)
    policy = GaussianPolicy(4, 2, hidden)
    with torch.no_grad():
        policy.mean_net[-1].bias += torch.tensor([-push_left, 0.0])
    return policy


NORMALIZER = Normalizer(np.array([2.0, 1.0, 0.0, 0.0], np.float32), np.array([2.0, 2.0, 1.0, 1.0], np.float32))


@pytest.mark.slow
@pytest.mark.parametrize("hidden", [128, 256])
def test_batched_episodes_match_one_env_and_do_not_depend_on_each_other(hidden):
    """A random policy on the task (every episode runs its 120 decisions): 20 episodes on 10 envs, on one env
    one after another, and the first 7 alone, bit for bit."""
    metadata, policy = load_metadata(DATASET), _policy(hidden)
    batched = evaluate_policy(policy, make_eval_envs(metadata, 20), NORMALIZER, 20, seed=5)
    assert len(make_eval_envs(metadata, 20)) == EVAL_ENVS
    _same(batched, evaluate_policy(policy, make_eval_envs(metadata, 1), NORMALIZER, 20, seed=5))
    first = evaluate_policy(policy, make_eval_envs(metadata, 7), NORMALIZER, 7, seed=5)
    assert np.array_equal(first.returns, batched.returns[:7])
    assert all(np.array_equal(p, q) for p, q in zip(first.paths, batched.paths[:7]))
    assert all(len(p) == 121 for p in batched.paths) and not batched.successes.any()


def test_episodes_that_end_early_leave_the_batch_with_their_own_result():
    """Started next to the goal and pushed toward it, episodes end on different decisions: each has the
    return, success and path it has when run alone in the single-episode loop."""
    envs = [make_task_env(start_cell=(6, 3)) for _ in range(EVAL_ENVS)]
    policy = _policy(push_left=2.0)
    batched = evaluate_policy(policy, envs, NORMALIZER, 13, seed=0)
    lengths = {len(p) for p in batched.paths}
    assert batched.successes.any() and len(lengths) > 1, "the case must mix episode lengths"
    for i in range(13):  # episode i alone: the last of a one-env evaluation of i + 1 episodes
        alone = evaluate_policy(policy, envs[:1], NORMALIZER, i + 1, seed=0)
        assert alone.returns[i] == batched.returns[i] and alone.successes[i] == batched.successes[i]
        assert np.array_equal(alone.paths[i], batched.paths[i])
        assert batched.returns[i] == -(len(batched.paths[i]) - 1) + (1 if batched.successes[i] else 0)


def test_single_env_rollout_runs_episodes_in_order_with_their_seeds():
    env = make_task_env()
    calls = []

    def act(obs):
        calls.append(obs.shape)
        return np.zeros(2, np.float32)

    result = rollout(env, act, 2, seed=3)
    assert calls and all(shape == (4,) for shape in calls) and len(calls) == 240
    again = rollout(make_task_env(), lambda obs: np.zeros(2, np.float32), 2, seed=3)
    _same(result, again)
    assert np.array_equal(result.paths[0][0], make_task_env().reset(seed=3)[0][:2])
    assert normalized_score(-120.0, -120.0, -20.0) == 0.0


def test_evaluate_policy_rejects_more_envs_than_rows():
    with pytest.raises(ValueError, match="envs"):
        evaluate_policy(_policy(), [PointMazeTask()] * (EVAL_ENVS + 1), NORMALIZER, 1, seed=0)

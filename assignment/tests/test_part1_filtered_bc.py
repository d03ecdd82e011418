"""Part 1: filtered behavior cloning (HOMEWORK.md section 1)."""

import numpy as np
import torch

from conftest import transitions
from offrl.networks import GaussianPolicy


def test_part1a_trajectory_returns(student):
    rewards = np.array([1.0, 2.0, -1.0, 5.0, 0.5, 0.5], dtype=np.float32)
    ends = np.array([0, 1, 0, 1, 0, 1], dtype=bool)
    got = student.filtered_bc.trajectory_returns(rewards, ends)
    assert isinstance(got, np.ndarray) and got.shape == (3,), "one return per episode, shape [E]"
    assert np.allclose(got, [3.0, 4.0, 1.0]), "R(tau) = sum of the episode's rewards"


def test_part1a_single_step_episodes(student):
    got = student.filtered_bc.trajectory_returns(np.array([1.0, -2.0, 3.0]), np.array([True, True, True]))
    assert np.allclose(got, [1.0, -2.0, 3.0])


def test_part1b_keeps_whole_top_episodes_in_dataset_order(student):
    data = transitions([1, 2, 5, 2, 3, 1], ends=[1, 2, 4, 5])  # returns 3, 5, 5, 1
    kept = student.filtered_bc.filter_top_trajectories(data, 50)  # k = ceil(4 * 0.5) = 2
    assert kept.rewards.tolist() == [5, 2, 3], "keep episodes 1 and 2, whole, in dataset order"
    assert np.array_equal(kept.observations, data.observations[2:5])


def test_part1b_k_rounds_up_and_ties_go_to_the_earlier_episode(student):
    data = transitions([1, 2, 5, 2, 3, 1], ends=[1, 2, 4, 5])
    top = student.filtered_bc.filter_top_trajectories
    assert top(data, 25).rewards.tolist() == [5], "returns 5 and 5 tie: the earlier episode wins"
    assert top(data, 1).rewards.tolist() == [5], "k = max(1, ceil(E * p / 100)) is at least 1"
    assert len(top(data, 100)) == len(data)


def test_part1c_bc_loss_value_and_gradient(student):
    torch.manual_seed(0)
    policy = GaussianPolicy(3, 2, hidden=16)
    obs, act = torch.randn(5, 3), torch.rand(5, 2) * 2 - 1
    loss = student.filtered_bc.bc_loss(policy, obs, act)
    assert loss.shape == (), "a scalar"
    assert torch.allclose(loss, -policy.log_prob(obs, act).mean(), atol=1e-6), "-mean log pi(a|s)"
    loss.backward()
    assert policy.log_std.grad is not None, "the loss must reach the policy's parameters"

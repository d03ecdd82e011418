"""A small dynamics ensemble and the maze's own end of an episode, for the model-based methods' tests."""

import torch

from offrl import dynamics
from offrl.data import Normalizer

SMALL = dynamics.EnsembleConfig(members=4, elites=3, hidden=64, layers=2, steps=400)


def goal_rule(normalizer: Normalizer):
    """The maze's own end of an episode, on normalized states: within the goal's radius of its centre."""
    from offrl.maze import GOAL_RADIUS, PointMazeTask

    goal = torch.as_tensor(PointMazeTask().goal_xy, dtype=torch.float32)
    mean, std = (torch.as_tensor(v[:2]) for v in (normalizer.mean, normalizer.std))
    return lambda s: (s[:, :2] * std + mean - goal).norm(dim=1) <= GOAL_RADIUS

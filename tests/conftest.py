import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DATASET = "pointmaze-medium-stitch-v0"


@pytest.fixture(scope="session")
def reference():
    from offrl import impl

    return impl.load(ROOT / "solutions")


@pytest.fixture(scope="session")
def embedded():
    from offrl.data import load_transitions

    return load_transitions(DATASET)


def make_transitions(rewards, ends, terminal_ends=(), obs_dim=3, act_dim=2, seed=0):
    """A small synthetic dataset: episodes end at `ends`; those in `terminal_ends` are terminals."""
    import numpy as np

    from offrl.data import Transitions

    n = len(rewards)
    rng = np.random.default_rng(seed)
    episode_end = np.zeros(n, bool)
    episode_end[list(ends)] = True
    terminals = np.zeros(n, bool)
    terminals[list(terminal_ends)] = True
    return Transitions(observations=rng.normal(size=(n, obs_dim)).astype(np.float32),
                       actions=rng.uniform(-1, 1, size=(n, act_dim)).astype(np.float32),
                       rewards=np.asarray(rewards, np.float32),
                       next_observations=rng.normal(size=(n, obs_dim)).astype(np.float32),
                       terminals=terminals, timeouts=episode_end & ~terminals)


sys.path.insert(0, str(Path(__file__).resolve().parent))

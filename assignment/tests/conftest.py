"""Public sanity tests for your student files. Run them from the kit's folder:

    python -m pytest tests               # all parts
    python -m pytest tests -k part3      # one part

They load filtered_bc.py, awr.py and iql.py from the folder above tests/ (or from $OFFRL_IMPL).
A part that is still a stub fails in one line that names it.
"""

import os
from pathlib import Path

import numpy as np
import pytest
import torch

from offrl import impl
from offrl.data import Batch, Transitions

HERE = Path(__file__).resolve().parent


@pytest.fixture(scope="session")
def student():
    return impl.load(os.environ.get("OFFRL_IMPL", HERE.parent))


CONVENTION = "HOMEWORK.md section"  # how a failed check of one of the handout's conventions begins


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """An unimplemented part, a file that does not import, or a convention of the handout missing is
    reported in one line, not a traceback."""
    outcome = yield
    report = outcome.get_result()
    if call.excinfo is None:
        return
    if call.excinfo.errisinstance((NotImplementedError, impl.ImplementationError)):
        report.longrepr = str(call.excinfo.value)
    elif call.excinfo.errisinstance(AssertionError) and str(call.excinfo.value).startswith(CONVENTION):
        report.longrepr = f"{item.name}: {str(call.excinfo.value).splitlines()[0]}"


def transitions(rewards, ends, terminal_ends=(), obs_dim=3, act_dim=2, seed=0) -> Transitions:
    """A tiny dataset whose episodes end at the indices `ends` (those in `terminal_ends` are terminals)."""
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


def random_batch(n=32, seed=0) -> Batch:
    """A minibatch of random 4-D observations and 2-D actions, -1 rewards, about 20% terminals."""
    g = torch.Generator().manual_seed(seed)
    return Batch(torch.randn(n, 4, generator=g), torch.rand(n, 2, generator=g) * 2 - 1, -torch.ones(n),
                 torch.randn(n, 4, generator=g), (torch.rand(n, generator=g) < 0.2).float())


def scripted_noise(policy):
    """The policy's sampling noise made a fixed function of the state, as the grader does: a sample of a state
    is then the same however often and in whatever order the update asks for it."""
    def noise(obs):
        weights = torch.arange(1, obs.shape[1] * policy.log_std.shape[0] + 1, dtype=obs.dtype)
        return torch.sin(obs @ weights.reshape(obs.shape[1], -1) * 12.9898) * 1.7

    policy.noise = noise
    return policy


def unlike_targets(agent, seed=1):
    """The agent's target network(s) moved away from the online ones, so that a mix-up of the two shows."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in agent.q_target.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=g))
    return agent


def one_of(got, expected, slips, convention, tolerance=1e-4):
    """Passes when `got` is `expected`; otherwise fails with the message of the first slip in `slips` (pairs
    of a message and the value that slip gives) that `got` matches, else with `convention`."""
    def near(value):
        return abs(got - value) <= tolerance * max(1.0, abs(value))

    if near(expected):
        return
    raise AssertionError(next((message for message, value in slips if near(value)), convention))

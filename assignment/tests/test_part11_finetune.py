"""Part 11 (optional): online fine-tuning's pieces (HOMEWORK.md section 11): `python -m pytest tests -k part11`."""

import numpy as np
import torch

from offrl.data import Normalizer
from offrl.networks import GaussianPolicy

SECTION = "HOMEWORK.md section 11: "


def test_part11a_online_count_switches_from_offline_to_mixed_batches(student):
    count = student.finetune.online_count
    assert count(0, 256, 0.5, True) == 0 and count(127, 256, 0.5, True) == 0, \
        SECTION + "while the online buffer holds fewer than round(f B) transitions, the batch is all offline (0)"
    assert count(128, 256, 0.5, True) == 128 and count(10_000, 256, 0.5, True) == 128, \
        SECTION + "once the buffer holds round(f B) transitions, round(f B) rows come from it (f B = 128 here)"
    assert count(100, 10, 0.3, True) == 3 and count(5, 10, 0.0, True) == 0, \
        SECTION + "n_on = round(f B) with Python's round (f = 0.3, B = 10: 3; f = 0: 0)"
    assert count(255, 256, 0.5, False) == 0 and count(256, 256, 0.5, False) == 256, \
        SECTION + "from scratch (no offline data) a batch is all online: B once the buffer holds B, else 0"
    assert type(count(300, 256, 0.5, True)) is int, SECTION + "return a Python int"


def _rows(n, width, sign=1.0):
    """Row i holds i + 0.1, i + 0.2, ... (negated for the online buffer), so each row says where it came from."""
    return sign * (torch.arange(n, dtype=torch.float32)[:, None] + 0.1 * torch.arange(1, width + 1))


def test_part11b_mixed_batch_draws_the_online_rows_first_then_the_offline_ones(student):
    offline, online = _rows(50, 3), _rows(20, 3, -1.0)
    rows = student.finetune.mixed_batch(offline, online, 8, 3, torch.Generator().manual_seed(0))
    assert isinstance(rows, torch.Tensor) and rows.shape == (8, 3), SECTION + "return the rows stacked: [B, W]"
    assert (rows[:3, 0] < 0).all() and (rows[3:, 0] > 0).all(), \
        SECTION + "the first n_on rows come from the online buffer, the other B - n_on from the offline data"
    g = torch.Generator().manual_seed(0)
    first, second = torch.randint(20, (3,), generator=g), torch.randint(50, (5,), generator=g)
    g = torch.Generator().manual_seed(0)
    offline_first = torch.randint(50, (5,), generator=g)
    online_second = torch.randint(20, (3,), generator=g)
    if torch.equal(rows[3:], offline[offline_first]) and torch.equal(rows[:3], online[online_second]):
        raise AssertionError(SECTION + "draw the online indices first, then the offline ones (one randint each)")
    assert torch.equal(rows, torch.cat([online[first], offline[second]])), \
        SECTION + "each part's indices: torch.randint(len(rows), (count,), generator=generator), uniform, " \
                  "with replacement"


def test_part11b_mixed_batch_from_scratch_and_before_the_switch(student):
    offline, online = _rows(30, 2), _rows(40, 2, -1.0)
    g = torch.Generator().manual_seed(3)
    assert torch.equal(student.finetune.mixed_batch(None, online, 6, 6, torch.Generator().manual_seed(3)),
                       online[torch.randint(40, (6,), generator=g)]), \
        SECTION + "from scratch (offline None, n_on = B) every row comes from the online buffer"
    g = torch.Generator().manual_seed(4)
    assert torch.equal(student.finetune.mixed_batch(offline, online[:2], 6, 0, torch.Generator().manual_seed(4)),
                       offline[torch.randint(30, (6,), generator=g)]), \
        SECTION + "with n_on = 0 every row comes from the offline data"


def test_part11c_exploration_action_samples_the_policy(student):
    torch.manual_seed(0)
    policy = GaussianPolicy(4, 2, hidden=16)
    obs = torch.randn(4)
    torch.manual_seed(5)
    action = student.finetune.exploration_action(policy, obs)
    assert isinstance(action, torch.Tensor) and action.shape == (2,), SECTION + "return one action: [A]"
    with torch.no_grad():
        mean = policy.act(obs[None])[0]
        torch.manual_seed(5)
        sample = policy.act(obs[None], deterministic=False)[0]
    assert not torch.allclose(action, mean), \
        SECTION + "online, the agent explores: a sample of pi(.|s) (deterministic=False), not its mean"
    assert torch.allclose(action, sample, atol=1e-6), \
        SECTION + "one call policy.act(obs[None], deterministic=False), its one row"


def test_part11d_buffer_transition_normalizes_and_keeps_timeouts_apart(student):
    normalizer = Normalizer(np.array([1.0, -2.0], np.float32), np.array([2.0, 0.5], np.float32))
    obs, next_obs = np.array([3.0, -1.0], np.float32), np.array([1.0, -2.5], np.float32)
    action = np.array([0.5, -0.25], np.float32)
    out = student.finetune.buffer_transition(normalizer, obs, action, -1.0, next_obs, False, False)
    assert isinstance(out, tuple) and len(out) == 6, SECTION + "return (s, a, r, s', terminal, timeout)"
    s, a, r, s_next, terminal, timeout = out
    assert np.allclose(s, [1.0, 2.0]) and np.allclose(s_next, [0.0, -1.0]), \
        SECTION + "both observations normalized with the run's normalizer: (obs - mean) / std"
    assert np.allclose(a, action) and r == -1.0, SECTION + "the action and the reward as the step had them"
    flags = {(te, tr): tuple(bool(x) for x in student.finetune.buffer_transition(
        normalizer, obs, action, -1.0, next_obs, te, tr)[4:]) for te in (False, True) for tr in (False, True)}
    assert flags[(False, True)] == (False, True), \
        SECTION + "a truncated episode (the time limit) is a timeout, not a terminal: the bootstrap goes on"
    assert flags[(True, False)] == (True, False) and flags[(True, True)] == (True, False), \
        SECTION + "terminated is a terminal, even when the time limit came at the same step (then no timeout)"
    assert flags[(False, False)] == (False, False), SECTION + "a step that ends nothing is neither"

"""Part 13 (optional): model-based offline RL, MOPO (HOMEWORK.md section 13): `python -m pytest tests -k part13`."""

import math

import torch

from conftest import one_of
from offrl.dynamics import EnsembleConfig, GaussianEnsemble, ModelTerms


def test_part13a_the_ensembles_nll_weighs_each_error_by_its_inverse_variance(student):
    mopo = student.mopo
    mean = torch.tensor([[[1.0, 0.0]], [[0.0, 2.0]]], requires_grad=True)  # [M = 2, B = 1, D = 2]
    log_var = torch.tensor([[[0.0, math.log(4.0)]], [[0.0, 0.0]]], requires_grad=True)
    target = torch.tensor([[0.0, 0.0]])  # [B, D], the same for both members
    loss = mopo.ensemble_nll(mean, log_var, target)
    assert loss.shape == (), "a scalar"
    # member 0: 1 + (0 + log 4); member 1: 0 + 4; averaged over 4 numbers
    one_of(loss.item(), (1.0 + math.log(4.0) + 4.0) / 4, [
        ("HOMEWORK.md section 13: the log-variance belongs in the loss (without it sigma grows without bound)",
         5.0 / 4),
        ("HOMEWORK.md section 13: no factor 1/2", (1.0 + math.log(4.0) + 4.0) / 8)],
        "L = mean over members, rows and outputs of (mu - y)^2 exp(-log sigma^2) + log sigma^2")
    loss.backward()
    assert mean.grad is not None and log_var.grad is not None, "the loss must carry the gradient of both heads"


def test_part13b_u_is_the_largest_elites_norm_of_its_deviations(student):
    mopo = student.mopo
    # elite 0: sigma = (1, 2) and (1, 1); elite 1: sigma = (2, 2) and (3, 4)
    log_var = 2 * torch.log(torch.tensor([[[1.0, 2.0], [1.0, 1.0]], [[2.0, 2.0], [3.0, 4.0]]]))
    got = mopo.uncertainty(log_var)
    assert got.shape == (2,), "[B]"
    one_of(got[1].item(), 5.0, [
        ("HOMEWORK.md section 13: u is the largest elite's norm, not the elites' mean", (math.sqrt(2) + 5) / 2),
        ("HOMEWORK.md section 13: the norm of the standard deviations, exp(log_var / 2), not of the variances",
         math.hypot(9.0, 16.0))],
        "u = max_i || exp(log_var_i / 2) ||_2")
    assert math.isclose(got[0].item(), math.sqrt(8.0), rel_tol=1e-5)


class FixedSampler:
    """A policy whose sampled action is `sample` and whose mean is its negative."""

    def __init__(self, sample):
        self.sample = torch.as_tensor(sample, dtype=torch.float32)

    def act(self, obs, deterministic=True):
        return (-self.sample if deterministic else self.sample).expand(obs.shape[0], -1).clone()


def test_part13c_one_imagined_step_lays_out_the_rows_and_keeps_the_rows_that_go_on(student):
    mopo = student.mopo
    torch.manual_seed(0)
    terms = ModelTerms(mopo.ensemble_nll, mopo.uncertainty)
    model = GaussianEnsemble(3, 2, EnsembleConfig(members=3, elites=2, hidden=16, layers=2), terms).eval()
    obs, policy = torch.randn(6, 3), FixedSampler([0.25, -0.5])
    ends = lambda next_obs: next_obs[:, 0] > 0  # noqa: E731 - the end rule: s'_0 above 0
    rows, going_on = mopo.imagine_step(model, policy, obs, 2.0, ends, torch.Generator().manual_seed(3))
    next_obs, reward, terminal, log_var = model.step(obs, policy.sample.expand(6, -1), torch.Generator().manual_seed(3),
                                                     ends)
    assert rows.shape == (6, 3 + 2 + 1 + 3 + 1), "rows [s, a, r~, s', terminal]: [B, 2 S + A + 2]"
    assert torch.equal(rows[:, :3], obs), "the row begins with s"
    assert torch.allclose(rows[:, 3:5], policy.sample.expand(6, -1)), \
        "HOMEWORK.md section 13: the action is sampled from the policy, policy.act(obs, deterministic=False)"
    assert torch.allclose(rows[:, 6:9], next_obs), "s' from one call of model.step(obs, act, generator, ends)"
    assert torch.equal(rows[:, 9].bool(), terminal), "HOMEWORK.md section 13: the terminal of the end rule, as 0/1"
    assert torch.allclose(rows[:, 5], reward - 2.0 * mopo.uncertainty(log_var)), \
        "HOMEWORK.md section 13: the reward is penalized, r~ = r - lambda u (u: Part 13b)"
    assert torch.equal(going_on, next_obs[~terminal]), "the next states of the rows whose episode goes on, in order"

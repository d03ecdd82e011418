"""Part 9 (optional): return-conditioned behavior cloning (HOMEWORK.md section 9)."""

import torch

from offrl.networks import GaussianPolicy


def test_part9a_condition_appends_the_scaled_return(student):
    rcbc = student.rcbc
    obs = torch.tensor([[1.0, 2.0], [3.0, 4.0]])
    got = rcbc.condition_on_return(obs, torch.tensor([-50.0, 10.0]), 100.0)
    assert got.shape == (2, 3), "[B, S + 1]"
    assert torch.allclose(got, torch.tensor([[1.0, 2.0, -0.5], [3.0, 4.0, 0.1]])), "[s, R / scale]"


def test_part9b_loss_is_bc_on_the_conditioned_inputs(student):
    rcbc = student.rcbc
    torch.manual_seed(0)
    policy = GaussianPolicy(3, 2, hidden=16)
    obs, rtg, act = torch.randn(4, 2), torch.tensor([-3.0, -1.0, 0.0, -7.0]), torch.rand(4, 2) * 2 - 1
    loss = rcbc.rcbc_loss(policy, obs, rtg, act, 10.0)
    inputs = torch.cat([obs, (rtg / 10.0).unsqueeze(1)], dim=1)
    assert loss.shape == () and torch.allclose(loss, -policy.log_prob(inputs, act).mean(), atol=1e-6), \
        "-mean log pi(a | [s, R / scale])"
    loss.backward()
    assert policy.log_std.grad is not None, "the loss must carry the policy's gradient"

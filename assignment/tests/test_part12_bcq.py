"""Part 12 (optional): batch-constrained Q-learning (HOMEWORK.md section 12): `python -m pytest tests -k part12`."""

import math

import torch

from conftest import one_of


def test_part12a_vae_loss_is_the_mean_squared_error_plus_half_the_mean_kl(student):
    bcq = student.bcq
    reconstruction, act = torch.tensor([[0.5, -0.5], [0.0, 1.0]]), torch.tensor([[0.0, 0.0], [0.0, 0.0]])
    mu = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]], requires_grad=True)  # [B = 2, L = 3]
    sigma = torch.tensor([[1.0, 2.0, 1.0], [1.0, 1.0, 1.0]], requires_grad=True)
    loss = bcq.vae_loss(reconstruction, act, mu, sigma)
    assert loss.shape == (), "a scalar"
    # squared errors 0.25, 0.25, 0, 1: mean 0.375; KL per latent: 0.5 (mu 1), 0.5 (4 - 1 - log 4), then four 0s
    kl = 0.5 + 0.5 * (4.0 - 1.0 - math.log(4.0))
    one_of(loss.item(), 0.375 + 0.5 * kl / 6, [
        ("HOMEWORK.md section 12: the KL is averaged over the latent dimensions, not summed", 0.375 + 0.5 * kl / 2),
        ("HOMEWORK.md section 12: the loss takes half the KL", 0.375 + kl / 6),
        ("HOMEWORK.md section 12: log sigma^2 in the KL, not log sigma",
         0.375 + 0.5 * (0.5 + 0.5 * (4.0 - 1.0 - math.log(2.0))) / 6)],
        "L_VAE = mean (D(s, z) - a)^2 + 0.5 mean KL, with KL = -0.5 (1 + log sigma^2 - mu^2 - sigma^2)")
    loss.backward()
    assert mu.grad is not None and sigma.grad is not None, "the loss must carry the encoder's gradient"


def test_part12b_the_perturbation_is_bounded_by_phi_and_stays_in_the_box(student):
    bcq = student.bcq
    act = torch.tensor([[0.0, 0.98], [-0.5, -1.0]])
    raw = torch.tensor([[10.0, 10.0], [0.0, -0.3]], requires_grad=True)
    got = bcq.perturbed_action(act, raw, 0.05)
    assert got.shape == (2, 2), "[B, A]"
    expected = torch.tensor([[0.05 * math.tanh(10.0), 1.0], [-0.5, -1.0]])
    assert torch.allclose(got.detach(), expected, atol=1e-6), \
        "HOMEWORK.md section 12: a~ = clip(a + Phi tanh(raw), -1, 1): tanh bounds xi by Phi, the clip keeps a~ " \
        "in [-1, 1]"
    assert torch.equal(bcq.perturbed_action(act, raw.detach(), 0.0), act), "Phi 0 leaves the action as it is"
    got.sum().backward()
    assert raw.grad is not None, "the perturbed action must carry the perturbation network's gradient"


def test_part12c_the_target_is_the_best_sample_of_the_soft_clipped_double_q(student):
    bcq = student.bcq
    rewards, terminals = torch.tensor([-1.0, 0.0]), torch.tensor([0.0, 1.0])
    next_q1 = torch.tensor([[1.0, 4.0, -2.0], [5.0, 5.0, 5.0]], requires_grad=True)
    next_q2 = torch.tensor([[3.0, 0.0, -1.0], [0.0, 0.0, 0.0]])
    y = bcq.bcq_target(rewards, terminals, next_q1, next_q2, 0.9, 0.75)
    assert y.shape == (2,), "[B]"
    # lambda 0.75 per sample: 0.75 min + 0.25 max = 1.5, 1.0, -1.75; the best of them is 1.5
    one_of(y[0].item(), -1.0 + 0.9 * 1.5, [
        ("HOMEWORK.md section 12: lambda weighs the min of the two critics, 1 - lambda the max",
         -1.0 + 0.9 * 3.0),
        ("HOMEWORK.md section 12: the target takes the best of the n samples, not their mean",
         -1.0 + 0.9 * (1.5 + 1.0 - 1.75) / 3)],
        "y = r + gamma (1 - terminal) max_j [lambda min + (1 - lambda) max](Q1', Q2')(s', a_j)")
    assert y[1].item() == 0.0, "HOMEWORK.md section 12: no bootstrap after a terminal"
    assert not y.requires_grad, "the TD target must carry no gradient"
    lam1 = bcq.bcq_target(rewards, terminals.bool(), next_q1, next_q2, 0.9, 1.0)
    assert torch.allclose(lam1, torch.tensor([-1.0 + 0.9 * 1.0, 0.0])), \
        "lambda 1 is TD3's clipped double Q: the best sample of min(Q1', Q2'); terminals may come as bools"

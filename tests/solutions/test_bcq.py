"""BCQ (solutions/bcq.py): the VAE, the perturbation's bound, the target, the policy's deterministic and
row-independent action, and a short run through the kit's run-folder tools."""

import json

import pytest
import torch

from offrl.impl import load
from offrl.train import evaluate_run, load_run_agent, load_run_policy, train
from support import random_batch

BCQ = load("solutions").module("bcq")


def _agent(seed=0, **config):
    torch.manual_seed(seed)
    return BCQ.BCQ(4, 2, BCQ.BCQConfig(**{"hidden": 32, **config}))


def test_the_vae_learns_the_actions_of_a_fixed_batch():
    agent = _agent()
    g = torch.Generator().manual_seed(1)
    obs = torch.randn(256, 4, generator=g)
    act = torch.tanh(obs @ torch.randn(4, 2, generator=g))  # actions a function of the state
    losses = []
    for _ in range(300):
        reconstruction, mu, sigma = agent.vae(obs, act)
        loss = BCQ.vae_loss(reconstruction, act, mu, sigma)
        agent.vae_optimizer.zero_grad()
        loss.backward()
        agent.vae_optimizer.step()
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0], losses[::50]
    mu, sigma = torch.zeros(3, 4), torch.ones(3, 4)
    assert BCQ.vae_loss(act[:3], act[:3], mu, sigma).item() == 0.0  # the prior itself costs nothing
    assert BCQ.vae_loss(act[:3], act[:3], mu + 1, sigma).item() == pytest.approx(0.25)  # half a KL of 0.5


def test_an_update_reports_its_losses_and_moves_both_targets():
    agent = _agent()
    q_target = [p.clone() for p in agent.q_target.parameters()]
    perturbation_target = [p.clone() for p in agent.perturbation_target.parameters()]
    metrics = agent.update(random_batch(64))
    assert {"vae_loss", "q_loss", "actor_loss", "mean_q_data", "mean_q_policy"} <= set(metrics)
    assert all(isinstance(v, float) for v in metrics.values())
    assert any(not torch.equal(a, b) for a, b in zip(q_target, agent.q_target.parameters()))
    assert any(not torch.equal(a, b) for a, b in zip(perturbation_target, agent.perturbation_target.parameters()))


def test_the_target_is_the_best_soft_clipped_double_q_of_the_samples():
    r, done = torch.tensor([-1.0, 0.0]), torch.tensor([0.0, 1.0])
    q1 = torch.tensor([[1.0, 4.0, -2.0], [5.0, 5.0, 5.0]])
    q2 = torch.tensor([[3.0, 0.0, -1.0], [0.0, 0.0, 0.0]])
    # row 0, lambda 0.75: 0.75 * min + 0.25 * max = 1.5, 1.0, -1.75; the max is 1.5
    y = BCQ.bcq_target(r, done, q1, q2, gamma=0.9, lam=0.75)
    assert torch.allclose(y, torch.tensor([-1.0 + 0.9 * 1.5, 0.0]))  # row 1 is a terminal: no bootstrap
    assert not y.requires_grad
    lam1 = BCQ.bcq_target(r, done.bool(), q1, q2, gamma=0.9, lam=1.0)  # TD3's clipped double Q: max of the mins
    assert torch.allclose(lam1, torch.tensor([-1.0 + 0.9 * 1.0, 0.0]))


def test_perturbed_actions_stay_within_phi_of_the_decoded_action_and_inside_the_box():
    agent = _agent(phi=0.05)
    with torch.no_grad():
        for p in agent.perturbation.parameters():
            p.mul_(20.0)  # a saturated xi: it reaches +-Phi
    g = torch.Generator().manual_seed(2)
    obs = torch.randn(500, 4, generator=g)
    decoded = torch.rand(500, 2, generator=g) * 2 - 1
    decoded[:50] = decoded[:50].sign() * 0.99  # near the box's faces, where the clip acts
    perturbed = agent.perturbation(obs, decoded)
    gap = (perturbed - decoded).abs()
    assert (gap <= 0.05 + 1e-6).all() and perturbed.abs().max() <= 1.0
    assert gap[50:].max() > 0.045  # not trivially within: the bound is reached
    _, through_policy = agent.policy.candidates(obs, BCQ.fixed_latents(500, agent.vae.latent_dim))
    assert through_policy.abs().max() <= 1.0


def test_the_policys_action_is_deterministic_row_independent_and_draws_nothing_from_the_global_generator():
    agent = _agent()
    for _ in range(5):
        agent.update(random_batch(64))
    policy = agent.policy
    g = torch.Generator().manual_seed(3)
    obs = torch.randn(10, 4, generator=g)
    before = torch.get_rng_state()
    first = policy.act(obs)
    assert torch.equal(torch.get_rng_state(), before)
    assert first.shape == (10, 2) and torch.equal(policy.act(obs), first)
    others = obs.clone()
    others[1:] = torch.randn(9, 4, generator=g)
    assert torch.equal(policy.act(others)[0], first[0])  # row 0 alone decides row 0's action
    # the action is the best by Q1 of the decoded and perturbed fixed latents, the same set for every row
    latents = BCQ.fixed_latents(agent.config.num_samples, agent.vae.latent_dim)
    assert torch.equal(policy.latents, latents) and latents.abs().max() <= 0.5
    for row in (0, 7):
        repeated = obs[row].expand(len(latents), -1)
        _, candidates = policy.candidates(repeated, latents)
        best = candidates[agent.q.q1(repeated, candidates).argmax()]
        assert torch.allclose(first[row], best, atol=1e-6)
    torch.manual_seed(0)
    sampled = policy.act(obs, deterministic=False)  # fresh latents per row, as the authors' code draws them
    assert sampled.shape == (10, 2) and not torch.equal(torch.get_rng_state(), before)


@pytest.mark.slow
def test_evaluating_does_not_change_what_training_learns(tmp_path):
    common = dict(steps=60, eval_episodes=2, progress=False, seed=0)
    train("bcq", eval_every=20, out=tmp_path / "often", **common)
    train("bcq", eval_every=60, out=tmp_path / "once", **common)
    often, once = (torch.load(tmp_path / name / "networks.pt", weights_only=True) for name in ("often", "once"))
    assert all(torch.equal(often["policy"][k], once["policy"][k]) for k in once["policy"])


@pytest.mark.slow
def test_a_short_bcq_run_writes_its_folder_and_the_kits_tools_load_it(tmp_path):
    final = train("bcq", steps=300, eval_every=300, eval_episodes=2, out=tmp_path, seed=0, progress=False)
    for name in ("config.json", "final.json", "progress.csv", "policy.pt", "networks.pt", "rollouts.npz"):
        assert (tmp_path / name).is_file(), name
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["algo"] == "bcq" and config["config"]["hidden"] == 128 and config["config"]["phi"] == 0.05
    assert "q_initial" in (tmp_path / "progress.csv").read_text().splitlines()[0]
    saved = torch.load(tmp_path / "networks.pt", weights_only=True)
    assert set(saved) == {"policy", "q", "q_target", "perturbation_target"}

    policy, normalizer = load_run_policy(tmp_path)
    assert type(policy).__name__ == "BCQPolicy" and len(normalizer.mean) == 4  # the run's own bcq.py loaded it
    again = evaluate_run(tmp_path, episodes=2)
    assert again.mean_return == final["return"] and again.success_rate == final["success_rate"]
    agent, _ = load_run_agent(tmp_path)
    for name, state in saved.items():
        assert all(torch.equal(getattr(agent, name).state_dict()[k], v) for k, v in state.items()), name
    obs = torch.as_tensor(normalizer(again.initial_observations))
    assert torch.equal(agent.policy.act(obs), policy.act(obs))

"""MOPO and COMBO (solutions/mopo.py) on the kit's dynamics ensemble: the end of imagined episodes, the
imagined steps and their penalty, the batches' mix, COMBO's penalty and runs of both through offrl.train."""

import copy
import json
import math

import numpy as np
import pytest
import torch

from offrl import dynamics
from offrl import impl as impl_loader
from offrl.data import GAP_DATASET, Normalizer, load_split, split_validation
from offrl.train import main as train_main
from support.ensembles import SMALL, goal_rule

TINY = dict(hidden=32, batch_size=64, rollout_starts=64, rollout_every=5, model_retain=2, model_steps=100)


@pytest.fixture(scope="module")
def mopo():
    return impl_loader.load("solutions").module("mopo")


@pytest.fixture(scope="module")
def gap():
    raw = load_split(GAP_DATASET)
    normalizer = Normalizer.fit(raw.observations)
    return normalizer, normalizer.apply(raw)


@pytest.fixture(scope="module")
def model(gap):
    torch.set_num_threads(1)
    return dynamics.fit(gap[1], dynamics.model_terms("solutions"), SMALL, seed=0, progress=False)[0]


def test_the_end_read_off_the_data_agrees_with_the_mazes_own_rule_on_unseen_and_imagined_states(gap, model):
    normalizer, data = gap
    training, validation = split_validation(data)
    ends = dynamics.NearestEnd(training, dims=2, reach=0.3)
    truth = goal_rule(normalizer)
    unseen = torch.as_tensor(validation.next_observations)
    assert ends(unseen)[truth(unseen)].float().mean() >= 0.95
    assert ends(unseen)[~truth(unseen)].float().mean() <= 0.001
    near_goal = data.next_observations[data.terminals].mean(0)[:2]  # where a model step may end an episode
    starts = torch.as_tensor(data.observations[np.linalg.norm(data.observations[:, :2] - near_goal, axis=1) < 1.0])
    generator = torch.Generator().manual_seed(0)
    imagined = model.step(starts, torch.rand(len(starts), 2, generator=generator) * 2 - 1, generator)[0]
    assert ends(imagined)[truth(imagined)].float().mean() >= 0.95
    assert ends(imagined)[~truth(imagined)].float().mean() <= 0.01
    nowhere = dynamics.NearestEnd(training.select(~training.terminals), dims=2, reach=0.3)
    assert not nowhere(unseen).any()


def test_imagined_steps_lower_the_reward_by_lambda_u_and_stop_where_the_episode_ends(mopo, model, gap):
    _, data = gap
    policy = mopo.GaussianPolicy(4, 2, 32)
    near_goal = np.flatnonzero(data.terminals)[:40]
    starts = torch.as_tensor(data.observations[np.r_[near_goal, np.arange(40)]])
    ends = dynamics.NearestEnd(data, dims=2, reach=0.3)

    def imagine(penalty):
        torch.manual_seed(0)
        return mopo.imagine(model, policy, starts, 3, penalty, ends, torch.Generator().manual_seed(1))

    plain, penalized = imagine(0.0), imagine(2.5)
    s, a, r, s_next, terminal = plain.split([4, 2, 1, 4, 1], 1)
    assert torch.equal(plain[:, :6], penalized[:, :6]) and torch.equal(plain[:, 7:], penalized[:, 7:])
    assert torch.allclose(penalized[:, 6], r[:, 0] - 2.5 * model.uncertainty(s, a), atol=1e-6)
    assert (a.abs() <= 1).all() and set(r[:, 0].tolist()) <= {-1.0, 0.0}
    assert torch.equal(terminal[:, 0] > 0, ends(s_next)) and torch.equal(r[:, 0] == 0, terminal[:, 0] > 0)
    first = len(starts)
    assert torch.equal(s[:first], starts) and terminal[:first].any()  # the ends' starts end at once
    second = s[first:first + int((terminal[:first] == 0).sum())]
    assert torch.equal(second, s_next[:first][terminal[:first, 0] == 0])  # ended rows take no further step


def agent(mopo, algo: str, **fields):
    config = (mopo.COMBOConfig if algo == "combo" else mopo.MOPOConfig)(**{**TINY, **fields})
    torch.manual_seed(0)
    return mopo.ModelBased(4, 2, config)


def test_a_batch_is_its_real_ratio_of_data_rows_first_then_rows_the_model_imagined(mopo, gap):
    _, data = gap
    learner = agent(mopo, "mopo", real_ratio=0.25)
    sampler = learner.sampler(data, seed=0)
    batch = sampler.sample()
    assert batch.observations.shape == (64, 4) and learner.real_rows == 16
    data_rows = {tuple(row) for row in np.round(data.observations, 5).tolist()}
    real = [tuple(row) in data_rows for row in np.round(batch.observations[:16].numpy(), 5).tolist()]
    assert all(real)
    imagined = sampler.rows[:sampler.size]
    model_rows = torch.cat([batch.observations[16:], batch.actions[16:]], 1)
    assert all((imagined[:, :6] == row).all(1).any() for row in model_rows)
    assert sampler.size == len(imagined) > 64
    for _ in range(4 * TINY["rollout_every"]):
        sampler.sample()
    assert sampler.size == len(sampler.rows)  # two rollouts kept, the oldest given way


@pytest.mark.parametrize("fields, message", [(dict(real_ratio=0.3), "real_ratio must be 0.5"),
                                              (dict(real_ratio=1.0), "must leave model rows")])
def test_a_config_that_cannot_mix_its_batches_is_refused(mopo, fields, message):
    with pytest.raises(ValueError, match=message):
        agent(mopo, "combo", **fields)


def test_combos_penalty_pushes_down_at_the_model_states_and_up_at_the_datas_actions(mopo, gap):
    learner = agent(mopo, "combo")
    before = copy.deepcopy(learner)
    torch.manual_seed(3)
    batch = learner.sampler(gap[1], seed=0).sample()
    torch.manual_seed(4)
    metrics = learner.update(batch)
    torch.manual_seed(4)
    s, a, n, K = batch.observations, batch.actions, 32, learner.config.num_samples
    before.policy.sample(batch.next_observations)
    repeated = s[n:].repeat(K, 1)
    uniform = torch.rand(K * 32, 2) * 2 - 1
    with torch.no_grad():
        policy_act, log_pi = before.policy.sample(repeated)
        q_real = before.q(s[:n], a[:n])
        q_sampled = before.q(torch.cat([repeated, repeated]), torch.cat([uniform, policy_act]))
    log_mu = torch.cat([torch.full((K, 32), -2 * math.log(2.0)), log_pi.view(K, 32)]).T
    expected = sum((torch.logsumexp(qs.view(2 * K, 32).T - log_mu, 1) - qr).mean()
                   for qr, qs in zip(q_real, q_sampled))
    assert metrics["combo_penalty"] == pytest.approx(float(expected), rel=1e-5)
    assert agent(mopo, "mopo").update(batch)["combo_penalty"] == 0.0


@pytest.mark.parametrize("algo", ["mopo", "combo"])
def test_both_methods_train_from_the_command_line_and_say_what_their_model_imagined(algo, tmp_path, capsys):
    flags = sum(([f"--{k.replace('_', '-')}", str(v)] for k, v in TINY.items()), [])
    assert train_main(["--algo", algo, "--dataset", GAP_DATASET, "--steps", "20", "--eval-every", "20",
                       "--eval-episodes", "2", "--out", str(tmp_path), "--no-progress", *flags]) == 0
    final = json.loads((tmp_path / "final.json").read_text())
    config = json.loads((tmp_path / "config.json").read_text())["config"]
    assert final["steps"] == 20 and config["real_ratio"] == (0.5 if algo == "combo" else 0.05)
    progress = (tmp_path / "progress.csv").read_text().splitlines()
    assert "mean_q_model" in progress[0] and "mean_model_reward" in progress[0] and len(progress) == 3

"""The dynamics ensemble (offrl.dynamics): what it learns, how it steps, and the simulator it is checked against."""

import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
import torch

from offrl import dynamics
from offrl.data import GAP_DATASET, Normalizer, load_split
from support.ensembles import SMALL, goal_rule

TERMS = dynamics.model_terms("solutions")


@pytest.fixture(scope="module")
def gap():
    raw = load_split(GAP_DATASET)
    normalizer = Normalizer.fit(raw.observations)
    return raw, normalizer, normalizer.apply(raw)


@pytest.fixture(scope="module")
def small_model(gap):
    torch.set_num_threads(1)
    return dynamics.fit(gap[2], TERMS, SMALL, seed=0, progress=False)


def test_the_ensemble_beats_the_mean_and_keeps_its_best_members_as_elites(small_model):
    model, metrics = small_model
    errors = metrics["validation_mse"]
    assert len(errors) == SMALL.members and len(metrics["elites"]) == SMALL.elites
    assert sorted(metrics["elites"]) == sorted(np.argsort(errors)[:SMALL.elites].tolist())
    assert max(errors[i] for i in metrics["elites"]) < 0.5 * metrics["validation_mse_of_the_mean"], metrics
    assert model.rewards.tolist() == [-1.0, 0.0]  # the data's other and terminal reward


def test_a_model_step_samples_each_row_from_one_elite_and_ends_where_the_reward_or_the_rule_says(small_model, gap):
    model, _ = small_model
    data = gap[2]
    rows = np.r_[np.flatnonzero(data.terminals)[:32], np.arange(32)]
    obs, act = torch.as_tensor(data.observations[rows]), torch.as_tensor(data.actions[rows])
    next_obs, reward, terminal, log_var = model.step(obs, act, torch.Generator().manual_seed(0))
    assert next_obs.shape == obs.shape and reward.shape == terminal.shape == (64,)
    assert log_var.shape == (model.config.elites, 64, obs.shape[1] + 1)
    assert torch.equal(terminal, (reward - 0.0).abs() < (reward + 1.0).abs())
    u = log_var.mul(0.5).exp().norm(dim=-1).amax(0)  # u from the elites' log-variances
    assert torch.allclose(u, model.uncertainty(obs, act)) and (u > 0).all()
    again = model.step(obs, act, torch.Generator().manual_seed(0))
    assert all(torch.equal(a, b) for a, b in zip((next_obs, reward, terminal, log_var), again))
    ruled = model.step(obs, act, torch.Generator().manual_seed(0), goal_rule(gap[1]))
    assert torch.equal(ruled[0], next_obs) and torch.equal(ruled[1], torch.where(ruled[2], 0.0, -1.0))
    assert ruled[2][:32].float().mean() > 0.5 and not ruled[2][32:].any()  # at the goal, and nowhere else


def test_a_saved_model_predicts_as_it_did(small_model, gap, tmp_path):
    model, metrics = small_model
    dynamics.save(model, gap[1], metrics, tmp_path)
    loaded, normalizer = dynamics.load(tmp_path, TERMS)
    obs, act = torch.as_tensor(gap[2].observations[:50]), torch.as_tensor(gap[2].actions[:50])
    assert torch.equal(loaded.mean_prediction(obs, act), model.mean_prediction(obs, act))
    assert torch.equal(loaded.elites, model.elites) and np.array_equal(normalizer.mean, gap[1].mean)


def test_the_simulator_set_to_a_datasets_state_takes_its_recorded_step(gap):
    """The error map's ground truth: from a recorded (s, a), the simulator gives back the recorded s'."""
    raw = gap[0]
    rows = np.random.default_rng(0).choice(len(raw), 40, replace=False)
    next_states, rewards = dynamics.true_steps(raw.observations[rows], raw.actions[rows])
    np.testing.assert_allclose(next_states, raw.next_observations[rows], atol=2e-3)
    np.testing.assert_array_equal(rewards, raw.rewards[rows])


def test_the_error_map_covers_every_cell_and_knows_the_gap_has_no_data(small_model, gap):
    model, _ = small_model
    result = dynamics.error_map(model, gap[1], gap[2], per_cell=4)
    cells = {tuple(r["cell"]): r for r in result["cells"]}
    assert len(cells) == 26 and cells[(4, 5)]["visits"] == 0 and all(r["error"] >= 0 for r in cells.values())
    for name in ("uncertainty", "disagreement"):
        assert set(result["rank_correlation"][name]) == {"over_cells", "over_samples"}
        assert all(-1 <= v <= 1 for v in result["rank_correlation"][name].values())


@pytest.mark.slow
def test_at_the_walls_the_model_is_wrong_and_moves_the_point_through_them(small_model, gap):
    model, _ = small_model
    result = dynamics.wall_contacts(model, gap[1], per_face=2)
    assert result["faces"] == 48 and 0 <= result["model_moves_into_the_wall"] <= 1
    assert result["wall"]["error"] > 2 * result["open"]["error"], result


@pytest.mark.slow
def test_the_command_writes_the_model_and_its_error_map(tmp_path):
    run = subprocess.run([sys.executable, "-m", "offrl.dynamics", "--dataset", GAP_DATASET, "--steps", "30",
                          "--members", "3", "--elites", "2", "--hidden", "16", "--per-cell", "2", "--no-progress",
                          "--out", str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    saved = json.loads((tmp_path / "dynamics.json").read_text())
    assert saved["config"] == {**vars(replace(dynamics.EnsembleConfig(), members=3, elites=2, hidden=16, steps=30))}
    assert len(saved["metrics"]["error_map"]["cells"]) == 26 and (tmp_path / dynamics.MODEL_FILE).is_file()
    assert json.loads(run.stdout)["out"] == str(tmp_path)


def test_a_missing_dataset_is_one_line_of_error(tmp_path):
    run = subprocess.run([sys.executable, "-m", "offrl.dynamics", "--dataset", str(tmp_path / "nothing")],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 2 and run.stderr.startswith("error: ") and "Traceback" not in run.stderr, run.stderr


def test_the_reference_study_is_the_defaults_and_shows_the_model_confident_where_the_data_never_go():
    """notebooks/reference_dynamics.json (`make dynamics-study`), as the README reads it: the default ensemble,
    per sample u ranks the true error; where a wall stops the point the model is wrong and passes through it,
    its u a small fraction of that error and its members' disagreement no higher than on the open floor; and
    on the gap dataset the cell without data ranks far lower by u than by its true error, its u in the lower
    half of the cells, on every seed."""
    from dataclasses import asdict

    ref = json.loads((dynamics.kit_root() / "notebooks" / dynamics.REFERENCE_FILE).read_text())
    assert ref["config"] == asdict(dynamics.EnsembleConfig()), "run `make dynamics-study` (settings changed)"
    assert {(run["dataset"], run["seed"]) for run in ref["runs"]} == {(d, s) for d in dynamics.STUDY_DATASETS
                                                                       for s in ref["seeds"]}
    for run in ref["runs"]:
        assert run["error_map"]["rank_correlation"]["uncertainty"]["over_samples"] > 0.5, run["dataset"]
        walls = run["wall_contacts"]  # where a wall stops the point: the model wrong and unaware of it
        assert walls["wall"]["error"] > 2 * walls["open"]["error"] and walls["model_moves_into_the_wall"] > 0.5
        assert walls["wall"]["uncertainty"] < 0.2 * walls["wall"]["error"], run["dataset"]
        assert walls["wall"]["disagreement"] < 1.2 * walls["open"]["disagreement"], run["dataset"]
        if run["dataset"] == GAP_DATASET:
            cells = run["error_map"]["cells"]
            (hole,) = [c for c in cells if c["visits"] == 0]
            rank = {k: sorted(cells, key=lambda c: -c[k]).index(hole) + 1 for k in ("error", "uncertainty")}
            assert rank["uncertainty"] > max(rank["error"] + 3, len(cells) // 2), rank

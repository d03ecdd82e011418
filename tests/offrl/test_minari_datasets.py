"""Training on a dataset in Minari's local folder by its id: the evaluation environment from the dataset,
a normalized score where the dataset has reference scores, a one-line error where something is missing."""

import json
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

from offrl import data
from support import ROOT

HOPPER_ID = "test/hopper/random-v0"


def write_hopper_dataset(root, dataset_id: str, refs: dict, episodes: int = 6, horizon: int = 40) -> None:
    """A few episodes of uniform random actions on Hopper-v5, written by Minari itself into `root`."""
    import minari
    from minari.data_collector import EpisodeBuffer

    env = gym.make("Hopper-v5", max_episode_steps=horizon)
    rng = np.random.default_rng(0)
    buffers = []
    for episode in range(episodes):
        obs, _ = env.reset(seed=episode)
        observations, actions, rewards, terminations, truncations = [obs], [], [], [], []
        while True:
            action = rng.uniform(-1, 1, 3).astype(np.float32)
            obs, reward, terminated, truncated, _ = env.step(action)
            observations.append(obs)
            actions.append(action)
            rewards.append(float(reward))
            terminations.append(terminated)
            truncations.append(truncated)
            if terminated or truncated:
                break
        buffers.append(EpisodeBuffer(id=episode, observations=np.array(observations), actions=np.array(actions),
                                     rewards=rewards, terminations=terminations, truncations=truncations))
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("MINARI_DATASETS_PATH", str(root))
        minari.create_dataset_from_buffers(dataset_id=dataset_id, buffer=buffers, env=env.spec,
                                           algorithm_name="uniform random actions", author="offrl kit tests",
                                           author_email="offrl@example.org", code_permalink="tests", **refs,
                                           observation_space=env.observation_space, action_space=env.action_space)


def train_command(dataset_id: str, out, minari_root) -> subprocess.CompletedProcess:
    env = {"PATH": "/usr/bin:/bin", "MINARI_DATASETS_PATH": str(minari_root), "HOME": str(out),
           "OFFRL_CACHE": str(out / "cache"), "MPLBACKEND": "Agg"}
    return subprocess.run([sys.executable, "-m", "offrl.train", "--algo", "filtered_bc", "--dataset", dataset_id,
                           "--steps", "20", "--eval-every", "20", "--eval-episodes", "2", "--no-progress",
                           "--out", str(out / "run")], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=300)


@pytest.mark.parametrize("refs", [{"ref_min_score": -20.0, "ref_max_score": 100.0}, {}], ids=["scores", "no scores"])
def test_a_minari_id_trains_and_evaluates_in_its_own_environment(tmp_path, refs):
    write_hopper_dataset(tmp_path / "minari", HOPPER_ID, refs)
    run = train_command(HOPPER_ID, tmp_path, tmp_path / "minari")
    assert run.returncode == 0, run.stderr[-3000:]
    final = json.loads((tmp_path / "run" / "final.json").read_text())
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    # the dataset's own environment ran: Hopper's reward for staying up (the maze's rewards are negative), its
    # episodes cut at the dataset's 40 steps
    assert final["steps"] == 20 and 0 < final["return"] <= 40 * 1.5
    assert final["success_rate"] == 0  # Hopper has no goal: an episode that ends (it fell) is no success
    rollouts = np.load(tmp_path / "run" / "rollouts.npz")
    assert 1 < len(rollouts["arr_0"]) <= 41
    if refs:
        assert (config["ref_min_score"], config["ref_max_score"]) == (-20.0, 100.0)
        assert final["normalized_score"] == pytest.approx(100 * (final["return"] + 20) / 120)
    else:
        assert config["ref_min_score"] is None and final["normalized_score"] is None


def test_a_missing_minari_id_names_both_folders_and_the_download(tmp_path):
    run = train_command("mujoco/hopper/medium-v0", tmp_path, tmp_path / "minari")
    lines = run.stderr.strip().splitlines()
    assert run.returncode == 2 and len(lines) == 1 and "Traceback" not in run.stderr, run.stderr
    for words in ("no dataset 'mujoco/hopper/medium-v0'", str(tmp_path / "minari"),
                  "minari download mujoco/hopper/medium-v0"):
        assert words in lines[0]


def test_a_dataset_without_an_environment_says_so(tmp_path):
    with pytest.raises(data.DatasetError, match="records no environment"):
        from offrl.train import make_eval_env

        make_eval_env({"dataset_id": "x/y-v0", "env_spec": None, "eval_env_spec": None})


@pytest.mark.parametrize("dataset, name", [("offrl/pointmaze-medium-stitch-v0", "pointmaze-medium-stitch-v0"),
                                           ("mujoco/hopper/medium-v0", "hopper-medium-v0")])
def test_runs_of_a_dataset_go_to_a_folder_named_for_it(dataset, name):
    assert data.run_name(dataset) == name


@pytest.mark.parametrize("metadata, scores", [({"ref_min_score": -1, "ref_max_score": 2.5}, (-1.0, 2.5)),
                                              ({}, None), ({"ref_min_score": 1, "ref_max_score": 1}, None),
                                              ({"ref_min_score": "nan", "ref_max_score": 3}, None)])
def test_reference_scores_exist_only_where_both_are_numbers_apart(metadata, scores):
    assert data.reference_scores(metadata) == scores

"""The Hopper-v5 datasets' generator, run small: the online agent is deterministic given its seed, and its
medium and medium-replay datasets are Minari datasets with reference scores that the kit trains on."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from offrl.data import dataset_path, load_metadata, load_transitions
from support import ROOT, dataset_script

pytestmark = pytest.mark.slow
TINY = ["--env-steps", "600", "--warmup", "200", "--snapshot-every", "200", "--eval-episodes", "2"]


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """Two tiny trainings with seed 0, and the datasets of the first."""
    root = tmp_path_factory.mktemp("hopper")
    hopper = dataset_script("make_hopper")
    for name in ("run", "again"):
        hopper.main(["train", "--out", str(root / name), *TINY])
    hopper.main(["datasets", "--run", str(root / "run"), "--out", str(root / "datasets"), "--medium-steps", "500",
                 "--reference-episodes", "3"])
    return root, hopper


def kit_env(root, home) -> dict:
    """The environment of a kit command that finds the tiny datasets by their ids."""
    return {"PATH": "/usr/bin:/bin", "OFFRL_DATASETS": str(root / "datasets"), "HOME": str(home),
            "OFFRL_CACHE": str(home / "cache"), "MPLBACKEND": "Agg"}


def test_the_online_agent_is_deterministic_given_its_seed(made):
    root, _ = made
    first, again = np.load(root / "run" / "buffer.npz"), np.load(root / "again" / "buffer.npz")
    assert set(first) == {"observations", "actions", "rewards", "next_observations", "terminals", "timeouts"}
    assert all(np.array_equal(first[key], again[key]) for key in first) and len(first["actions"]) == 600
    returns = [[row["return"] for row in json.loads((root / name / "progress.json").read_text())]
               for name in ("run", "again")]
    assert returns[0] == returns[1] and len(returns[0]) == 3
    assert sorted(p.name for p in (root / "run" / "snapshots").iterdir()) == ["step200.pt", "step400.pt",
                                                                              "step600.pt"]


def test_medium_replay_is_the_buffer_up_to_the_medium_snapshot_and_medium_its_samples(made):
    root, hopper = made
    medium = load_transitions(root / "datasets" / hopper.IDS["medium"], cache=False)
    replay = load_transitions(root / "datasets" / hopper.IDS["medium-replay"], cache=False)
    summary = json.loads((root / "datasets" / hopper.IDS["medium-replay"] / "summary.json").read_text())
    buffer = np.load(root / "run" / "buffer.npz")
    step = summary["generator"]["medium_step"]
    ended = np.flatnonzero(buffer["terminals"][:step] | buffer["timeouts"][:step])[-1] + 1
    assert len(replay) == ended == summary["transitions"]
    np.testing.assert_allclose(replay.observations, buffer["observations"][:ended], rtol=1e-6)
    np.testing.assert_array_equal(replay.actions, buffer["actions"][:ended])
    np.testing.assert_array_equal(replay.terminals, buffer["terminals"][:ended])
    assert len(medium) >= 500 and np.all(np.abs(medium.actions) <= 1)
    for dataset in hopper.IDS.values():
        metadata = load_metadata(root / "datasets" / dataset)
        assert metadata["ref_min_score"] < metadata["ref_max_score"] and "Hopper-v5" in metadata["env_spec"]


def test_minari_reads_the_datasets_with_their_scores(made):
    import minari

    root, hopper = made
    env = {**os.environ, "MINARI_DATASETS_PATH": str(root / "datasets")}
    code = ("import minari, sys; d = minari.load_dataset(sys.argv[1]); "
            "print(d.total_steps, minari.get_normalized_score(d, d.storage.metadata['ref_max_score']))")
    for dataset in hopper.IDS.values():
        out = subprocess.run([sys.executable, "-c", code, dataset], env=env, capture_output=True, text=True,
                             timeout=120)
        steps, score = out.stdout.split()
        assert out.returncode == 0 and int(steps) > 0 and float(score) == pytest.approx(1.0), out.stderr[-2000:]
    assert minari.__version__


def test_the_kit_trains_on_a_hopper_dataset_with_its_normalized_score(made, tmp_path):
    root, hopper = made
    env = kit_env(root, tmp_path)
    run = subprocess.run([sys.executable, "-m", "offrl.train", "--algo", "iql", "--dataset", hopper.IDS["medium"],
                          "--steps", "20", "--eval-every", "20", "--eval-episodes", "2", "--no-progress", "--out",
                          str(tmp_path / "run")], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    final = json.loads((tmp_path / "run" / "final.json").read_text())
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    low, high = config["ref_min_score"], config["ref_max_score"]
    assert final["normalized_score"] == pytest.approx(100 * (final["return"] - low) / (high - low))


def test_the_demo_runs_on_the_hopper_datasets_without_the_mazes_claim_or_figures(made, tmp_path):
    root, hopper = made
    env = kit_env(root, tmp_path)
    run = subprocess.run([sys.executable, "-m", "offrl.demo", "--algos", "bc", "filtered_bc", "--datasets",
                          *hopper.IDS.values(), "--steps", "20", "--eval-every", "10", "--eval-episodes", "2",
                          "--jobs", "1", "--out", str(tmp_path / "demo")], cwd=ROOT, env=env, capture_output=True,
                         text=True, timeout=300)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-3000:]
    for dataset in hopper.IDS.values():
        out = tmp_path / "demo" / dataset.split("/")[-1]
        summary = json.loads((out / "summary.json").read_text())
        assert summary["claim"] is None and set(summary["methods"]) == {"bc", "filtered_bc"}
        assert (out / "learning_curves.png").is_file() and not (out / "trajectories.png").exists()


def test_the_shipped_datasets_are_what_the_generators_defaults_make():
    """`make hopper-datasets` (the generator's defaults) is the run the shipped summaries record."""
    hopper = dataset_script("make_hopper")
    train, made = hopper.command_line().parse_args(["train"]), hopper.command_line().parse_args(["datasets"])
    for dataset in hopper.IDS.values():
        summary = json.loads((dataset_path(dataset) / "summary.json").read_text())
        generator = summary["generator"]
        assert generator["training"]["env_steps"] == train.env_steps
        assert generator["training"]["temperature"] == train.temperature
        assert (generator["medium_fraction"], generator["reference_episodes"], generator["seed"]) == \
            (made.medium_fraction, made.reference_episodes, made.seed)
        assert summary["megabytes"] < 30 and summary["transitions"] == len(load_transitions(dataset))
    assert json.loads((dataset_path(hopper.IDS["medium"]) / "summary.json").read_text())["transitions"] >= \
        made.medium_steps


def test_the_shipped_medium_episodes_come_from_the_policy_beside_them():
    """The first episodes of `offrl/hopper-medium-v0` again, from its behavior policy and summary.json's seed."""
    hopper = dataset_script("make_hopper")
    folder = dataset_path(hopper.IDS["medium"])
    generator = json.loads((folder / "summary.json").read_text())["generator"]
    policy = hopper.load_policy(folder / hopper.BEHAVIOR_POLICY, **generator["policy"])
    again = hopper.policy_episodes(policy, 1, generator["seed"])[0]
    shipped = load_transitions(hopper.IDS["medium"])
    steps = min(50, len(again["actions"]))  # MuJoCo amplifies another CPU's rounding over a long episode
    np.testing.assert_allclose(shipped.observations[:steps], np.asarray(again["observations"][:steps]), atol=1e-4)
    np.testing.assert_allclose(shipped.actions[:steps], np.asarray(again["actions"][:steps]), atol=1e-4)

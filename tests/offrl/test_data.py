"""Infrastructure: episode boundaries, Minari loading, normalization, batch sampling."""

import json
import shutil

import h5py
import numpy as np
import pytest
import torch

from offrl.data import (
    ROUTES_DATASET,
    BatchSampler,
    DatasetError,
    Normalizer,
    Transitions,
    dataset_path,
    episode_ids,
    episode_slices,
    load_transitions,
    split_validation,
    validation_episodes,
)
from support import DATASET, dataset_script, make_transitions


def test_episode_slices_and_ids_follow_terminals_and_timeouts():
    data = make_transitions([1, 2, 3, 4, 5, 6], ends=[1, 2, 5], terminal_ends=[2])
    assert data.episode_ends.tolist() == [False, True, True, False, False, True]
    assert episode_slices(data.episode_ends) == [slice(0, 2), slice(2, 3), slice(3, 6)]
    assert episode_ids(data.episode_ends).tolist() == [0, 0, 1, 2, 2, 2]


def test_transitions_reject_bad_shapes_and_open_last_episode():
    good = make_transitions([0, 0, 0], ends=[2])
    with pytest.raises(DatasetError, match="rows"):
        Transitions(good.observations, good.actions[:2], good.rewards, good.next_observations,
                    good.terminals, good.timeouts)
    with pytest.raises(DatasetError, match="1-D"):
        Transitions(good.observations, good.actions, good.rewards[:, None], good.next_observations,
                    good.terminals, good.timeouts)
    with pytest.raises(DatasetError, match="last transition"):
        Transitions(good.observations, good.actions, good.rewards, good.next_observations,
                    np.zeros(3, bool), np.zeros(3, bool))


def test_select_keeps_rows_in_order():
    data = make_transitions([1, 2, 3, 4], ends=[1, 3])
    kept = data.select(np.array([False, False, True, True]))
    assert kept.rewards.tolist() == [3, 4] and np.array_equal(kept.observations, data.observations[2:])


def test_embedded_dataset_matches_its_summary(embedded):
    summary = json.loads((__import__("offrl.data").data.dataset_path(DATASET) / "summary.json").read_text())
    assert len(embedded) == summary["transitions"]
    assert int(embedded.episode_ends.sum()) == summary["episodes"]
    assert int(embedded.terminals.sum()) == summary["episodes_reaching_goal"]
    assert embedded.observations.dtype == np.float32 and embedded.observations.shape[1] == 4
    assert embedded.actions.shape[1] == 2 and np.abs(embedded.actions).max() <= 1.0
    # next_observations continue observations inside an episode
    inside = ~embedded.episode_ends[:-1]
    assert np.array_equal(embedded.next_observations[:-1][inside], embedded.observations[1:][inside])
    # a terminal (goal reached) pays 0, every other decision -1
    assert set(np.unique(embedded.rewards[embedded.terminals])) == {0.0}
    assert set(np.unique(embedded.rewards[~embedded.terminals])) == {-1.0}


def test_missing_dataset_names_the_known_ones(tmp_path):
    with pytest.raises(DatasetError, match="no dataset 'nope'.*offrl/pointmaze-medium-stitch-v0"):
        load_transitions("nope")


def test_malformed_datasets_give_clear_errors(tmp_path):
    from offrl.data import dataset_path

    broken = tmp_path / "broken"
    shutil.copytree(dataset_path(DATASET), broken)
    (broken / "data" / "main_data.hdf5").write_bytes(b"this is not hdf5")
    with pytest.raises(DatasetError, match="cannot read the Minari dataset"):
        load_transitions(broken)
    (broken / "data" / "metadata.json").write_text("{not json")
    with pytest.raises(DatasetError, match="not valid JSON"):
        load_transitions(broken)
    (broken / "data" / "metadata.json").unlink()
    with pytest.raises(DatasetError, match="missing"):
        load_transitions(broken)


@pytest.mark.filterwarnings("ignore:`eval_env` is set to None", "ignore:env_spec is None")
@pytest.mark.parametrize("dict_obs", [False, True], ids=["box", "dict"])
def test_the_reader_gives_minaris_own_episodes(tmp_path, monkeypatch, dict_obs):
    """The kit's reader of Minari's HDF5 layout against Minari's own (`MinariDataset.iterate_episodes`), on a
    dataset written by Minari: Box observations or PointMaze's Dict (the kit keeps its `observation`), an
    episode that ends in a terminal, one in a truncation and one the recorder cut short (a truncation for the
    kit), as Minari writes the file and as the generators compact it."""
    import gymnasium as gym
    import minari
    from minari.data_collector import EpisodeBuffer

    rng = np.random.default_rng(0)
    box = gym.spaces.Box(-np.inf, np.inf, (4,), np.float64)
    obs_space = gym.spaces.Dict({"achieved_goal": gym.spaces.Box(-np.inf, np.inf, (2,), np.float64),
                                 "observation": box}) if dict_obs else box
    buffers = []
    for i, (steps, terminal, truncated) in enumerate([(3, True, False), (2, False, True), (4, False, False)]):
        obs = ({k: rng.normal(size=(steps + 1, *space.shape)) for k, space in obs_space.spaces.items()} if dict_obs
               else rng.normal(size=(steps + 1, 4)))
        buffers.append(EpisodeBuffer(id=i, observations=obs, actions=rng.uniform(-1, 1, (steps, 2)).astype(np.float32),
                                     rewards=list(rng.normal(size=steps)),
                                     terminations=[False] * (steps - 1) + [terminal],
                                     truncations=[False] * (steps - 1) + [truncated]))
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    minari.create_dataset_from_buffers(
        dataset_id="test/written-by-minari-v0", buffer=buffers, observation_space=obs_space,
        action_space=gym.spaces.Box(-1, 1, (2,), np.float32), env=None, eval_env=None, algorithm_name="random",
        author="offrl kit", author_email="offrl@example.org", code_permalink="tests/offrl/test_data.py",
        description="three random episodes", data_format="hdf5")
    folder = tmp_path / "test" / "written-by-minari-v0"
    for compact in (False, True):
        if compact:
            dataset_script("make_pointmaze_stitch").compact_hdf5(folder / "data" / "main_data.hdf5")
        data = load_transitions(folder, cache=False)
        episodes = list(minari.MinariDataset(folder / "data").iterate_episodes())
        assert [span.stop - span.start for span in episode_slices(data.episode_ends)] == [3, 2, 4]
        for span, episode in zip(episode_slices(data.episode_ends), episodes):
            obs = (episode.observations["observation"] if dict_obs else episode.observations).astype(np.float32)
            assert np.array_equal(data.observations[span], obs[:-1])
            assert np.array_equal(data.next_observations[span], obs[1:])
            assert np.array_equal(data.actions[span], episode.actions)
            assert np.array_equal(data.rewards[span], episode.rewards.astype(np.float32))
            assert np.array_equal(data.terminals[span], episode.terminations)
        assert data.timeouts.tolist() == [False] * 4 + [True] + [False] * 3 + [True]


def test_normalizer_round_trip_and_statistics(embedded):
    norm = Normalizer.fit(embedded.observations)
    z = norm(embedded.observations)
    assert np.allclose(z.mean(0), 0, atol=1e-4) and np.allclose(z.std(0), 1, atol=1e-2)
    assert np.allclose(norm.inverse(z), embedded.observations, atol=1e-4)
    applied = norm.apply(embedded)
    assert np.array_equal(applied.next_observations, norm(embedded.next_observations))
    assert applied.actions is embedded.actions


def test_normalizer_eps_guards_constant_features():
    obs = np.ones((10, 2), np.float32)
    assert np.all(np.isfinite(Normalizer.fit(obs)(obs)))


def test_sampler_shapes_dtypes_and_seeded_repeatability():
    data = make_transitions(np.arange(20), ends=[9, 19], terminal_ends=[19], obs_dim=3, act_dim=2)
    returns = np.arange(20, dtype=np.float64)
    a = BatchSampler(data, 8, seed=3, returns=returns).sample()
    b = BatchSampler(data, 8, seed=3, returns=returns).sample()
    assert a.observations.shape == (8, 3) and a.actions.shape == (8, 2) and a.rewards.shape == (8,)
    assert a.observations.dtype == torch.float32 and a.terminals.dtype == torch.float32
    assert torch.equal(a.rewards, b.rewards)
    # rows stay aligned: reward i belongs to transition i and its return
    idx = a.rewards.long()
    assert torch.equal(a.observations, torch.as_tensor(data.observations)[idx])
    assert torch.equal(a.returns, a.rewards) and torch.equal(a.terminals, (idx == 19).float())
    c = BatchSampler(data, 8, seed=4).sample()
    assert c.returns is None and not torch.equal(a.rewards, c.rewards)


def test_sampler_draws_the_rows_of_torch_randint_on_its_own_generator():
    """A batch is rows torch.randint(N, (B,)) of a generator seeded with the sampler's seed, every field from
    the same rows: runs made before the sampler gathered one packed tensor reproduce."""
    data = make_transitions(np.arange(30), ends=[9, 19, 29], terminal_ends=[29], obs_dim=3, act_dim=2)
    sampler, generator = BatchSampler(data, 16, seed=7), torch.Generator().manual_seed(7)
    for _ in range(3):
        batch, idx = sampler.sample(), torch.randint(len(data), (16,), generator=generator).numpy()
        for name in ("observations", "actions", "rewards", "next_observations", "terminals"):
            expected = torch.as_tensor(getattr(data, name)[idx].astype(np.float32))
            assert torch.equal(getattr(batch, name), expected), name


def test_sampler_rejects_misaligned_returns():
    data = make_transitions([0, 0, 0], ends=[2])
    with pytest.raises(DatasetError, match="returns"):
        BatchSampler(data, 4, seed=0, returns=np.zeros(2))


@pytest.mark.slow
def test_the_flat_cache_is_reused_renewed_and_optional(tmp_path, monkeypatch):
    """The second load reads the cache file, not the HDF5; a changed HDF5 file or a damaged cache file is
    read again; cache=False neither reads nor writes it; an unwritable cache folder only costs time."""
    from offrl import data as data_module

    monkeypatch.setenv("OFFRL_CACHE", str(tmp_path / "cache"))
    data_module._flat_transitions.cache_clear()
    fresh = load_transitions(DATASET, cache=False)
    assert not (tmp_path / "cache").exists()
    first = load_transitions(DATASET)
    [cached] = (tmp_path / "cache").glob("transitions-*.npz")
    data_module._flat_transitions.cache_clear()
    monkeypatch.setattr(data_module, "_read_minari", lambda source: pytest.fail("read the HDF5 file again"))
    again = load_transitions(DATASET)
    for name in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts"):
        assert np.array_equal(getattr(fresh, name), getattr(first, name))
        assert np.array_equal(getattr(first, name), getattr(again, name))
    monkeypatch.undo()
    monkeypatch.setenv("OFFRL_CACHE", str(tmp_path / "cache"))
    cached.write_bytes(b"damaged")
    data_module._flat_transitions.cache_clear()
    assert np.array_equal(load_transitions(DATASET).actions, fresh.actions)
    assert np.load(cached)["actions"].shape == fresh.actions.shape  # rewritten
    copy = tmp_path / "copy"
    shutil.copytree(dataset_path(DATASET), copy)
    with h5py.File(copy / "data" / "main_data.hdf5", "r+") as f:
        f["episode_0"]["rewards"][0] = 5.0
    assert load_transitions(copy).rewards[0] == 5.0 and len(list((tmp_path / "cache").glob("*.npz"))) == 2
    monkeypatch.setenv("OFFRL_CACHE", str(tmp_path / "file-not-folder"))
    (tmp_path / "file-not-folder").write_text("")
    data_module._flat_transitions.cache_clear()
    assert np.array_equal(load_transitions(DATASET).actions, fresh.actions)


def test_the_validation_split_holds_out_a_fixed_tenth_of_whole_episodes(embedded):
    training, validation = split_validation(embedded)
    assert len(training) + len(validation) == len(embedded)
    n_episodes = int(embedded.episode_ends.sum())
    assert int(validation.episode_ends.sum()) == n_episodes // 10
    assert int(training.episode_ends.sum()) + int(validation.episode_ends.sum()) == n_episodes
    rows = {row.tobytes() for row in validation.observations}
    assert not rows & {row.tobytes() for row in training.observations}  # no transition on both sides
    again_training, again_validation = split_validation(load_transitions(DATASET))
    assert np.array_equal(again_validation.observations, validation.observations)  # deterministic
    held_out = validation_episodes(60)
    assert held_out.sum() == 6 and np.array_equal(held_out, validation_episodes(60))
    # the full routes cycle through kinds of episodes (every other one lost): the held-out tenth has both
    _, routes = split_validation(load_transitions(ROUTES_DATASET))
    reached = [routes.terminals[span].any() for span in episode_slices(routes.episode_ends)]
    assert 0.3 < np.mean(reached) < 0.7

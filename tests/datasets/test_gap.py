"""The gap dataset (the stitching segments less those through one corridor cell of every route), made for
online fine-tuning: its data, and why no offline method can cross it."""

import csv
import json

import numpy as np
import pytest

from offrl.data import DEFAULT_DATASET, GAP_CHECKPOINT, GAP_DATASET, dataset_path, episode_slices, load_transitions
from offrl.finetune import OnlineSettings, finetune
from offrl.maze import PointMazeTask, shortest_path
from offrl.train import DEFAULT_STEPS, evaluate_run
from support import dataset_script

GAP = tuple(json.loads((dataset_path(GAP_DATASET) / "summary.json").read_text())["gap_cell"])


@pytest.fixture(scope="module")
def episodes():
    """(the gap data's episodes, the stitching data's), each episode its observations and its last next one."""
    def split(dataset):
        data = load_transitions(dataset)
        return [np.vstack([data.observations[s], data.next_observations[s][-1:]])
                for s in episode_slices(data.episode_ends)]
    return split(GAP_DATASET), split(DEFAULT_DATASET)


def test_the_gap_is_a_corridor_cell_of_every_route_and_no_episode_enters_it(episodes):
    env = PointMazeTask()
    maze = [row[:] for row in env.maze_map]
    assert GAP in shortest_path(maze, env.task.start_cell, env.task.goal_cell)
    maze[GAP[0]][GAP[1]] = 1  # walled up, the start no longer reaches the goal: every route passes the gap
    with pytest.raises(ValueError, match="not reachable"):
        shortest_path(maze, env.task.start_cell, env.task.goal_cell)
    gap, _ = episodes
    assert not any(env.cell_of(obs[:2]) == GAP for episode in gap for obs in episode)


def test_the_gap_data_is_the_stitching_data_less_the_episodes_through_the_gap(episodes):
    gap, stitch = episodes
    env = PointMazeTask()
    outside = [ep for ep in stitch if all(env.cell_of(obs[:2]) != GAP for obs in ep)]
    assert len(gap) == len(outside) < len(stitch)
    assert all(np.array_equal(a, b) for a, b in zip(gap, outside))


def test_the_generator_cuts_the_gap_out_of_generated_episodes():
    script = dataset_script("make_pointmaze_gap")
    episodes = dataset_script("make_pointmaze_stitch").generate_episodes(40, 25, 3, 0)
    kept = script.without_cell(episodes, script.GAP_CELL)
    env = PointMazeTask()
    assert 0 < len(kept) < len(episodes) and [ep["id"] for ep in kept] == list(range(len(kept)))
    assert not any(env.cell_of(obs[:2]) == script.GAP_CELL for ep in kept for obs in ep["observations"])


def shipped_checkpoint():
    return dataset_path(GAP_DATASET) / GAP_CHECKPOINT


def test_the_shipped_offline_iql_run_is_make_finetune_checkpoints_and_never_reaches_the_goal():
    folder = shipped_checkpoint()
    config = json.loads((folder / "config.json").read_text())
    assert (config["algo"], config["dataset"], config["impl"], config["seed"], config["steps"]) == (
        "iql", GAP_DATASET, "solutions", 0, DEFAULT_STEPS)
    with open(folder / "progress.csv") as f:
        assert all(float(row["success_rate"]) == 0.0 for row in csv.DictReader(f))
    assert evaluate_run(folder, episodes=10).success_rate == 0.0  # the networks shipped are those of that curve


@pytest.mark.slow
def test_a_few_thousand_environment_steps_take_offline_iql_across_the_gap(tmp_path):
    """The CPU-budget claim of fine-tuning: offline IQL never reaches the goal (above); the same agent,
    fine-tuned online for 3,000 environment steps with half of each batch online, does."""
    final = finetune("iql", source=shipped_checkpoint(), seed=0, progress=False, out=tmp_path / "run",
                     settings=OnlineSettings(env_steps=3_000, eval_every=1_000, eval_episodes=10))
    assert final["success_rate"] >= 0.8, final

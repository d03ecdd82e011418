"""The PointMaze task, the waypoint controller and the embedded dataset's stitching property."""

import json
import subprocess
import sys

import numpy as np

from offrl.data import dataset_path, episode_slices
from offrl.maze import PointMazeTask, WaypointController, bfs_distances, make_task_env, shortest_path
from support import DATASET, dataset_script


def test_task_route_goes_around_the_wall():
    env = PointMazeTask()
    route = shortest_path(env.maze_map, (6, 6), (6, 1))
    assert len(route) == 10 and route[1] == (5, 6)  # first move is up, away from the goal
    assert bfs_distances(env.maze_map, (6, 6))[(6, 5)] == 1  # the dead end next to the start


def test_reset_uses_start_cell_and_an_exact_goal():
    env = make_task_env()
    obs, _ = env.reset(seed=0)
    task = env.unwrapped
    assert obs.shape == (4,) and obs.dtype == np.float32
    assert np.abs(obs[:2] - task.cell_center((6, 6))).max() <= 0.25
    assert np.array_equal(task._env.goal, task.cell_center((6, 1)))
    assert env.spec.max_episode_steps == 120


def test_step_pays_minus_one_and_truncates_at_the_limit():
    env = make_task_env(max_decisions=7)
    env.reset(seed=0)
    rewards, truncated = [], False
    while not truncated:
        _, r, terminated, truncated, _ = env.step(np.zeros(2))
        assert not terminated
        rewards.append(r)
    assert rewards == [-1.0] * 7


def test_controller_reaches_the_goal_with_reward_zero_and_a_terminal():
    env = make_task_env()
    obs, _ = env.reset(seed=1)
    controller = WaypointController(env.unwrapped, (6, 1), np.random.default_rng(0))
    for t in range(120):  # noqa: B007 (t is the step count after the loop)
        obs, reward, terminated, truncated, info = env.step(controller(obs))
        if terminated:
            break
    assert terminated and reward == 0.0 and info["success"] and t < 60


def test_step_is_gymnasium_robotics_point_maze_step():
    """The task's step calls MuJoCo directly; the physics is that of PointMazeEnv.step, held for the repeat."""
    ours, theirs = PointMazeTask(), PointMazeTask()
    rng = np.random.default_rng(0)
    obs, _ = ours.reset(seed=4)
    assert np.array_equal(obs, theirs.reset(seed=4)[0])
    for _ in range(60):
        action = rng.uniform(-1.5, 1.5, 2)  # outside [-1, 1] too: both clip
        obs, reward, terminated, _, info = ours.step(action)
        for _ in range(ours.task.action_repeat):
            inner, _, _, _, _ = theirs._env.step(np.clip(action, -1.0, 1.0))
            success = bool(np.linalg.norm(inner["achieved_goal"] - theirs.goal_xy) <= 0.45)
            if success:
                break
        assert np.array_equal(obs, inner["observation"].astype(np.float32))
        assert terminated == success == info["success"] and reward == (0.0 if success else -1.0)


def test_generator_reproduces_the_shipped_dataset(embedded):
    """The generator is deterministic: its first 40 episodes are those shipped in datasets/."""
    summary = json.loads((dataset_path(DATASET) / "summary.json").read_text())
    g = summary["generator"]
    episodes = dataset_script("make_pointmaze_stitch").generate_episodes(40, g["horizon"], g["max_hops"], g["seed"])
    for ep, span in zip(episodes, episode_slices(embedded.episode_ends)):
        assert np.allclose(ep["observations"][:-1], embedded.observations[span], atol=1e-5)
        assert np.array_equal(ep["actions"], embedded.actions[span])
        assert np.array_equal(ep["terminations"], embedded.terminals[span])


def test_no_dataset_trajectory_joins_start_and_goal(embedded):
    env = PointMazeTask()
    starts_at_start = reached = 0
    for span in episode_slices(embedded.episode_ends):
        start = env.cell_of(embedded.observations[span.start, :2])
        if start == (6, 6):
            starts_at_start += 1
            assert not embedded.terminals[span].any()
        if embedded.terminals[span].any():
            reached += 1
            assert np.linalg.norm(embedded.next_observations[span.stop - 1, :2] - env.goal_xy) <= 0.45
    assert starts_at_start > 100 and reached > 100  # both halves of the route are in the data


def test_generated_summary_counts(tmp_path):
    gen = dataset_script("make_pointmaze_stitch")
    episodes = gen.generate_episodes(30, horizon=25, max_hops=3, seed=5)
    refs = {"ref_min_score": -120.0, "ref_max_score": -36.0}
    summary = gen.summarize(episodes, refs, gen.MazeTask())
    assert summary["episodes"] == 30
    assert summary["transitions"] == sum(len(e["actions"]) for e in episodes) <= 30 * 25
    assert all(e["start_cell"] != (6, 1) for e in episodes)
    assert summary["best_trajectory_task_return"] == -120.0 and summary["best_trajectory_normalized_score"] == 0.0


def test_the_kit_silences_gymnasium_robotics_adroit_notice():
    """gymnasium-robotics prints a notice about Adroit's rewards when first imported; after `import offrl` (every
    entry point's first import, a spawned worker's too) it prints nothing."""
    def stderr_of(code: str) -> str:
        return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120).stderr

    assert "Adroit" in stderr_of("import gymnasium_robotics")
    assert stderr_of("import offrl, gymnasium_robotics") == ""

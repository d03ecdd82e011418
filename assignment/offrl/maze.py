"""The PointMaze stitching task and the noisy waypoint controller that generates its data.

Task (fixed, evaluated deterministically): a point mass in gymnasium-robotics' PointMaze_Medium (MuJoCo)
starts in cell (6, 6) and must reach cell (6, 1), as (row, col) of the maze map:

    row 0   # # # # # # # #
    row 1   # . . # # . . #
    row 2   # . . # . . . #
    row 3   # # . . . # # #
    row 4   # . . # . . . #
    row 5   # . # . . # . #
    row 6   # G . . # . S #        S = start (6, 6), G = goal (6, 1)

The goal lies to the left of the start, but the wall at (6, 4) blocks the straight line; the cell
(6, 5) is a dead end that points at the goal. The shortest route goes up and around (9 cells).

- Observation: (x, y, vx, vy) of the point, float32. The goal is fixed, so it is not an input.
- Action: a force in [-1, 1]^2, held for `action_repeat` physics steps (one *decision*).
- Reward: -1 per decision, 0 on the decision that reaches the goal (within 0.45, the env's own
  threshold), which is also the only `terminated=True`. Episodes are truncated after 120 decisions.
"""

from __future__ import annotations

import os
from collections import deque
from dataclasses import dataclass

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium_robotics.envs.maze import maps
from gymnasium_robotics.envs.maze.point_maze import PointMazeEnv

MAZES = {"medium": maps.MEDIUM_MAZE, "umaze": maps.U_MAZE, "large": maps.LARGE_MAZE}
GOAL_RADIUS = 0.45
TASK_ENV_ID = "offrl/PointMazeStitch-v0"

Cell = tuple[int, int]


@dataclass(frozen=True)
class MazeTask:
    """One fixed navigation task: where the point starts, where it must go, how decisions are timed."""

    maze: str = "medium"
    start_cell: Cell = (6, 6)
    goal_cell: Cell = (6, 1)
    action_repeat: int = 5
    max_decisions: int = 120


def free_cells(maze_map) -> list[Cell]:
    return [(r, c) for r, row in enumerate(maze_map) for c, v in enumerate(row) if v != 1]


def bfs_distances(maze_map, source: Cell) -> dict[Cell, int]:
    """Hops from `source` to every reachable free cell (4-neighbourhood)."""
    free = set(free_cells(maze_map))
    dist = {source: 0}
    queue = deque([source])
    while queue:
        r, c = queue.popleft()
        for nxt in ((r + 1, c), (r - 1, c), (r, c + 1), (r, c - 1)):
            if nxt in free and nxt not in dist:
                dist[nxt] = dist[(r, c)] + 1
                queue.append(nxt)
    return dist


def next_cell(dist_to_target: dict[Cell, int], cell: Cell) -> Cell:
    """The neighbour one hop closer to the target (the cell itself once there)."""
    if dist_to_target.get(cell) == 0:
        return cell
    r, c = cell
    return min(((r + 1, c), (r - 1, c), (r, c + 1), (r, c - 1)), key=lambda n: dist_to_target.get(n, np.inf))


def shortest_path(maze_map, source: Cell, target: Cell) -> list[Cell]:
    """Cells from source to target inclusive, along a shortest route."""
    dist_to_target = bfs_distances(maze_map, target)
    if source not in dist_to_target:
        raise ValueError(f"cell {target} is not reachable from {source}")
    path = [source]
    while path[-1] != target:
        path.append(next_cell(dist_to_target, path[-1]))
    return path


class PointMazeTask(gym.Env):
    """PointMaze with a fixed exact goal, action repeat and the task's sparse -1/0 reward."""

    metadata = {"render_modes": []}

    def __init__(self, maze: str = "medium", start_cell: Cell = (6, 6), goal_cell: Cell = (6, 1),
                 action_repeat: int = 5):
        self.task = MazeTask(maze, tuple(start_cell), tuple(goal_cell), action_repeat)
        self.maze_map = MAZES[maze]
        self._env = PointMazeEnv(maze_map=self.maze_map, continuing_task=False, reward_type="sparse")
        try:  # gymnasium-robotics writes the maze's MJCF to a temporary file and leaves it; the model is loaded
            os.remove(self._env.tmp_xml_file_path)
        except (AttributeError, OSError):
            pass
        self._goal_xy = self.cell_center(self.task.goal_cell)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(4,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)

    def cell_center(self, cell: Cell) -> np.ndarray:
        return self._env.maze.cell_rowcol_to_xy(np.asarray(cell)).astype(np.float64)

    def cell_of(self, xy: np.ndarray) -> Cell:
        r, c = self._env.maze.cell_xy_to_rowcol(np.asarray(xy, dtype=np.float64))
        return int(r), int(c)

    @property
    def goal_xy(self) -> np.ndarray:
        return self._goal_xy.copy()

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        start = (options or {}).get("reset_cell", self.task.start_cell)
        obs, info = self._env.reset(seed=seed, options={"reset_cell": np.asarray(start),
                                                       "goal_cell": np.asarray(self.task.goal_cell)})
        # The env adds +-0.25 noise to the goal; the task's goal is the exact cell centre.
        self._env.goal = self.goal_xy
        self._env.update_target_site_pos()
        return obs["observation"].astype(np.float32), {"success": False}

    def step(self, action):
        """One decision: the force held for `action_repeat` physics steps, stopping on the goal.

        Each physics step is what gymnasium-robotics' PointEnv.step does (clip the velocity to [-5, 5], set the
        state, apply the force, step MuJoCo), called on MuJoCo directly: the same numbers, without the
        per-step dictionaries and checks of the wrapping env, which cost more than the physics."""
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        point = self._env.point_env
        model, data = point.model, point.data
        for _ in range(self.task.action_repeat):
            data.qvel[:] = np.clip(data.qvel, -5.0, 5.0)
            mujoco.mj_forward(model, data)
            data.ctrl[:] = action
            mujoco.mj_step(model, data, nstep=point.frame_skip)
            mujoco.mj_rnePostConstraint(model, data)
            success = bool(np.linalg.norm(data.qpos[:2] - self._goal_xy) <= GOAL_RADIUS)
            if success:
                break
        obs = np.concatenate([data.qpos, data.qvel]).astype(np.float32)
        return obs, 0.0 if success else -1.0, success, False, {"success": success}


gym.register(TASK_ENV_ID, entry_point="offrl.maze:PointMazeTask", max_episode_steps=MazeTask.max_decisions)


def make_task_env(max_decisions: int = MazeTask.max_decisions, **task_kwargs) -> gym.Env:
    """The evaluation env: the fixed task with its episode limit (decisions, not physics steps)."""
    return gym.make(TASK_ENV_ID, max_episode_steps=max_decisions, disable_env_checker=True, **task_kwargs)


class WaypointController:
    """Noisy expert: BFS route over cells, PD control toward the next cell centre, Gaussian noise.

        a = clip(kp * (waypoint - xy) - kd * v + N(0, noise_std^2), -1, 1)
    """

    def __init__(self, env: PointMazeTask, target: Cell, rng: np.random.Generator,
                 kp: float = 10.0, kd: float = 1.0, noise_std: float = 0.4):
        self.env, self.target, self.rng = env, tuple(target), rng
        self.kp, self.kd, self.noise_std = kp, kd, noise_std
        self.dist_to_target = bfs_distances(env.maze_map, self.target)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        xy, vel = obs[:2].astype(np.float64), obs[2:].astype(np.float64)
        waypoint = self.env.cell_center(next_cell(self.dist_to_target, self.env.cell_of(xy)))
        action = self.kp * (waypoint - xy) - self.kd * vel
        action += self.noise_std * self.rng.standard_normal(2)
        return np.clip(action, -1.0, 1.0).astype(np.float32)

"""Generate the embedded full-routes dataset `offrl/pointmaze-medium-routes-v0` in the Minari format.

The same maze, task, reward and reference scores as the stitching data (offrl.maze,
make_pointmaze_stitch.py), but every episode starts in the task's start cell (6, 6) and runs for the task's
whole horizon (120 decisions, ending early on reaching the goal). The waypoint controller drives it in one of
four ways (episode i is of kind KIND_CYCLE[i % 6]):

    direct    (1/6) the shortest route to the goal, noise std 0.2-0.6
    erratic   (1/6) the same route, but each action is uniformly random with probability 0.3-0.7
    detour    (1/6) through a random free cell first, then to the goal, noise std 0.3-0.8
    lost      (1/2) to a random cell of the maze's top two rows, away from the goal, and it hovers there
              (noise std 0.3-0.8)

So whole start-to-goal routes of every quality are in the data: keeping the best episodes and imitating
them (filtered BC) works here, while imitating all of them (BC) averages the way to the goal with the way
up into the maze's top, where half the episodes go.

    python datasets/make_pointmaze_routes.py --out datasets         # prints its wall time
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from make_pointmaze_stitch import (  # noqa: E402
    record_episode,
    reference_scores,
    summarize,
    write_minari,
    write_summary,
)

from offrl.maze import MazeTask, PointMazeTask, WaypointController, free_cells  # noqa: E402

DATASET_ID = "offrl/pointmaze-medium-routes-v0"
KINDS = ("direct", "erratic", "detour", "lost")
KIND_CYCLE = ("direct", "lost", "erratic", "lost", "detour", "lost")
NOISE = {"direct": (0.2, 0.6), "erratic": (0.2, 0.6), "detour": (0.3, 0.8), "lost": (0.3, 0.8)}
LOST_ROWS = (1, 2)  # where a lost episode goes
RANDOM_ACTIONS = (0.3, 0.7)  # an erratic episode's probability of a uniformly random action
ARRIVED = 0.3  # distance to a waypoint cell's centre at which the controller moves on to the next one


def plan(kind: str, rng: np.random.Generator, cells: list, goal) -> list:
    """The cells an episode of `kind` drives to, in order."""
    def random_cell():
        return cells[rng.integers(len(cells))]

    if kind in ("direct", "erratic"):
        return [goal]
    if kind == "detour":
        return [random_cell(), goal]
    top = [c for c in cells if c[0] in LOST_ROWS]
    return [top[rng.integers(len(top))]]


def route_driver(env: PointMazeTask, targets: list, noise: float, random_actions: float, rng: np.random.Generator):
    """`obs -> action` of one episode: the waypoint controller to each target cell in turn (the next one once
    within ARRIVED of the current one's centre), a uniformly random action with probability random_actions."""
    controllers = [WaypointController(env, t, rng, noise_std=noise) for t in targets]
    leg = 0

    def drive(obs: np.ndarray) -> np.ndarray:
        nonlocal leg
        if leg < len(targets) - 1 and np.linalg.norm(obs[:2] - env.cell_center(targets[leg])) < ARRIVED:
            leg += 1
        action = controllers[leg](obs)
        if rng.random() < random_actions:
            action = rng.uniform(-1, 1, 2).astype(np.float32)
        return action

    return drive


def generate_routes(episodes: int, seed: int, task: MazeTask | None = None) -> list[dict]:
    """Episodes as dicts of arrays (observations [T+1, 4], actions [T, 2], rewards, terminations,
    truncations), each from the start cell, episode i of kind KIND_CYCLE[i % 6]."""
    task = task or MazeTask()
    env = PointMazeTask(task.maze, task.start_cell, task.goal_cell, task.action_repeat)
    rng = np.random.default_rng(seed)
    cells = [c for c in free_cells(env.maze_map) if c not in (task.goal_cell, task.start_cell)]
    out = []
    for i in range(episodes):
        kind = KIND_CYCLE[i % len(KIND_CYCLE)]
        noise = float(rng.uniform(*NOISE[kind]))
        random_actions = float(rng.uniform(*RANDOM_ACTIONS)) if kind == "erratic" else 0.0
        targets = plan(kind, rng, cells, task.goal_cell)
        drive = route_driver(env, targets, noise, random_actions, rng)
        obs, _ = env.reset(seed=int(rng.integers(2**31)), options={"reset_cell": task.start_cell})
        out.append({**record_episode(env, drive, obs, task.max_decisions), "start_cell": task.start_cell,
                    "target_cell": targets[-1], "kind": kind, "noise_std": noise, "id": i})
    return out


def kind_summary(episodes: list[dict]) -> dict:
    """Per kind: episodes, how many reach the goal, mean and best return."""
    table = {}
    for kind in KINDS:
        mine = [ep for ep in episodes if ep["kind"] == kind]
        returns = np.array([ep["rewards"].sum() for ep in mine])
        table[kind] = {"episodes": len(mine), "reaching_goal": int(sum(bool(ep["terminations"][-1]) for ep in mine)),
                       "mean_return": float(returns.mean()), "best_return": float(returns.max())}
    return table


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parent)
    parser.add_argument("--id", default=DATASET_ID)
    parser.add_argument("--episodes", type=int, default=800)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--reference-episodes", type=int, default=100)
    args = parser.parse_args(argv)

    t0 = time.time()
    task = MazeTask()
    episodes = generate_routes(args.episodes, args.seed, task)
    refs = reference_scores(args.reference_episodes, seed=10_000)  # the stitching data's: scores compare
    summary = summarize(episodes, refs, task)
    summary["kinds"] = kind_summary(episodes)
    description = (f"PointMaze_Medium full routes: {summary['episodes']} episodes from cell {task.start_cell}, "
                   f"a sixth each direct, erratic and through a detour, half lost in the maze's top "
                   f"(waypoint controller). "
                   f"Task: cell {task.start_cell} to {task.goal_cell}, action repeat {task.action_repeat}, "
                   f"reward -1 per decision, 0 and terminal at the goal.")
    args.out.mkdir(parents=True, exist_ok=True)
    write_minari(episodes, args.out, args.id, refs, task.max_decisions, description,
                 algorithm_name="waypoint controller, whole routes of mixed quality",
                 code_permalink="datasets/make_pointmaze_routes.py")
    write_summary(summary, args, task, t0)


if __name__ == "__main__":
    main()

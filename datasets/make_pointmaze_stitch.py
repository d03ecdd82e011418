"""Generate the embedded stitching dataset `offrl/pointmaze-medium-stitch-v0` in the Minari format.

A noisy waypoint controller (offrl.maze.WaypointController) drives short hops through PointMaze_Medium:
each episode starts in a random free cell (never the goal cell), picks a target cell 1 to `max_hops`
BFS hops away and drives there, then hovers until `horizon` decisions (a time-limit truncation).
Rewards and terminals are those of the fixed task (offrl.maze): -1 per decision, 0 and terminal on
reaching the goal cell (6, 1). The task's route is 9 hops long, so with max_hops = 3 no episode joins the
start (6, 6) to the goal: goal-reaching segments exist, and so do segments leaving the start, but only
stitching them together solves the task.

Reference scores for the normalized score, each averaged over 100 episodes of the evaluation task:
a uniformly random policy (0) and the same noisy controller driving the whole route itself (100).

    python datasets/make_pointmaze_stitch.py --out datasets         # prints its wall time
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from offrl.data import DEFAULT_DATASET as DATASET_ID
from offrl.data import PRESET_FILE
from offrl.evaluation import rollout
from offrl.maze import MazeTask, PointMazeTask, WaypointController, bfs_distances, free_cells, make_task_env


def generate_episodes(episodes: int, horizon: int, max_hops: int, seed: int, noise_std: float = 0.4,
                      target_cell=None) -> list[dict]:
    """Episodes as dicts of arrays: observations [T+1, 4], actions [T, 2], rewards, terminations, truncations.

    With `target_cell` every episode drives to that one cell (from any start), so that with noise_std = 0
    the action is a function of the state: a dataset without action variability."""
    env = PointMazeTask()
    rng = np.random.default_rng(seed)
    starts = [cell for cell in free_cells(env.maze_map) if cell != env.task.goal_cell]
    out = []
    for i in range(episodes):
        start = starts[rng.integers(len(starts))]
        hops = bfs_distances(env.maze_map, start)
        targets = sorted(cell for cell, d in hops.items() if 1 <= d <= max_hops)
        target = targets[rng.integers(len(targets))] if target_cell is None else tuple(target_cell)
        controller = WaypointController(env, target, rng, noise_std=noise_std)
        obs, _ = env.reset(seed=int(rng.integers(2**31)), options={"reset_cell": start})
        out.append({**record_episode(env, controller, obs, horizon), "start_cell": start, "target_cell": target,
                    "id": i})
    return out


def record_episode(env, controller, obs: np.ndarray, horizon: int) -> dict:
    """One episode from `obs` (the env just reset): `controller(obs) -> action` for up to `horizon` decisions,
    stopping at a terminal; its arrays, the last transition a truncation unless it is a terminal."""
    observations, actions, rewards, terminations = [obs], [], [], []
    for _ in range(horizon):
        action = controller(obs)
        obs, reward, terminated, _, _ = env.step(action)
        observations.append(obs)
        actions.append(action)
        rewards.append(reward)
        terminations.append(terminated)
        if terminated:
            break
    truncations = [False] * len(actions)
    truncations[-1] = not terminations[-1]
    return {"observations": np.asarray(observations, np.float32), "actions": np.asarray(actions, np.float32),
            "rewards": np.asarray(rewards, np.float32), "terminations": np.asarray(terminations),
            "truncations": np.asarray(truncations)}


def reference_scores(episodes: int, seed: int) -> dict[str, float]:
    """Mean return of a random policy and of the noisy controller driving start -> goal on the task."""
    env = make_task_env()
    rng = np.random.default_rng(seed)
    random_eval = rollout(env, lambda obs: rng.uniform(-1, 1, 2).astype(np.float32), episodes, seed)
    controller = WaypointController(env.unwrapped, env.unwrapped.task.goal_cell, rng)
    expert_eval = rollout(env, controller, episodes, seed)
    return {"ref_min_score": random_eval.mean_return, "ref_max_score": expert_eval.mean_return,
            "random_success_rate": random_eval.success_rate, "controller_success_rate": expert_eval.success_rate}


def summarize(episodes: list[dict], refs: dict, task: MazeTask) -> dict:
    returns = np.array([ep["rewards"].sum() for ep in episodes])
    reached = np.array([bool(ep["terminations"][-1]) for ep in episodes])
    from_start = np.array([ep["start_cell"] == task.start_cell for ep in episodes])
    # On the task a trajectory that never reaches the goal scores as a failure: -max_decisions.
    task_returns = np.where(reached, returns, -float(task.max_decisions))[from_start]
    best_on_task = float(task_returns.max()) if len(task_returns) else -float(task.max_decisions)
    span = refs["ref_max_score"] - refs["ref_min_score"]
    return {
        "episodes": len(episodes),
        "transitions": int(sum(len(ep["actions"]) for ep in episodes)),
        "episodes_reaching_goal": int(reached.sum()),
        "episodes_from_start_cell": int(from_start.sum()),
        "episodes_from_start_reaching_goal": int((reached & from_start).sum()),
        "best_return": float(returns.max()),
        "mean_return": float(returns.mean()),
        "best_return_from_start_cell": float(returns[from_start].max()) if from_start.any() else None,
        "best_trajectory_task_return": best_on_task,
        "best_trajectory_normalized_score": 100.0 * (best_on_task - refs["ref_min_score"]) / span,
        **refs,
    }


def write_minari(episodes: list[dict], out: Path, dataset_id: str, refs: dict, horizon: int, description: str,
                 algorithm_name: str = "noisy BFS waypoint controller, 1-3 cell hops",
                 code_permalink: str = "datasets/make_pointmaze_stitch.py"):
    import minari
    from minari.data_collector import EpisodeBuffer

    target = out / dataset_id
    preset = target / PRESET_FILE  # the dataset's hyperparameters are written by hand: kept across regenerations
    kept = preset.read_bytes() if preset.is_file() else None
    if target.exists():
        shutil.rmtree(target)  # Minari refuses to write into an existing dataset folder
    os.environ["MINARI_DATASETS_PATH"] = str(out.resolve())
    buffers = [EpisodeBuffer(id=ep["id"], observations=ep["observations"], actions=ep["actions"],
                             rewards=list(ep["rewards"]), terminations=list(ep["terminations"]),
                             truncations=list(ep["truncations"])) for ep in episodes]
    task_env = make_task_env(max_decisions=horizon)
    minari.create_dataset_from_buffers(
        dataset_id=dataset_id, buffer=buffers, env=task_env.spec, eval_env=make_task_env().spec,
        algorithm_name=algorithm_name, author="offrl kit",
        author_email="offrl@example.org", code_permalink=code_permalink,
        ref_min_score=refs["ref_min_score"], ref_max_score=refs["ref_max_score"],
        description=description, data_format="hdf5",
        requirements=["gymnasium-robotics==1.4.2", "mujoco==4.0.1"],
        observation_space=task_env.observation_space, action_space=task_env.action_space)
    compact_hdf5(target / "data" / "main_data.hdf5")
    if kept is not None:
        preset.write_bytes(kept)


def compact_hdf5(path: Path, compression: str | None = None) -> None:
    """Rewrite Minari's HDF5 file with contiguous datasets and the newest file format: the same groups,
    datasets and attributes that Minari reads, in a sixth of the space (thousands of tiny episodes).
    `compression` ("gzip"): each dataset compressed (h5py and Minari read them as they are)."""
    import h5py

    def copy_group(src, dst):
        dst.attrs.update(src.attrs)
        for name, obj in src.items():
            if isinstance(obj, h5py.Group):
                copy_group(obj, dst.create_group(name))
            else:
                dst.create_dataset(name, data=obj[()], compression=compression if obj.size > 1 else None)
                dst[name].attrs.update(obj.attrs)

    tmp = path.with_suffix(".compact.hdf5")
    with h5py.File(path, "r") as src, h5py.File(tmp, "w", libver="latest") as dst:
        copy_group(src, dst)
    tmp.replace(path)


def write_summary(summary: dict, args: argparse.Namespace, task: MazeTask, started: float) -> None:
    """The dataset's summary.json beside its data: `summary`, the generator's arguments and the task; printed."""
    summary.update({"dataset_id": args.id, "generator": {k: (str(v) if isinstance(v, Path) else v)
                                                         for k, v in vars(args).items() if k != "out"},
                    "task": {"maze": task.maze, "start_cell": task.start_cell, "goal_cell": task.goal_cell,
                             "action_repeat": task.action_repeat, "max_decisions": task.max_decisions}})
    (args.out / args.id / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(json.dumps(summary, indent=2))
    print(f"wrote {args.out / args.id} in {time.time() - started:.1f} s")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parent)
    parser.add_argument("--id", default=DATASET_ID)
    parser.add_argument("--episodes", type=int, default=4000)
    parser.add_argument("--horizon", type=int, default=25, help="decisions per episode")
    parser.add_argument("--max-hops", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--reference-episodes", type=int, default=100)
    args = parser.parse_args(argv)

    t0 = time.time()
    episodes = generate_episodes(args.episodes, args.horizon, args.max_hops, args.seed)
    refs = reference_scores(args.reference_episodes, seed=10_000 + args.seed)
    task = MazeTask()
    summary = summarize(episodes, refs, task)
    if summary["episodes_from_start_reaching_goal"]:
        sys.exit("a generated episode joins the task's start and goal: the dataset would not need stitching")
    description = (f"PointMaze_Medium stitching data: {summary['episodes']} episodes of 1-{args.max_hops} cell hops "
                   f"by a noisy waypoint controller. Task: cell {task.start_cell} to {task.goal_cell}, "
                   f"action repeat {task.action_repeat}, reward -1 per decision, 0 and terminal at the goal. "
                   f"No episode joins start and goal.")
    args.out.mkdir(parents=True, exist_ok=True)
    write_minari(episodes, args.out, args.id, refs, args.horizon, description)
    write_summary(summary, args, task, t0)


if __name__ == "__main__":
    main()

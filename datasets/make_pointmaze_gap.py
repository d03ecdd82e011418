"""Generate `offrl/pointmaze-medium-gap-v0`, the stitching data with a hole, in the Minari format.

The stitching data's episodes (make_pointmaze_stitch.py, the same generator and seed) less every episode that
enters GAP_CELL, the corridor cell (4, 5) that every route from the start (6, 6) to the goal passes. Both
sides of the hole keep their segments, the goal's side its goal-reaching ones, but no transition joins
them: no offline method can carry the goal's value to the start, and an agent that steps across the hole
once, online, finds the rest of the way already learned. The task, reward and reference scores are the
stitching data's.

    python datasets/make_pointmaze_gap.py --out datasets         # prints its wall time
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from make_pointmaze_stitch import (  # noqa: E402
    generate_episodes,
    reference_scores,
    summarize,
    write_minari,
    write_summary,
)

from offrl.data import GAP_DATASET as DATASET_ID  # noqa: E402
from offrl.maze import MazeTask, PointMazeTask, shortest_path  # noqa: E402

GAP_CELL = (4, 5)


def without_cell(episodes: list[dict], cell: tuple[int, int]) -> list[dict]:
    """The episodes none of whose positions lies in `cell`, numbered again from 0."""
    env = PointMazeTask()
    kept = [ep for ep in episodes if all(env.cell_of(obs[:2]) != cell for obs in ep["observations"])]
    return [{**ep, "id": i} for i, ep in enumerate(kept)]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parent)
    parser.add_argument("--id", default=DATASET_ID)
    parser.add_argument("--episodes", type=int, default=4000, help="stitching episodes before the hole is cut")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--reference-episodes", type=int, default=100)
    args = parser.parse_args(argv)

    t0 = time.time()
    task = MazeTask()
    route = shortest_path(PointMazeTask().maze_map, task.start_cell, task.goal_cell)
    if GAP_CELL not in route:
        sys.exit(f"the gap cell {GAP_CELL} is not on the task's route {route}")
    horizon, max_hops = 25, 3  # the stitching data's
    episodes = without_cell(generate_episodes(args.episodes, horizon, max_hops, args.seed), GAP_CELL)
    refs = reference_scores(args.reference_episodes, seed=10_000 + args.seed)  # the stitching data's
    summary = summarize(episodes, refs, task)
    description = (f"PointMaze_Medium stitching data with a hole: the {summary['episodes']} of {args.episodes} "
                   f"1-{max_hops} cell hops (noisy waypoint controller) that never enter cell {GAP_CELL}, on every "
                   f"route from start to goal. Task: cell {task.start_cell} to {task.goal_cell}, action repeat "
                   f"{task.action_repeat}, reward -1 per decision, 0 and terminal at the goal.")
    args.out.mkdir(parents=True, exist_ok=True)
    write_minari(episodes, args.out, args.id, refs, horizon, description,
                 algorithm_name=f"noisy BFS waypoint controller, 1-{max_hops} cell hops, none through {GAP_CELL}",
                 code_permalink="datasets/make_pointmaze_gap.py")
    write_summary({**summary, "gap_cell": list(GAP_CELL)}, args, task, t0)


if __name__ == "__main__":
    main()

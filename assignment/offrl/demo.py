"""The lecture's central result in one command: BC, filtered BC, AWR and IQL on the stitching maze.

    python -m offrl.demo                       # what `make demo` runs: one seed, about 2 minutes on 2 cores
    python -m offrl.demo --seeds 0 1 2         # the same claim on three seeds (`make reference-curves`)

Runs go in parallel worker processes (one torch thread each: on a 2-core laptop two single-thread
processes beat one process with two threads). Writes to --out: learning_curves.png, trajectories.png,
summary.json, curves.json (every evaluation curve as data) and runs/<algo>/seed<k>/ with each run's logs.
Exits 1 if the claim fails on any seed: IQL must beat BC, filtered BC and the dataset's best trajectory
from the task's start.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

import numpy as np

from offrl.data import DEFAULT_DATASET, dataset_path, load_metadata, reference_curves_path
from offrl.train import default_workers, train_many

ALGO_ORDER = ("iql", "awr", "bc", "filtered_bc")  # longest first, so the pool finishes together


def read_curve(run_dir: Path) -> dict:
    with open(run_dir / "progress.csv") as f:
        rows = list(csv.DictReader(f))
    return {"step": [int(r["step"]) for r in rows], "normalized_score": [float(r["normalized_score"]) for r in rows],
            "success_rate": [float(r["success_rate"]) for r in rows], "return": [float(r["return"]) for r in rows]}


def dataset_summary(dataset: str) -> dict:
    path = dataset_path(dataset) / "summary.json"
    return json.loads(path.read_text()) if path.is_file() else {}


def run_all(algos, seeds, dataset, impl, steps, eval_every, eval_episodes, out: Path, jobs: int) -> list[dict]:
    runs = [{"algo": a, "seed": s, "dataset": dataset, "impl": impl, "steps": steps, "eval_every": eval_every,
             "eval_episodes": eval_episodes, "out": str(out / "runs" / a / f"seed{s}")}
            for s in seeds for a in algos]
    return train_many(runs, jobs, desc="demo")


def summarize(finals: list[dict], algos, seeds, data_summary: dict, wall: float) -> dict:
    methods = {}
    for algo in algos:
        runs = sorted((f for f in finals if f["algo"] == algo), key=lambda f: f["seed"])
        pick = lambda key, runs=runs: np.array([r[key] for r in runs], dtype=float)
        methods[algo] = {
            "normalized_score_mean": float(pick("normalized_score").mean()),
            "normalized_score_std": float(pick("normalized_score").std()),
            "return_mean": float(pick("return").mean()), "success_rate_mean": float(pick("success_rate").mean()),
            "steps": runs[0]["steps"], "steps_per_second_mean": float(pick("steps_per_second").mean()),
            "wall_seconds_mean": float(pick("wall_seconds").mean()),
            "per_seed": [{k: r[k] for k in ("seed", "normalized_score", "return", "success_rate", "wall_seconds",
                                            "steps_per_second")} for r in runs]}
    best = data_summary.get("best_trajectory_normalized_score")
    claim = None
    if {"iql", "bc", "filtered_bc"} <= set(methods):
        per_seed = []
        for seed in seeds:
            score = {f["algo"]: f["normalized_score"] for f in finals if f["seed"] == seed}
            per_seed.append(score["iql"] > max(score["bc"], score["filtered_bc"], best if best is not None else -1e9))
        claim = {"statement": "IQL beats BC, filtered BC and the dataset's best trajectory from the start",
                 "holds_on_every_seed": all(per_seed), "per_seed": dict(zip(map(str, seeds), per_seed))}
    return {"seeds": list(seeds), "wall_seconds": round(wall, 1), "methods": methods,
            "dataset": {k: data_summary.get(k) for k in (
                "dataset_id", "episodes", "transitions", "best_return", "mean_return", "best_return_from_start_cell",
                "episodes_from_start_reaching_goal", "best_trajectory_task_return",
                "best_trajectory_normalized_score", "ref_min_score", "ref_max_score")},
            "claim": claim}


def print_table(summary: dict) -> None:
    print(f"\n{'method':<14}{'normalized score':>20}{'return':>10}{'success':>9}{'steps':>8}{'steps/s':>9}"
          f"{'wall s':>8}")
    for algo, m in summary["methods"].items():
        print(f"{algo:<14}{m['normalized_score_mean']:>12.1f} +- {m['normalized_score_std']:<5.1f}"
              f"{m['return_mean']:>10.1f}{100 * m['success_rate_mean']:>8.0f}%{m['steps']:>8}"
              f"{m['steps_per_second_mean']:>9.0f}{m['wall_seconds_mean']:>8.0f}")
    d = summary["dataset"]
    if d.get("best_return") is not None:
        print(f"dataset: best trajectory return {d['best_return']:.0f} (anywhere), mean {d['mean_return']:.1f}; "
              f"from the start cell none reaches the goal "
              f"(best on the task: {d['best_trajectory_task_return']:.0f}, "
              f"normalized {d['best_trajectory_normalized_score']:.0f})")
    if summary["claim"]:
        verdict = "holds" if summary["claim"]["holds_on_every_seed"] else "FAILS"
        print(f"claim: {summary['claim']['statement']}: {verdict} on seeds {summary['seeds']}")
    print(f"demo wall time: {summary['wall_seconds']:.0f} s")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", default=DEFAULT_DATASET)
    parser.add_argument("--impl", default="solutions")
    parser.add_argument("--algos", nargs="+", default=list(ALGO_ORDER), choices=ALGO_ORDER)
    parser.add_argument("--seeds", nargs="+", type=int, default=[0])
    parser.add_argument("--steps", type=int, default=15_000)
    parser.add_argument("--eval-every", type=int, default=2_500)
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument("--jobs", type=int, default=default_workers(),
                        help="parallel worker processes (default: one per core)")
    parser.add_argument("--out", type=Path, default=Path("results/demo"))
    parser.add_argument("--no-plots", action="store_true")
    parser.add_argument("--save-reference", action="store_true",
                        help="also write the curves as the kit's reference curves (what `make reference-curves` does)")
    args = parser.parse_args(argv)

    t0 = time.time()
    dataset_path(args.dataset)  # a clear error before any worker starts
    args.out.mkdir(parents=True, exist_ok=True)
    finals = run_all(args.algos, args.seeds, args.dataset, args.impl, args.steps, args.eval_every,
                     args.eval_episodes, args.out, args.jobs)
    summary = summarize(finals, args.algos, args.seeds, dataset_summary(args.dataset), time.time() - t0)
    write_curves(args, args.out / "curves.json")
    holds = summary["claim"] is None or summary["claim"]["holds_on_every_seed"]
    if args.save_reference and holds:
        write_curves(args, reference_curves_path())
        print(f"wrote the reference curves {reference_curves_path()}")
    if not args.no_plots:
        make_figures(args, summary)
    summary["wall_seconds"] = round(time.time() - t0, 1)
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print_table(summary)
    print(f"wrote {args.out}/summary.json" + ("" if args.no_plots else ", learning_curves.png, trajectories.png"))
    return 0 if holds else 1


def git_commit() -> str | None:
    import subprocess

    try:
        root = Path(__file__).resolve().parents[2]
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                                check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, check=True).stdout.strip()
        return commit + ("-dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return None


def write_curves(args, path: Path) -> None:
    """Every run's evaluation curve as data, with what produced it (the reference curves' format)."""
    curves = {a: [{"seed": s, **read_curve(args.out / "runs" / a / f"seed{s}")} for s in args.seeds]
              for a in args.algos}
    configs = {a: json.loads((args.out / "runs" / a / f"seed{args.seeds[0]}" / "config.json").read_text())["config"]
               for a in args.algos}
    path.write_text(json.dumps({"commit": git_commit(), "dataset": args.dataset, "impl": args.impl,
                                "steps": args.steps, "eval_every": args.eval_every,
                                "eval_episodes": args.eval_episodes, "seeds": list(args.seeds),
                                "configs": configs, "curves": curves}, indent=1) + "\n")


def make_figures(args, summary: dict) -> None:
    from offrl.maze import MAZES
    from offrl.plots import plot_learning_curves, plot_rollouts

    curves = {a: [read_curve(args.out / "runs" / a / f"seed{s}") for s in args.seeds] for a in args.algos}
    plot_learning_curves(curves, args.out / "learning_curves.png",
                         summary["dataset"].get("best_trajectory_normalized_score"),
                         title="IQL stitches segments that BC and filtered BC can only copy")
    task = json.loads(load_metadata(args.dataset)["eval_env_spec"])["kwargs"]
    maze = MAZES[task.get("maze", "medium")]
    paths, success = {}, {}
    for a in args.algos:
        rollouts = np.load(args.out / "runs" / a / f"seed{args.seeds[0]}" / "rollouts.npz")
        paths[a] = [rollouts[k] for k in rollouts.files if k.startswith("arr_")]
        success[a] = float(rollouts["successes"].mean())
    plot_rollouts(paths, maze, task.get("start_cell", (6, 6)), task.get("goal_cell", (6, 1)),
                  args.out / "trajectories.png", success)


if __name__ == "__main__":
    sys.exit(main())

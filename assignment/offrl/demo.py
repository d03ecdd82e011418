"""The lecture's central result in one command: BC, filtered BC, AWR and IQL on the stitching maze.

    python -m offrl.demo                       # what `make demo` runs: one seed
    python -m offrl.demo --seeds 0 1 2         # the same claim on three seeds
    python -m offrl.demo --algos all --datasets offrl/pointmaze-medium-stitch-v0 offrl/pointmaze-medium-routes-v0
                                               # every method on both datasets (`make demo-all`)

Runs go in parallel worker processes (one torch thread each: on a 2-core laptop two single-thread
processes beat one process with two threads). Writes to --out (one dataset) or --out/<dataset name>/ (several):
learning_curves.png, trajectories.png, summary.json, curves.json (every evaluation curve as data) and
runs/<algo>/seed<k>/ with each run's logs. Exits 1 if a dataset's claim fails on any seed: on data that needs
stitching (no episode joins the task's start and goal) IQL must beat BC, filtered BC and the dataset's best
trajectory from the start; on data with whole routes, filtered BC must beat BC.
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
from offrl.evaluation import normalized_score
from offrl.train import default_workers, evaluate_run, train_many

ALGO_ORDER = ("iql", "awr", "bc", "filtered_bc")  # the demo's claim; longest first, so the pool finishes together
ALL_ALGOS = ("combo", "cql", "mopo", "actor_critic", "bcq", "awac", "iql", "awr", "rcbc", "bc",
             "filtered_bc")  # every method, longest first
# the test-time target returns at which each return-conditioned BC run is evaluated again (the lecture's "pass in
# a high return at test time"): from a return no episode beats to the goal reached at once
TARGET_RETURNS = (-120.0, -90.0, -60.0, -45.0, -30.0, -20.0, -10.0, 0.0)


def read_curve(run_dir: Path) -> dict:
    """A run's evaluations: step, normalized score, success rate, return, discounted return and, for methods
    with critics, q_initial (the critics' estimate of that discounted return); for fine-tuning runs also
    env_step (`offrl.finetune`)."""
    with open(run_dir / "progress.csv") as f:
        rows = list(csv.DictReader(f))
    curve = {key: [int(r[key]) for r in rows] for key in ("env_step", "step") if not rows or rows[0].get(key)}
    for key in ("normalized_score", "success_rate", "return", "discounted_return", "q_initial"):
        if rows and rows[0].get(key) not in (None, ""):
            curve[key] = [float(r[key]) for r in rows]
    return curve


def dataset_summary(dataset: str) -> dict:
    path = dataset_path(dataset) / "summary.json"
    return json.loads(path.read_text()) if path.is_file() else {}


def run_dir(out: Path, datasets: list[str], dataset: str) -> Path:
    """A dataset's output folder: --out itself for one dataset, --out/<dataset name> for several."""
    return out if len(datasets) == 1 else out / Path(dataset).name


def run_all(algos, seeds, datasets, impl, steps, eval_every, eval_episodes, out: Path, jobs: int) -> list[dict]:
    runs = [{"algo": a, "seed": s, "dataset": d, "impl": impl, "steps": steps, "eval_every": eval_every,
             "eval_episodes": eval_episodes, "out": str(run_dir(out, datasets, d) / "runs" / a / f"seed{s}")}
            for a in algos for d in datasets for s in seeds]  # the longest method's runs first: the pool ends together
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
    claim = dataset_claim(finals, seeds, data_summary)
    return {"seeds": list(seeds), "wall_seconds": round(wall, 1), "methods": methods,
            "dataset": {k: data_summary.get(k) for k in (
                "dataset_id", "episodes", "transitions", "best_return", "mean_return", "best_return_from_start_cell",
                "episodes_from_start_reaching_goal", "best_trajectory_task_return",
                "best_trajectory_normalized_score", "ref_min_score", "ref_max_score")},
            "claim": claim}


def dataset_claim(finals: list[dict], seeds, data_summary: dict) -> dict | None:
    """What the dataset shows, checked on every seed: stitching data (no episode from the start reaches the
    goal) that IQL beats BC, filtered BC and its best trajectory from the start; data with whole routes that
    filtered BC beats BC. None when the runs lack a method the claim needs."""
    if "episodes_from_start_reaching_goal" not in data_summary:  # not a maze dataset: no claim
        return None
    algos = {f["algo"] for f in finals}
    stitching = data_summary["episodes_from_start_reaching_goal"] == 0
    if stitching and {"iql", "bc", "filtered_bc"} <= algos:
        best = data_summary.get("best_trajectory_normalized_score")
        statement = "IQL beats BC, filtered BC and the dataset's best trajectory from the start"

        def holds(score):
            return score["iql"] > max(score["bc"], score["filtered_bc"], best if best is not None else -1e9)
    elif not stitching and {"bc", "filtered_bc"} <= algos:
        statement = "filtered BC beats BC"

        def holds(score):
            return score["filtered_bc"] > score["bc"]
    else:
        return None
    per_seed = [holds({f["algo"]: f["normalized_score"] for f in finals if f["seed"] == seed}) for seed in seeds]
    return {"statement": statement, "holds_on_every_seed": all(per_seed),
            "per_seed": dict(zip(map(str, seeds), per_seed))}


def print_table(summary: dict) -> None:
    print(f"\n{'method':<14}{'normalized score':>20}{'return':>10}{'success':>9}{'steps':>8}{'steps/s':>9}"
          f"{'wall s':>8}")
    for algo, m in summary["methods"].items():
        print(f"{algo:<14}{m['normalized_score_mean']:>12.1f} +- {m['normalized_score_std']:<5.1f}"
              f"{m['return_mean']:>10.1f}{100 * m['success_rate_mean']:>8.0f}%{m['steps']:>8}"
              f"{m['steps_per_second_mean']:>9.0f}{m['wall_seconds_mean']:>8.0f}")
    d = summary["dataset"]
    if d.get("best_trajectory_task_return") is not None:
        reaching = d.get("episodes_from_start_reaching_goal") or 0
        print(f"dataset: best trajectory return {d['best_return']:.0f} (anywhere), mean {d['mean_return']:.1f}; "
              f"from the start cell {reaching or 'none'} reach{'es' if reaching < 2 else ''} the goal "
              f"(best on the task: {d['best_trajectory_task_return']:.0f}, "
              f"normalized {d['best_trajectory_normalized_score']:.0f})")
    if summary["claim"]:
        verdict = "holds" if summary["claim"]["holds_on_every_seed"] else "FAILS"
        print(f"claim: {summary['claim']['statement']}: {verdict} on seeds {summary['seeds']}")
    print(f"demo wall time: {summary['wall_seconds']:.0f} s")


def print_overview(summaries: dict[str, dict]) -> None:
    """Every method's final normalized score (mean +- std over seeds) on every dataset, side by side."""
    names = [Path(d).name.removeprefix("pointmaze-medium-") for d in summaries]
    width = max(22, *(len(n) + 2 for n in names))
    print(f"\n{'method':<14}" + "".join(f"{n:>{width}}" for n in names))
    algos = list(dict.fromkeys(a for s in summaries.values() for a in s["methods"]))
    for algo in algos:
        cells = [f"{m['normalized_score_mean']:.1f} +- {m['normalized_score_std']:.1f}" if m else "-"
                 for m in (s["methods"].get(algo) for s in summaries.values())]
        print(f"{algo:<14}" + "".join(f"{c:>{width}}" for c in cells))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", "--datasets", dest="datasets", nargs="+", default=[DEFAULT_DATASET],
                        help="one dataset id (or Minari folder) or several")
    parser.add_argument("--impl", default="solutions")
    parser.add_argument("--algos", nargs="+", default=list(ALGO_ORDER), choices=list(ALL_ALGOS) + ["all"],
                        help="methods to run (all: every method of the kit)")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0])
    parser.add_argument("--steps", type=int, default=15_000)
    parser.add_argument("--eval-every", type=int, default=2_500)
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument("--jobs", type=int, default=default_workers(),
                        help="parallel worker processes (default: one per core)")
    parser.add_argument("--out", type=Path, default=Path("results/demo"))
    parser.add_argument("--no-plots", action="store_true")
    parser.add_argument("--save-reference", action="store_true",
                        help="also write the curves as the kit's reference curves (what `make reference-curves` does; "
                             "with some methods only, theirs replace those of the reference file)")
    args = parser.parse_args(argv)
    if "all" in args.algos:
        args.algos = list(ALL_ALGOS)

    t0 = time.time()
    args.commit = git_commit()  # before this run writes anything: a reference file written first is no change
    merging = args.save_reference and not set(args.algos) >= set(ALL_ALGOS)
    for dataset in args.datasets:
        dataset_path(dataset)  # a clear error before any worker starts
        if merging:
            refuse_to_merge(shared_settings(args, dataset), reference_curves_path(dataset))
    args.out.mkdir(parents=True, exist_ok=True)
    finals = run_all(args.algos, args.seeds, args.datasets, args.impl, args.steps, args.eval_every,
                     args.eval_episodes, args.out, args.jobs)
    summaries, holds = {}, True
    for dataset in args.datasets:
        out = run_dir(args.out, args.datasets, dataset)
        mine = [f for f in finals if Path(f["out"]).is_relative_to(out / "runs")]
        summary = summarize(mine, args.algos, args.seeds, dataset_summary(dataset), time.time() - t0)
        dataset_holds = summary["claim"] is None or summary["claim"]["holds_on_every_seed"]
        holds &= dataset_holds
        save_reference = args.save_reference and dataset_holds
        curves = curves_file(args, dataset, out)
        (out / "curves.json").write_text(json.dumps(curves, indent=1) + "\n")
        if save_reference:
            reference = reference_curves_path(dataset)
            if merging:
                curves = merged_with(curves, reference)
            reference.write_text(json.dumps(curves, indent=1) + "\n")
            print(f"wrote the reference curves {reference}")
        figures = [] if args.no_plots else make_figures(args, dataset, out, summary)
        summary["wall_seconds"] = round(time.time() - t0, 1)
        (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        if len(args.datasets) > 1:
            print(f"\n== {dataset}")
        print_table(summary)
        print(f"wrote {', '.join([f'{out}/summary.json', *figures])}")
        summaries[dataset] = summary
    if len(args.datasets) > 1:
        print_overview(summaries)
        (args.out / "summary.json").write_text(json.dumps(summaries, indent=2) + "\n")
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


def curves_file(args, dataset: str, out: Path) -> dict:
    """Every run's evaluation curve as data, with what produced it (the reference curves' format): each method's
    curves, config and commit, and the settings the runs share."""
    curves = {a: [{"seed": s, **read_curve(out / "runs" / a / f"seed{s}")} for s in args.seeds] for a in args.algos}
    configs = {a: json.loads((out / "runs" / a / f"seed{args.seeds[0]}" / "config.json").read_text())["config"]
               for a in args.algos}
    extra = {"target_sweep": target_sweep(out, dataset, args.seeds, args.eval_episodes)} if "rcbc" in args.algos \
        else {}
    return {"commits": {a: args.commit for a in args.algos}, **shared_settings(args, dataset), "configs": configs,
            "curves": curves, **extra}


SHARED_SETTINGS = ("dataset", "impl", "steps", "eval_every", "eval_episodes", "seeds")  # one reference file's


def shared_settings(args, dataset: str) -> dict:
    return {"dataset": dataset, "impl": args.impl, "steps": args.steps, "eval_every": args.eval_every,
            "eval_episodes": args.eval_episodes, "seeds": list(args.seeds)}


def refuse_to_merge(curves: dict, path: Path, kept: dict | None = None) -> None:
    """Exit with a clear error when the reference file `path` (its contents `kept`, read here if not given) holds
    runs of other settings than `curves`."""
    if kept is None:
        if not path.is_file():
            return
        kept = json.loads(path.read_text())
    differ = [k for k in SHARED_SETTINGS if kept.get(k) != curves[k]]
    if differ:
        raise SystemExit(f"error: {path} was measured with other {', '.join(differ)}: rerun every method "
                         "(`make reference-curves`) rather than merge")


def merged_with(curves: dict, path: Path) -> dict:
    """`curves` with the methods of the reference file `path` that it lacks, theirs kept as they are (so that a
    method added to the kit joins the reference curves without rerunning the others)."""
    if not path.is_file():
        return curves
    kept = json.loads(path.read_text())
    refuse_to_merge(curves, path, kept)
    old = [a for a in kept["configs"] if a not in curves["configs"]]
    commits = kept.get("commits") or {a: kept["commit"] for a in kept["configs"]}
    merged = {**curves, **{k: {**{a: kept[k][a] for a in old}, **curves[k]} for k in ("configs", "curves")},
              "commits": {**{a: commits[a] for a in old}, **curves["commits"]}}
    if "target_sweep" in kept and "target_sweep" not in curves:
        merged["target_sweep"] = kept["target_sweep"]
    return merged


def target_sweep(out: Path, dataset: str, seeds, episodes: int) -> dict:
    """Each seed's final return-conditioned BC policy evaluated at every target return of TARGET_RETURNS."""
    metadata, runs = load_metadata(dataset), []
    for seed in seeds:
        results = [evaluate_run(out / "runs" / "rcbc" / f"seed{seed}", episodes, target_return=t)
                   for t in TARGET_RETURNS]
        runs.append({"seed": seed, "success_rate": [r.success_rate for r in results], "normalized_score": [
            normalized_score(r.mean_return, metadata["ref_min_score"], metadata["ref_max_score"]) for r in results]})
    return {"target_returns": list(TARGET_RETURNS), "runs": runs}


def is_maze(metadata: dict) -> bool:
    """The dataset's evaluation task is the kit's maze (its figures show trajectories through the maze)."""
    spec = json.loads(metadata.get("eval_env_spec") or metadata.get("env_spec") or "{}")
    return str(spec.get("entry_point", "")).startswith("offrl.maze:")


def make_figures(args, dataset: str, out: Path, summary: dict) -> list[str]:
    """The dataset's figures in `out`; returns their names."""
    from offrl.maze import MAZES
    from offrl.plots import plot_learning_curves, plot_rollouts

    curves = {a: [read_curve(out / "runs" / a / f"seed{s}") for s in args.seeds] for a in args.algos}
    metadata = load_metadata(dataset)
    if not is_maze(metadata):
        plot_learning_curves(curves, out / "learning_curves.png", title=f"{Path(dataset).name}: offline RL on the "
                             "data of an online agent", maze=False)
        return ["learning_curves.png"]
    stitching = summary["dataset"].get("episodes_from_start_reaching_goal") == 0
    plot_learning_curves(curves, out / "learning_curves.png",
                         summary["dataset"].get("best_trajectory_normalized_score"),
                         title="IQL stitches segments that BC and filtered BC can only copy" if stitching else
                         f"{Path(dataset).name}: whole routes of mixed quality", stitching=stitching)
    task = json.loads(metadata["eval_env_spec"])["kwargs"]
    maze = MAZES[task.get("maze", "medium")]
    paths, success = {}, {}
    for a in args.algos:
        rollouts = np.load(out / "runs" / a / f"seed{args.seeds[0]}" / "rollouts.npz")
        paths[a] = [rollouts[k] for k in rollouts.files if k.startswith("arr_")]
        success[a] = float(rollouts["successes"].mean())
    plot_rollouts(paths, maze, task.get("start_cell", (6, 6)), task.get("goal_cell", (6, 1)),
                  out / "trajectories.png", success)
    return ["learning_curves.png", "trajectories.png"]


if __name__ == "__main__":
    sys.exit(main())

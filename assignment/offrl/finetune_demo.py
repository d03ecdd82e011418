"""Offline pre-training, then online fine-tuning, for IQL, CQL and AWAC on two datasets, in one command.

    python -m offrl.finetune_demo                                # seed 0 (`--seeds 0 1 2`: the claim on three)
    python -m offrl.finetune_demo --seeds 0 1 2 --save-reference # `make finetune-curves`: the reference file

Every method and seed is pre-trained offline (`offrl.train`, `--pretrain-steps` updates) and then fine-tuned
online (`offrl.finetune`), on two datasets:

- offrl/pointmaze-medium-gap-v0, the stitching segments less those through one corridor cell: offline, no
  method reaches the goal; online, the policy must find the missing cell. IQL also learns from scratch there
  (the same agent, no data): the baseline fine-tuning must beat for the same environment steps.
- offrl/pointmaze-medium-routes-v0, whole routes: offline the critics' methods already succeed, and what
  fine-tuning shows is whether the first online steps lose what was learned (the "unlearning dip").

Writes --out/summary.json (per method: final and area-under-curve scores, environment steps to 90% success,
the dip's depth and length, wall time per run, each as mean, min and max over seeds), --out/finetune_curves.png
and runs/<dataset>/<algo>-<start>/seed<k>/ (the runs as `offrl.finetune` writes them, the offline run in
pretrain/). `--save-reference` also writes notebooks/reference_finetune.json, the curves as data with the
commit and settings. Exits 1 unless the claim holds on every seed: on the gap dataset IQL fine-tuned reaches
90% success from the start, which offline IQL does not, in fewer environment steps than IQL from scratch.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from offrl.data import GAP_DATASET, ROUTES_DATASET, dataset_path, kit_root
from offrl.demo import git_commit, read_curve
from offrl.finetune import OnlineSettings, finetune
from offrl.train import DEFAULT_STEPS, default_workers, train_many

STUDY_ALGOS = ("cql", "iql", "awac")  # longest first, so the pool finishes together
SUCCESS_MARK = 0.9        # "env steps to 90% success": the first evaluation at or above it
DIP_TOLERANCE = 10.0      # normalized-score points below the offline score that count as a dip
REFERENCE_FILE = "reference_finetune.json"


@dataclass(frozen=True)
class Study:
    """What one dataset's runs do: fine-tuning's settings, and which methods also learn from scratch."""
    settings: OnlineSettings
    scratch: tuple[str, ...]


STUDIES = {
    GAP_DATASET: Study(OnlineSettings(env_steps=10_000, eval_every=500), scratch=("iql",)),
    ROUTES_DATASET: Study(OnlineSettings(env_steps=5_000, eval_every=250), scratch=()),
}


def reference_path() -> Path:
    return kit_root() / "notebooks" / REFERENCE_FILE


def run_folder(out: Path, dataset: str, algo: str, start: str, seed: int) -> Path:
    return out / "runs" / Path(dataset).name / f"{algo}-{start}" / f"seed{seed}"


def jobs(datasets, algos, seeds, pretrain_steps: int, impl: str, out: Path) -> list[dict]:
    """Every run as `finetune`'s keyword arguments, the fine-tuning runs (with their pre-training) first."""
    runs = [dict(algo=a, dataset=d, impl=impl, seed=s, pretrain_steps=pretrain_steps, settings=STUDIES[d].settings,
                 out=str(run_folder(out, d, a, "finetune", s))) for a in algos for d in datasets for s in seeds]
    runs += [dict(algo=a, dataset=d, impl=impl, seed=s, scratch=True, settings=STUDIES[d].settings,
                  out=str(run_folder(out, d, a, "scratch", s)))
             for d in datasets for a in STUDIES[d].scratch if a in algos for s in seeds]
    return runs


def area_under_curve(curve: dict, key: str) -> float:
    """The curve's mean over environment steps (trapezoids): the score a run holds on average while learning."""
    x, y = np.asarray(curve["env_step"], float), np.asarray(curve[key], float)
    return float(np.trapezoid(y, x) / (x[-1] - x[0])) if len(x) > 1 else float(y[0])


def steps_to_success(curve: dict, mark: float = SUCCESS_MARK) -> int | None:
    """The first evaluation's environment step with a success rate of at least `mark`; None if none has."""
    return next((step for step, rate in zip(curve["env_step"], curve["success_rate"]) if rate >= mark), None)


def dip(curve: dict, tolerance: float = DIP_TOLERANCE) -> dict:
    """How far and how long the normalized score fell below where fine-tuning started: depth = start minus the
    lowest score (0 if it never fell); length = environment steps from the first evaluation more than
    `tolerance` below the start to the first later one back within it (to the run's end, recovered False)."""
    steps, score = curve["env_step"], np.asarray(curve["normalized_score"], float)
    below = np.flatnonzero(score < score[0] - tolerance)
    if len(below) == 0:
        return {"depth": round(max(0.0, float(score[0] - score.min())), 2), "length": 0, "recovered": True}
    back = next((i for i in range(below[0], len(score)) if score[i] >= score[0] - tolerance), None)
    end = steps[back] if back is not None else steps[-1]
    return {"depth": round(float(score[0] - score.min()), 2), "length": int(end - steps[below[0]]),
            "recovered": back is not None}


def spread(values) -> dict | None:
    """Mean, min and max over seeds (None when any seed has no value, e.g. never reached 90%)."""
    values = list(values)
    if not values or any(v is None for v in values):
        return None
    return {"mean": round(float(np.mean(values)), 2), "min": round(float(min(values)), 2),
            "max": round(float(max(values)), 2)}


def describe(curves: list[dict], walls: list[float]) -> dict:
    """One method's curves over seeds, summed up."""
    dips = [dip(c) for c in curves]
    return {"final_score": spread(c["normalized_score"][-1] for c in curves),
            "final_success": spread(c["success_rate"][-1] for c in curves),
            "auc_score": spread(area_under_curve(c, "normalized_score") for c in curves),
            "auc_success": spread(area_under_curve(c, "success_rate") for c in curves),
            "steps_to_90": [steps_to_success(c) for c in curves],
            "dip_depth": spread(d["depth"] for d in dips), "dip_length": [d["length"] for d in dips],
            "dip_recovered": [d["recovered"] for d in dips], "wall_seconds": spread(walls)}


def collect(out: Path, datasets, algos, seeds) -> dict:
    """Per dataset: every curve (offline = the pre-training runs over updates, the others over env steps) and
    its summary."""
    result = {}
    for dataset in datasets:
        curves, summary = {}, {}
        for algo in algos:
            for start in ("finetune", "scratch"):
                folders = [run_folder(out, dataset, algo, start, s) for s in seeds]
                if not all((f / "final.json").is_file() for f in folders):
                    continue
                curves.setdefault(algo, {})[start] = [{"seed": s, **read_curve(f)} for s, f in zip(seeds, folders)]
                walls = [json.loads((f / "final.json").read_text())["wall_seconds"] for f in folders]
                summary[f"{algo}-{start}"] = describe(curves[algo][start], walls)
                if start == "finetune":
                    offline = [{"seed": s, **read_curve(f / "pretrain")} for s, f in zip(seeds, folders)]
                    curves[algo]["offline"] = offline
                    summary[f"{algo}-offline"] = {
                        "final_score": spread(c["normalized_score"][-1] for c in offline),
                        "final_success": spread(c["success_rate"][-1] for c in offline),
                        "wall_seconds": spread(json.loads((f / "pretrain" / "final.json").read_text())[
                            "wall_seconds"] for f in folders)}
        result[dataset] = {"settings": asdict(STUDIES[dataset].settings), "curves": curves, "summary": summary}
    return result


def gap_claim(results: dict, seeds) -> dict | None:
    """IQL on the gap dataset, on every seed: offline below 90% success, fine-tuned at 90% or more by the end
    and reaching it in fewer environment steps than from scratch (never reaching it counts as slowest)."""
    curves = results.get(GAP_DATASET, {}).get("curves", {}).get("iql", {})
    if not {"offline", "finetune", "scratch"} <= set(curves):
        return None
    never = float("inf")
    per_seed = {}
    for offline, tuned, scratch in zip(curves["offline"], curves["finetune"], curves["scratch"]):
        reach_tuned, reach_scratch = steps_to_success(tuned), steps_to_success(scratch)
        per_seed[str(offline["seed"])] = bool(
            offline["success_rate"][-1] < SUCCESS_MARK and tuned["success_rate"][-1] >= SUCCESS_MARK
            and (reach_tuned if reach_tuned is not None else never)
            < (reach_scratch if reach_scratch is not None else never))
    return {"statement": "on the gap dataset IQL fine-tuned reaches 90% success, offline IQL does not, and "
                         "IQL from scratch takes more environment steps", "holds_on_every_seed": all(per_seed.values()),
            "per_seed": per_seed, "seeds": list(seeds)}


def print_table(results: dict) -> None:
    def cell(entry):
        return "-" if entry is None else f"{entry['mean']:.1f} [{entry['min']:.0f}, {entry['max']:.0f}]"

    for dataset, result in results.items():
        print(f"\n== {dataset}: {result['settings']['env_steps']} environment steps")
        print(f"{'run':<16}{'final score':>20}{'final success':>16}{'AUC score':>20}{'to 90%':>20}{'dip':>16}"
              f"{'wall s':>20}")
        for name, s in result["summary"].items():
            success = "-" if s["final_success"] is None else f"{100 * s['final_success']['mean']:.0f}%"
            reach = ",".join("never" if v is None else str(v) for v in s.get("steps_to_90", [])) or "-"
            dip_text = "-" if "dip_depth" not in s else f"{s['dip_depth']['mean']:.1f} / {max(s['dip_length'])}"
            print(f"{name:<16}{cell(s['final_score']):>20}{success:>16}{cell(s.get('auc_score')):>20}{reach:>20}"
                  f"{dip_text:>16}{cell(s['wall_seconds']):>20}")
    print("(dip: mean depth in score points / longest length in env steps; offline rows: the pre-training runs)")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--datasets", nargs="+", default=list(STUDIES), choices=list(STUDIES))
    parser.add_argument("--algos", nargs="+", default=list(STUDY_ALGOS), choices=list(STUDY_ALGOS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0])
    parser.add_argument("--pretrain-steps", type=int, default=DEFAULT_STEPS)
    parser.add_argument("--impl", default="solutions")
    parser.add_argument("--jobs", type=int, default=default_workers())
    parser.add_argument("--out", type=Path, default=Path("results/finetune"))
    parser.add_argument("--no-plots", action="store_true")
    parser.add_argument("--save-reference", action="store_true",
                        help=f"also write notebooks/{REFERENCE_FILE} (what `make finetune-curves` does)")
    args = parser.parse_args(argv)
    for dataset in args.datasets:
        dataset_path(dataset)  # a clear error before any worker starts

    t0, commit = time.time(), git_commit()
    runs = jobs(args.datasets, args.algos, args.seeds, args.pretrain_steps, args.impl, args.out)
    total = sum(r["settings"].env_steps + r.get("pretrain_steps", 0) for r in runs)
    train_many(runs, args.jobs, desc="fine-tuning", function=finetune, total=total, unit="step")
    results = collect(args.out, args.datasets, args.algos, args.seeds)
    claim = gap_claim(results, args.seeds)
    record = {"commit": commit, "impl": args.impl, "pretrain_steps": args.pretrain_steps, "seeds": args.seeds,
              "eval_episodes": OnlineSettings().eval_episodes, "wall_seconds": round(time.time() - t0, 1),
              "claim": claim, "datasets": results}
    text = json.dumps(record, indent=1) + "\n"
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "summary.json").write_text(text)
    holds = claim is None or claim["holds_on_every_seed"]
    if args.save_reference and holds:
        reference_path().write_text(text)
        print(f"wrote the reference curves {reference_path()}")
    if not args.no_plots:
        from offrl.plots import plot_finetune_curves

        plot_finetune_curves(results, args.out / "finetune_curves.png")
    print_table(results)
    if claim:
        print(f"claim: {claim['statement']}: {'holds' if holds else 'FAILS'} on seeds {args.seeds}")
    print(f"wrote {args.out}/summary.json" + ("" if args.no_plots else ", finetune_curves.png")
          + f"; wall time {record['wall_seconds']:.0f} s")
    return 0 if holds else 1


if __name__ == "__main__":
    sys.exit(main())

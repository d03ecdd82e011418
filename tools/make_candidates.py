"""The candidate policies that offline selection chooses among (HOMEWORK.md section 10), made by one command.

    python tools/make_candidates.py              # the public set: datasets/offrl/<dataset>/candidates/
    python tools/make_candidates.py --hidden     # the grader's own set: autograder/candidates/<dataset>/
    python tools/make_candidates.py --standin    # 10d's public stand-in: datasets/offrl/<dataset>/candidates-10d/

Trains the reference methods on the training split (the validation tenth held out: `split_validation`)
with checkpoints, keeps the checkpoints each run names, and rolls each kept policy out
`--episodes` times from the task's start (seeds EVAL_SEED + i, as every evaluation): its true discounted and
undiscounted return. Writes <name>.pt (the policy's and, where the method has them, its critics' and value's
weights) per candidate and candidates.json (settings, true returns, the normalizer). The hidden set trains
other seeds and other settings, so its policies are ones the public set never shows. The stand-in is the
hidden set's recipe on another seed: what 10d grades, in a set a student can check a FQE on before submitting.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "assignment"))

from offrl.data import ROUTES_DATASET, Normalizer, dataset_path, load_metadata  # noqa: E402
from offrl.evaluation import evaluate_policy, normalized_score  # noqa: E402
from offrl.networks import GaussianPolicy  # noqa: E402
from offrl.selection import STANDIN_FOLDER  # noqa: E402
from offrl.train import EVAL_SEED, make_eval_envs, train_many  # noqa: E402

# Per set: the seed of its runs and its runs, (method, settings, training steps, the steps whose checkpoints are
# kept). The public set mixes policies that stay near the data (filtered BC, AWR, BC) with ones that leave it
# (early IQL, IQL at an expectile that overestimates, CQL): the criteria differ most between the two kinds.
# The hidden set is the grader's: other seeds and settings, policies close to the data (filtered BC that keeps
# at least 60%, BC) and fully trained IQL, CQL and AWR, which leave the data where it pays and so imitate it
# worse than their returns would suggest (FQE still evaluates them: no early checkpoint of a method that
# overestimates), kept from the best down where their true returns lie at least HIDDEN_GAP apart, so that its
# order is one FQE can tell.
RUNS = {
    "public": {"seed": 0, "runs": [
        ("iql", {}, 15_000, (2_500, 7_500, 15_000)), ("iql", {"expectile": 0.9}, 15_000, (5_000, 15_000)),
        ("cql", {}, 15_000, (2_500, 7_500, 15_000)), ("awr", {}, 15_000, (2_500, 15_000)),
        ("bc", {}, 3_000, (1_000, 3_000)), ("filtered_bc", {"top_percent": 50.0}, 3_000, (1_000, 3_000)),
        ("filtered_bc", {"top_percent": 70.0}, 3_000, (1_000, 3_000))]},
    "hidden": {"seed": 1, "runs": [
        ("filtered_bc", {"top_percent": p}, 3_000, (1_000, 3_000)) for p in (60.0, 80.0, 90.0)] + [
        ("bc", {}, 3_000, (500, 1_500, 3_000)), ("awr", {"temperature": 1.0}, 3_000, (1_000, 3_000)),
        ("iql", {}, 15_000, (15_000,)), ("cql", {}, 15_000, (15_000,)), ("awr", {}, 15_000, (15_000,))]},
}
RUNS["standin"] = {**RUNS["hidden"], "seed": 2}
SPREAD_OUT = ("hidden", "standin")  # the sets kept HIDDEN_GAP apart, their files the policy's weights alone
HIDDEN_GAP = 2.0  # discounted return; FQE's error on such policies is a few units (section 10's table)


def candidate_name(algo: str, settings: dict, step: int) -> str:
    tags = "".join(f"_{k}{v:g}" for k, v in sorted(settings.items()))
    return f"{algo}{tags}_step{step}"


def true_returns(policy: GaussianPolicy, normalizer: Normalizer, metadata: dict, episodes: int,
                 gamma: float = 0.99) -> dict:
    result = evaluate_policy(policy, make_eval_envs(metadata, episodes), normalizer, episodes, EVAL_SEED)
    discounted = result.discounted_returns(gamma)
    return {"discounted_return": float(discounted.mean()), "discounted_return_std": float(discounted.std()),
            "return": result.mean_return, "success_rate": result.success_rate,
            "normalized_score": normalized_score(result.mean_return, metadata["ref_min_score"],
                                                 metadata["ref_max_score"])}


def make_candidates(which: str, dataset: str, out: Path, episodes: int, workers: int | None) -> list[dict]:
    plan = RUNS[which]
    metadata = load_metadata(dataset)
    with tempfile.TemporaryDirectory(prefix="offrl-candidates-") as scratch:
        runs = [{"algo": algo, "dataset": dataset, "steps": steps, "seed": plan["seed"], "eval_every": kept[0],
                 "eval_episodes": 5, "overrides": settings, "split": "training", "checkpoints": True,
                 "out": str(Path(scratch) / f"run{i}")} for i, (algo, settings, steps, kept) in enumerate(plan["runs"])]
        train_many(runs, workers, desc=f"{which} candidates")
        if out.exists():
            shutil.rmtree(out)
        out.mkdir(parents=True)
        listed, normalizers = [], set()
        for run, (algo, settings, _, kept) in zip(runs, plan["runs"]):
            saved = json.loads((Path(run["out"]) / "config.json").read_text())
            normalizer = Normalizer.from_json(saved["normalizer"])
            normalizers.add(json.dumps(saved["normalizer"]))
            for step in kept:
                networks = torch.load(Path(run["out"]) / "checkpoints" / f"step{step}.pt", weights_only=True)
                policy = GaussianPolicy(len(normalizer.mean), networks["policy"]["log_std"].shape[0],
                                        saved["config"]["hidden"], saved["config"]["layers"])
                policy.load_state_dict(networks["policy"])
                name = candidate_name(algo, settings, step)
                if which in SPREAD_OUT:  # the grader's children get the policy only
                    networks = {"policy": networks["policy"]}
                torch.save(networks, out / f"{name}.pt")
                listed.append({"name": name, "algo": algo, "settings": settings, "step": step,
                               "seed": plan["seed"], "hidden": saved["config"]["hidden"],
                               "layers": saved["config"]["layers"], "gamma": saved["config"].get("gamma", 0.99),
                               **true_returns(policy, normalizer, metadata, episodes)})
                print(f"{name:40s} discounted {listed[-1]['discounted_return']:7.1f}  "
                      f"normalized {listed[-1]['normalized_score']:6.1f}", flush=True)
    assert len(normalizers) == 1, "every run normalizes by the same training split"
    if which in SPREAD_OUT:
        listed = spread_out(listed, HIDDEN_GAP)
        for path in out.glob("*.pt"):
            if path.stem not in {c["name"] for c in listed}:
                path.unlink()
    (out / "candidates.json").write_text(json.dumps(
        {"dataset": dataset, "split": "training", "episodes": episodes, "eval_seed": EVAL_SEED,
         "act_dim": int(policy.log_std.shape[0]),
         "normalizer": normalizer.to_json(), "candidates": listed}, indent=1) + "\n")
    return listed


def spread_out(candidates: list[dict], gap: float) -> list[dict]:
    """From the best down, the candidates whose true discounted return lies at least `gap` below the last kept."""
    kept = []
    for candidate in sorted(candidates, key=lambda c: -c["discounted_return"]):
        if not kept or kept[-1]["discounted_return"] - candidate["discounted_return"] >= gap:
            kept.append(candidate)
    return kept


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    which = parser.add_mutually_exclusive_group()
    which.add_argument("--hidden", action="store_true", help="the grader's set (autograder/candidates/)")
    which.add_argument("--standin", action="store_true", help="10d's public stand-in (candidates-10d/)")
    parser.add_argument("--dataset", default=ROUTES_DATASET)
    parser.add_argument("--episodes", type=int, default=100, help="rollouts per candidate for its true return")
    parser.add_argument("--workers", type=int, default=None)
    args = parser.parse_args(argv)
    which = "hidden" if args.hidden else "standin" if args.standin else "public"
    name = Path(dataset_path(args.dataset)).name
    out = {"hidden": ROOT / "autograder" / "candidates" / name, "standin": dataset_path(args.dataset) / STANDIN_FOLDER,
           "public": dataset_path(args.dataset) / "candidates"}[which]
    t0 = time.time()
    listed = make_candidates(which, args.dataset, out, args.episodes, args.workers)
    print(f"wrote {len(listed)} candidates to {out} in {time.time() - t0:.0f} s")
    returns = np.array([c["discounted_return"] for c in listed])
    print(f"true discounted returns from {returns.min():.1f} to {returns.max():.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

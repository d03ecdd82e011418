"""A trained policy's return estimated from the data alone, by fitted Q evaluation (HOMEWORK.md section 10).

    python -m offrl.offline_eval --run results/runs/pointmaze-medium-stitch-v0/iql/seed0 --impl assignment

Fits Q^pi of the run's final policy (policy.pt) on the run's dataset with `fqe.py` from `--impl`, then
prints FQE's estimate of the policy's discounted return from the task's start states next to the discounted
return that the run's last evaluation measured in rollouts. `--split training` fits on the training
episodes only (`offrl.data.split_validation`).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from offrl import impl as impl_loader
from offrl.data import SPLITS, Normalizer, Transitions, load_metadata, load_split
from offrl.train import EVAL_SEED, load_run_policy, make_eval_env, seed_everything, torch_threads

DEFAULT_FQE_STEPS = 10_000
# Part 10d's FQE, a faster target and step size than FQEConfig's defaults for a short fit of each policy: the grader's
# settings, those of the public stand-in (`python -m offrl.selection --standin`) and of notebook 5's quick mode
RANKING_FQE_STEPS, RANKING_FQE_CONFIG = 1000, {"hidden": 128, "tau": 0.1, "lr": 1e-3}


def initial_observations(metadata: dict, episodes: int = 20, seed: int = EVAL_SEED) -> np.ndarray:
    """[episodes, S] the task's start states as the kit's evaluations meet them: episode i reset with seed + i."""
    env = make_eval_env(metadata)
    return np.stack([env.reset(seed=seed + i)[0] for i in range(episodes)]).astype(np.float32)


def fit_fqe(module, policy, data: Transitions, normalizer: Normalizer, steps: int, seed: int = 0,
            overrides: dict | None = None, progress: bool = True):
    """The student's FQE (`module` is their fqe.py) fitted for `steps` updates on the normalized data."""
    seed_everything(seed)
    config = module.FQEConfig(**{"hidden": 128, **(overrides or {})})
    agent = module.FQE(data.observations.shape[1], data.actions.shape[1], policy, config)
    sampler = agent.sampler(normalizer.apply(data), seed)
    for _ in tqdm(range(steps), desc="FQE", disable=not progress, dynamic_ncols=True, file=sys.stdout):
        agent.update(sampler.sample())
    return agent


def last_evaluation(run_dir: Path) -> dict:
    with open(run_dir / "progress.csv") as f:
        return list(csv.DictReader(f))[-1]


def estimate_run(run_dir: str | Path, impl: str = "solutions", steps: int = DEFAULT_FQE_STEPS, seed: int = 0,
                 split: str = "all", progress: bool = True, threads: int = 1) -> dict:
    """FQE's estimate of a run's final policy from the run's dataset, and what the run's rollouts measured."""
    run_dir = Path(run_dir)
    saved = json.loads((run_dir / "config.json").read_text())
    if saved["algo"] == "rcbc":
        raise ValueError("a return-conditioned policy also takes a target return: FQE here evaluates policies of s")
    with torch_threads(threads):
        policy, normalizer = load_run_policy(run_dir)
        data = load_split(saved["dataset"], split)
        module = impl_loader.load(impl).module("fqe")
        gamma = saved["config"].get("gamma", 0.99)
        t0 = time.time()
        agent = fit_fqe(module, policy, data, normalizer, steps, seed, {"gamma": gamma}, progress)
        initial = torch.as_tensor(normalizer(initial_observations(load_metadata(saved["dataset"]))))
        estimate = module.fqe_estimate(agent.q, policy, initial)
    measured = last_evaluation(run_dir)
    return {"run": str(run_dir), "algo": saved["algo"], "fqe_estimate": float(estimate),
            "measured_discounted_return": float(measured["discounted_return"]),
            "measured_normalized_score": float(measured["normalized_score"]), "fqe_steps": steps,
            "split": split, "seconds": round(time.time() - t0, 1)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", type=Path, required=True, help="a run folder of offrl.train (config.json, policy.pt)")
    parser.add_argument("--impl", default="solutions", help="whose fqe.py: solutions, assignment or a folder")
    parser.add_argument("--steps", type=int, default=DEFAULT_FQE_STEPS)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--split", choices=SPLITS, default="all")
    args = parser.parse_args(argv)
    for name in ("config.json", "policy.pt", "progress.csv"):
        if not (args.run / name).is_file():
            print(f"error: {args.run} is not a finished run of offrl.train (no {name})", file=sys.stderr)
            return 2
    try:
        result = estimate_run(args.run, args.impl, args.steps, args.seed, args.split)
    except (impl_loader.ImplementationError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"{result['algo']}: FQE estimate of the discounted return from S {result['fqe_estimate']:.1f}; "
          f"the run's rollouts measured {result['measured_discounted_return']:.1f} "
          f"(normalized score {result['measured_normalized_score']:.1f}); {result['seconds']} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The CQL paper's early-stopping heuristic, measured: "look at peak average Q-value before decline".

    python tools/cql_q_peak.py            # notebooks/cql_q_peak.json (notebook 5 reads it)

Trains CQL on the full routes' training split (the validation tenth held out) at each of ALPHAS over SEEDS,
saving the critics every EVAL_EVERY steps. For every checkpoint: the average of min(Q1, Q2)(s, a) over the
held-out (s, a), the heuristic's signal, computed from the data alone; and the discounted return the policy
got in EVAL_EPISODES rollouts, the truth it stands in for. Per run it records the checkpoint where the
average Q peaks (after step 0, `mark`) and the checkpoint with the best true return.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "assignment"))

from offrl.data import ROUTES_DATASET, Normalizer, kit_root, load_transitions, split_validation  # noqa: E402
from offrl.demo import git_commit, read_curve  # noqa: E402
from offrl.networks import TwinQ  # noqa: E402
from offrl.train import train_many  # noqa: E402

ALPHAS = (1.0, 5.0, 20.0)
SEEDS = (0, 1, 2)
STEPS, EVAL_EVERY, EVAL_EPISODES = 15_000, 1_500, 20


def q_peak_path() -> Path:
    return kit_root() / "notebooks" / "cql_q_peak.json"


@torch.no_grad()
def mean_q_on_data(run_dir: Path, step: int, held) -> float:
    """The checkpoint's min(Q1, Q2)(s, a) averaged over the held-out transitions (normalized)."""
    saved = json.loads((run_dir / "config.json").read_text())
    q = TwinQ(held.observations.shape[1], held.actions.shape[1], saved["config"]["hidden"], saved["config"]["layers"])
    q.load_state_dict(torch.load(run_dir / "checkpoints" / f"step{step}.pt", weights_only=True)["q"])
    return float(torch.min(*q(torch.as_tensor(held.observations), torch.as_tensor(held.actions))).mean())


def mark(run: dict) -> dict:
    """The run's Q peak, among the checkpoints after step 0 (untrained critics output about 0, above any return
    of -1 rewards: no estimate), and its best checkpoint by true return."""
    trained = [i for i, step in enumerate(run["step"]) if step > 0]
    peak = max(trained, key=lambda i: run["q_data"][i])
    best = int(np.argmax(run["discounted_return"]))
    return {**run, "peak_step": run["step"][peak], "best_step": run["step"][best],
            "return_at_peak": run["discounted_return"][peak], "best_return": run["discounted_return"][best]}


def study(dataset: str, alphas, seeds, steps: int, workers: int | None, eval_every: int = EVAL_EVERY,
          eval_episodes: int = EVAL_EPISODES) -> dict:
    commit = git_commit()
    with tempfile.TemporaryDirectory(prefix="offrl-q-peak-") as scratch:
        runs = [{"algo": "cql", "dataset": dataset, "steps": steps, "seed": seed, "eval_every": eval_every,
                 "eval_episodes": eval_episodes, "overrides": {"alpha": alpha}, "split": "training",
                 "checkpoints": True, "out": str(Path(scratch) / f"alpha{alpha:g}_seed{seed}")}
                for alpha in alphas for seed in seeds]
        train_many(runs, workers, desc="CQL Q-peak study")
        _, validation = split_validation(load_transitions(dataset))
        results = []
        for run in runs:
            out = Path(run["out"])
            held = Normalizer.from_json(json.loads((out / "config.json").read_text())["normalizer"]).apply(validation)
            curve = read_curve(out)
            q_data = [mean_q_on_data(out, int(step), held) for step in curve["step"]]
            results.append(mark({"alpha": run["overrides"]["alpha"], "seed": run["seed"], "step": curve["step"],
                                 "q_data": [round(v, 4) for v in q_data],
                                 "discounted_return": curve["discounted_return"],
                                 "normalized_score": curve["normalized_score"]}))
            r = results[-1]
            print(f"alpha {r['alpha']:g} seed {r['seed']}: Q peaks at {r['peak_step']} (true return "
                  f"{r['return_at_peak']:.1f}); best checkpoint {r['best_step']} ({r['best_return']:.1f})", flush=True)
    return {"commit": commit, "dataset": dataset, "split": "training", "steps": steps, "eval_every": eval_every,
            "eval_episodes": eval_episodes, "runs": results}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", default=ROUTES_DATASET)
    parser.add_argument("--alphas", nargs="+", type=float, default=list(ALPHAS))
    parser.add_argument("--seeds", nargs="+", type=int, default=list(SEEDS))
    parser.add_argument("--steps", type=int, default=STEPS)
    parser.add_argument("--workers", type=int, default=None)
    parser.add_argument("--out", type=Path, default=None, help=f"default: {q_peak_path().relative_to(ROOT)}")
    args = parser.parse_args(argv)
    t0 = time.time()
    result = study(args.dataset, args.alphas, args.seeds, args.steps, args.workers)
    out = args.out or q_peak_path()
    out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {out} in {time.time() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())

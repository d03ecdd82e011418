"""Throughput benchmark: gradient steps per second of each algorithm, and the cost of one evaluation.

    python -m offrl.bench [--steps 1000] [--threads 1] [--hidden 128 256]    (`make bench`)

Writes results/bench.json and prints a table. Timing targets live here, not in the tests.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from offrl import impl as impl_loader
from offrl.data import DEFAULT_DATASET, Normalizer, load_metadata, load_transitions
from offrl.evaluation import evaluate_policy
from offrl.train import ALGOS, make_config, make_eval_env


def steps_per_second(agent, sampler, steps: int, warmup: int = 50) -> float:
    for _ in range(warmup):
        agent.update(sampler.sample())
    start = time.perf_counter()
    for _ in range(steps):
        agent.update(sampler.sample())
    return steps / (time.perf_counter() - start)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", default=DEFAULT_DATASET)
    parser.add_argument("--impl", default="solutions")
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--hidden", type=int, nargs="+", default=[128, 256])
    parser.add_argument("--out", type=Path, default=Path("results/bench.json"))
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    implementation = impl_loader.load(args.impl)
    metadata, data = load_metadata(args.dataset), load_transitions(args.dataset)
    normalizer = Normalizer.fit(data.observations)
    normalized = normalizer.apply(data)
    rows = []
    for hidden in args.hidden:
        for algo in ALGOS:
            module = getattr(implementation, ALGOS[algo][0])
            config = make_config(algo, module, args.dataset, {"hidden": hidden})
            torch.manual_seed(0)
            agent = getattr(module, ALGOS[algo][1])(data.observations.shape[1], data.actions.shape[1], config)
            rate = steps_per_second(agent, agent.sampler(normalized, 0), args.steps)
            rows.append({"algo": algo, "hidden": hidden, "threads": args.threads, "steps_per_second": round(rate, 1),
                         "seconds_per_1k_steps": round(1000 / rate, 2)})
            print(f"{algo:<12} 2x{hidden:<4} {args.threads} thread(s): {rate:7.0f} steps/s "
                  f"({1000 / rate:.2f} s per 1k steps)")
    env = make_eval_env(metadata)
    start = time.perf_counter()
    evaluate_policy(agent.policy, env, normalizer, 20, 0)
    evaluation_seconds = time.perf_counter() - start
    print(f"one evaluation (20 episodes): {evaluation_seconds:.2f} s")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"updates": rows, "evaluation_20_episodes_seconds": round(evaluation_seconds, 2),
                                    "torch": torch.__version__}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

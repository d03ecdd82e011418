"""Train one algorithm on one offline dataset with one implementation of the student files.

    python -m offrl.train --algo iql --dataset offrl/pointmaze-medium-stitch-v0 --impl solutions --steps 15000 --seed 0

`--impl` is `solutions` (the reference), `assignment` (your files) or a folder holding `filtered_bc.py`,
`awr.py` and `iql.py`. Every field of the algorithm's config dataclass is a flag (`--expectile 0.9`);
`python -m offrl.train --algo iql --help` lists them. A run writes to `--out` (default
results/runs/<dataset>/<algo>/seed<seed>): progress.csv (one row per evaluation), config.json,
final.json, policy.pt, networks.pt (every network, the target critics too: what `offrl.finetune --from`
starts from) and rollouts.npz (the final policy's evaluation paths); with `--checkpoints`, the networks at
every evaluation in checkpoints/step<k>.pt. `--split training` holds out the dataset's validation tenth
(`offrl.data.split_validation`).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
import random
import sys
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from tqdm import tqdm

from offrl import impl as impl_loader
from offrl.data import (
    DEFAULT_DATASET,
    SPLITS,
    DatasetError,
    Normalizer,
    dataset_path,
    load_metadata,
    load_preset,
    load_split,
    reference_scores,
    run_name,
)
from offrl.evaluation import EVAL_ENVS, evaluate_policy, normalized_score

# algo name -> (student file, algorithm class, config class, fixed config values)
ALGOS = {
    "bc": ("filtered_bc", "FilteredBC", "FilteredBCConfig", {"top_percent": 100.0}),
    "filtered_bc": ("filtered_bc", "FilteredBC", "FilteredBCConfig", {}),
    "awr": ("awr", "AWR", "AWRConfig", {}),
    "iql": ("iql", "IQL", "IQLConfig", {}),
    "awac": ("awac", "AWAC", "AWACConfig", {}),
    "cql": ("cql", "CQL", "CQLConfig", {}),
    "actor_critic": ("cql", "CQL", "CQLConfig", {"alpha": 0.0}),  # unconstrained: the cautionary baseline
    "rcbc": ("rcbc", "RCBC", "RCBCConfig", {}),
    "mopo": ("mopo", "ModelBased", "MOPOConfig", {}),
    "combo": ("mopo", "ModelBased", "COMBOConfig", {}),
    "bcq": ("bcq", "BCQ", "BCQConfig", {}),
}
# One torch thread by default: idle, a second thread gains little at the kit's sizes, and when another job
# keeps the cores busy (a laptop with a browser open) two threads wait on each other and run many times
# slower than one (`make bench` measures both: docs/benchmarks.md).
DEFAULT_THREADS = 1
DEFAULT_STEPS = 15_000  # the reference curves' budget: a default run is comparable with them
PROGRESS_EVERY = 100  # steps between a run's reports to `train_many`'s progress bar
EVAL_SEED = 1_000_000  # every evaluation starts from the same initial states: checkpoints are comparable
NETWORKS_FILE = "networks.pt"  # a run's every network as it ends (fine-tuning starts from it)


def make_config(algo: str, module, dataset: str | Path = DEFAULT_DATASET, overrides: dict | None = None):
    """The algorithm's config: its dataclass defaults, then the dataset's preset, the overrides, the fixed values."""
    _, _, config_name, fixed = ALGOS[algo]
    config_cls = getattr(module, config_name)
    values = {**load_preset(dataset).get(algo, {}), **(overrides or {}), **fixed}
    unknown = set(values) - {f.name for f in dataclasses.fields(config_cls)}
    if unknown:
        raise ValueError(f"{config_name} has no field(s) {', '.join(sorted(unknown))}")
    return config_cls(**values)


def make_eval_env(metadata: dict):
    """The dataset's evaluation environment, as Minari's `recover_environment(eval_env=True)` makes it: its
    eval_env_spec, else its env_spec."""
    import gymnasium as gym

    import offrl.maze  # noqa: F401  (registers the task env)

    text = metadata.get("eval_env_spec") or metadata.get("env_spec")
    name = metadata.get("dataset_id", "the dataset")
    if not text:
        raise DatasetError(f"{name} records no environment (no env_spec in its metadata), so its policies cannot "
                           "be evaluated")
    try:
        return gym.make(gym.envs.registration.EnvSpec.from_json(text), disable_env_checker=True)
    except Exception as err:  # noqa: BLE001 - a missing simulator package, an unknown entry point
        raise DatasetError(f"{name}'s environment could not be made ({type(err).__name__}: {err}); its metadata "
                           f"lists what it needs: {metadata.get('requirements') or 'nothing'}") from None


def make_eval_envs(metadata: dict, episodes: int) -> list:
    """The envs an evaluation of `episodes` episodes runs side by side (at most EVAL_ENVS)."""
    return [make_eval_env(metadata) for _ in range(max(1, min(episodes, EVAL_ENVS)))]


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


@contextmanager
def torch_threads(threads: int | None):
    """torch's CPU thread count set for a block and restored after it (None: unchanged)."""
    previous = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def pick_device(device: str = "auto") -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def train(algo: str, dataset: str = DEFAULT_DATASET, impl: str = "solutions", steps: int = DEFAULT_STEPS, seed: int = 0,
          eval_every: int = 2_500, eval_episodes: int = 20, out: str | Path | None = None,
          overrides: dict | None = None, device: str = "auto", progress: bool = True,
          on_progress: Callable[[int], None] | None = None, threads: int | None = DEFAULT_THREADS,
          split: str = "all", checkpoints: bool = False) -> dict:
    """Train and evaluate; returns the final evaluation (also written to `out`/final.json).

    `threads`: torch's CPU threads during the run (None: leave torch's setting), restored afterwards.
    `split`: "all" the dataset's episodes, or "training" without its validation tenth (`split_validation`).
    `checkpoints`: also save the networks at every evaluation, as checkpoints/step<k>.pt.
    """
    with torch_threads(threads):
        if algo not in ALGOS:
            raise ValueError(f"unknown algo {algo!r}: choose from {', '.join(ALGOS)}")
        t0 = time.time()
        dev = pick_device(device)
        implementation = impl_loader.load(impl)
        module = implementation.module(ALGOS[algo][0])
        metadata = load_metadata(dataset)
        config = make_config(algo, module, dataset, overrides)  # a wrong override fails before anything is written
        data = load_split(dataset, split)
        normalizer = Normalizer.fit(data.observations)
        out = Path(out or Path("results") / "runs" / run_name(dataset) / algo / f"seed{seed}")
        out.mkdir(parents=True, exist_ok=True)

        seed_everything(seed)
        agent = getattr(module, ALGOS[algo][1])(data.observations.shape[1], data.actions.shape[1], config, dev)
        sampler = agent.sampler(normalizer.apply(data), seed)
        envs = make_eval_envs(metadata, eval_episodes)
        reference = reference_scores(metadata)
        (out / "config.json").write_text(json.dumps(
            {"algo": algo, "dataset": str(dataset), "impl": impl_loader.portable_name(impl), "steps": steps,
             "ref_min_score": reference and reference[0], "ref_max_score": reference and reference[1],
             "seed": seed, "eval_every": eval_every, "eval_episodes": eval_episodes, "split": split, "device": str(dev),
             "torch_threads": torch.get_num_threads(), "config": dataclasses.asdict(config),
             "normalizer": normalizer.to_json()}, indent=2) + "\n")

        rows, train_seconds = [], 0.0
        gamma = getattr(config, "gamma", 0.99)

        def evaluate(step: int, metrics: dict):
            result = evaluate_policy(agent.policy, envs, normalizer, eval_episodes, EVAL_SEED, dev,
                                     getattr(agent, "policy_input", None))
            score = None if reference is None else normalized_score(result.mean_return, *reference)
            rows.append({"step": step, "normalized_score": score,
                         "return": result.mean_return, "success_rate": result.success_rate,
                         "discounted_return": round(float(result.discounted_returns(gamma).mean()), 6),
                         **initial_q(agent, normalizer, result, dev),
                         "train_seconds": round(train_seconds, 2), "wall_seconds": round(time.time() - t0, 2),
                         **{k: round(v, 6) for k, v in metrics.items()}})
            write_progress(out / "progress.csv", rows)
            if checkpoints:
                (out / "checkpoints").mkdir(exist_ok=True)
                torch.save(networks(agent), out / "checkpoints" / f"step{step}.pt")
            return result

        result = evaluate(0, {})
        reported = 0
        bar = tqdm(total=steps, desc=f"{algo} seed {seed}", disable=not progress, dynamic_ncols=True, file=sys.stdout)
        for step in range(1, steps + 1):
            tick = time.perf_counter()
            metrics = agent.update(sampler.sample())
            train_seconds += time.perf_counter() - tick
            if step % eval_every == 0 or step == steps:
                result = evaluate(step, metrics)
                bar.set_postfix(postfix(rows[-1]))
            bar.update(1)
            if on_progress and (step % PROGRESS_EVERY == 0 or step == steps):
                on_progress(step - reported)
                reported = step
        bar.close()
        torch.save(agent.policy.state_dict(), out / "policy.pt")
        torch.save(final_networks(agent), out / NETWORKS_FILE)
        np.savez_compressed(out / "rollouts.npz", *result.paths, successes=result.successes)
        final = {"algo": algo, "seed": seed, "steps": steps, "normalized_score": rows[-1]["normalized_score"],
                 "return": rows[-1]["return"], "success_rate": rows[-1]["success_rate"],
                 "steps_per_second": steps / max(train_seconds, 1e-9), "wall_seconds": round(time.time() - t0, 2),
                 "out": str(out)}
        (out / "final.json").write_text(json.dumps(final, indent=2) + "\n")
        return final


def postfix(row: dict) -> dict[str, str]:
    """An evaluation row for the progress bar: the normalized score, or the return where the dataset has no
    reference scores, and the success rate."""
    score = row["normalized_score"]
    shown = {"score": f"{score:.1f}"} if score is not None else {"return": f"{row['return']:.1f}"}
    return {**shown, "success": f"{row['success_rate']:.2f}"}


def load_run_policy(run_dir: str | Path) -> tuple:
    """The final policy a run saved (policy.pt), rebuilt with the run's network size, and the run's Normalizer.
    A policy that is not the kit's GaussianPolicy (BCQ's) is rebuilt by the run's agent class (its student file)."""
    from offrl.networks import GaussianPolicy

    run_dir = Path(run_dir)
    saved = json.loads((run_dir / "config.json").read_text())
    state = torch.load(run_dir / "policy.pt", weights_only=True)
    if not is_gaussian_policy(state):
        agent = _untrained_agent(saved, _act_dim(saved, state))
        agent.policy.load_state_dict(state)
        return agent.policy, Normalizer.from_json(saved["normalizer"])
    inputs = state["mean_net.0.weight"].shape[1]  # the observation, and a return-conditioned policy's target
    policy = GaussianPolicy(inputs, state["log_std"].shape[0], saved["config"]["hidden"], saved["config"]["layers"])
    policy.load_state_dict(state)
    return policy, Normalizer.from_json(saved["normalizer"])


def is_gaussian_policy(policy_state: dict) -> bool:
    """Whether a saved policy is the kit's GaussianPolicy (a mean network and a log-std)."""
    return "log_std" in policy_state and "mean_net.0.weight" in policy_state


def _act_dim(saved: dict, policy_state: dict) -> int:
    """The action's size: a Gaussian policy's log-std, else the run's dataset's action space."""
    if is_gaussian_policy(policy_state):
        return policy_state["log_std"].shape[0]
    return json.loads(load_metadata(saved["dataset"])["action_space"])["shape"][0]


def _untrained_agent(saved: dict, act_dim: int, impl: str | Path | None = None, **test_time):
    """A fresh agent built as the run whose config.json is `saved` built its own (same config; the run's
    student files, or `impl`'s)."""
    algo = saved["algo"]
    module = impl_loader.load(impl or saved["impl"]).module(ALGOS[algo][0])
    config = make_config(algo, module, saved["dataset"], {**saved["config"], **test_time})
    return getattr(module, ALGOS[algo][1])(len(saved["normalizer"]["mean"]), act_dim, config, "cpu")


def evaluate_run(run_dir: str | Path, episodes: int = 20, **test_time):
    """A finished run's final policy (policy.pt) evaluated again as in training, with fields of its config
    changed that act only at test time (return-conditioned BC's `target_return`); returns the Evaluation."""
    run_dir = Path(run_dir)
    saved = json.loads((run_dir / "config.json").read_text())
    state = torch.load(run_dir / "policy.pt", weights_only=True)
    agent = _untrained_agent(saved, _act_dim(saved, state), **test_time)
    agent.policy.load_state_dict(state)
    return evaluate_policy(agent.policy, make_eval_envs(load_metadata(saved["dataset"]), episodes),
                           Normalizer.from_json(saved["normalizer"]), episodes, EVAL_SEED, "cpu",
                           getattr(agent, "policy_input", None))


def load_run_agent(run_dir: str | Path, impl: str | Path | None = None, **overrides) -> tuple:
    """A run's agent with every network it trained as at its last step (networks.pt, or the last checkpoint of
    a run that has no networks.pt); target networks saved with it, else copies of those they follow; its config the
    run's with `overrides`; and the run's Normalizer. The agent's class comes from the run's student files or,
    with `impl`, from those (a shipped run continued with a student's own `iql.py`)."""
    run_dir = Path(run_dir)
    saved = json.loads((run_dir / "config.json").read_text())
    path = run_dir / NETWORKS_FILE
    if not path.is_file():
        path = run_dir / "checkpoints" / f"step{saved['steps']}.pt"
    if not path.is_file():
        raise FileNotFoundError(f"{run_dir} holds no {NETWORKS_FILE} (a run of `offrl.train` writes it when it ends)")
    state = torch.load(path, weights_only=True)
    agent = _untrained_agent(saved, _act_dim(saved, state["policy"]), impl, **overrides)
    for name, network in state.items():
        getattr(agent, name).load_state_dict(network)
    for target, source in TARGET_NETWORKS.items():
        if hasattr(agent, target) and target not in state:
            getattr(agent, target).load_state_dict(getattr(agent, source).state_dict())
    return agent, Normalizer.from_json(saved["normalizer"])


def networks(agent) -> dict:
    """The state of every network an agent trains (policy, and value / critics where it has them)."""
    return {name: getattr(agent, name).state_dict() for name in ("policy", "value", "q") if hasattr(agent, name)}


# target network -> the network it follows, for the agents that have it (BCQ's perturbation has a target too)
TARGET_NETWORKS = {"q_target": "q", "perturbation_target": "perturbation"}


def final_networks(agent) -> dict:
    """Every network of the agent as the run ends, its target networks too: what fine-tuning starts from."""
    return {**networks(agent), **{name: getattr(agent, name).state_dict() for name in TARGET_NETWORKS
                                  if hasattr(agent, name)}}


@torch.no_grad()
def initial_q(agent, normalizer: Normalizer, result, device) -> dict:
    """For an agent with critics: min(Q1, Q2)(s_0, pi(s_0)) averaged over the evaluation's initial states, the
    return its critics predict for its own policy (against `discounted_return`, what it actually got)."""
    if not hasattr(agent, "q"):
        return {}
    obs = torch.as_tensor(normalizer(result.initial_observations), device=device)
    return {"q_initial": round(float(torch.min(*agent.q(obs, agent.policy.act(obs))).mean()), 6)}


def default_workers() -> int:
    """One worker process per core this process may use."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def _workers_for(runs: int) -> int:
    """The fewest workers, one per core at least, whose last round of runs leaves no core idle. Workers that
    share a core (one torch thread each) slow each other a little, less than a core left idle for a whole
    round costs: so on 2 cores 3 runs go to 3 workers (not two rounds, the second of one run alone), 4 to 2
    (two even rounds), 5 to 3, 7 to 4. `python -m offrl.bench` measures the throughput behind it."""
    cores = default_workers()
    for workers in range(cores, 2 * cores + 1):
        if runs % workers == 0 or runs % workers >= cores:
            return workers
    return cores


_progress_queue = None  # a worker's line to the parent's progress bar


def _init_worker(queue) -> None:
    global _progress_queue
    _progress_queue = queue
    _end_with_parent()


def _end_with_parent() -> None:
    """On Linux, have the kernel end this worker when the process that started it ends (killed, say), so that
    no orphaned training keeps the cores busy."""
    if sys.platform.startswith("linux"):
        import ctypes
        import signal

        try:
            ctypes.CDLL(None).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass


def _train_in_worker(function: Callable, run: dict) -> dict:
    return function(**run, progress=False, threads=1, on_progress=_progress_queue.put)


def _last_run(final: dict) -> str:
    score = final["normalized_score"]
    return f"last: {final['algo']} seed {final['seed']} " + (
        f"score {score:.0f}" if score is not None else f"return {final['return']:.0f}")


def train_many(runs: list[dict], workers: int | None = None, desc: str = "training", function: Callable = train,
               total: int | None = None, unit: str = "step") -> list[dict]:
    """Several `train` runs (each a dict of its keyword arguments) spread over worker processes, one torch
    thread each, under one progress bar over all their steps; returns their finals in the order of `runs`.
    `function` may be another module-level function with `train`'s progress, threads and on_progress
    arguments (`offrl.finetune.finetune`), `total` then the sum of what its runs report.

    A run's results do not depend on where it ran: `workers=1` trains them one after another in this
    process, with the same numbers, and OFFRL_ENGINE=slurm runs each as a Slurm job (`offrl.cluster`). The
    first run that fails raises here, with its own traceback."""
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from multiprocessing.managers import SyncManager

    from offrl import cluster

    engine = cluster.engine()
    workers = max(1, min(workers or _workers_for(len(runs)), len(runs)))
    shares = [total / len(runs)] * len(runs) if total else [run.get("steps", DEFAULT_STEPS) for run in runs]
    where = f"as {engine} jobs" if engine != "local" else f"on {workers} worker{'s' * (workers != 1)}"
    with tqdm(total=sum(shares), desc=f"{desc}: {len(runs)} run{'s' * (len(runs) != 1)} {where}", unit=unit,
              dynamic_ncols=True, file=sys.stdout, mininterval=1.0) as bar:
        if engine != "local":
            def done(index: int, final: dict) -> None:
                bar.update(shares[index])
                bar.set_postfix_str(_last_run(final))
            return cluster.run_jobs(runs, function, engine, done)
        if workers == 1:
            return [function(**run, progress=False, threads=1, on_progress=bar.update) for run in runs]
        ctx = mp.get_context("spawn")
        manager = SyncManager(ctx=ctx)
        manager.start(_end_with_parent)  # the progress queue's server process, which must not outlive us either
        with manager:
            queue = manager.Queue()
            with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker, initargs=(queue,)) as pool:
                futures = [pool.submit(_train_in_worker, function, run) for run in runs]
                pending = set(futures)
                while pending:
                    done, pending = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
                    while not queue.empty():
                        bar.update(queue.get())
                    for future in done:
                        if future.exception() is not None:
                            pool.shutdown(wait=False, cancel_futures=True)
                        bar.set_postfix_str(_last_run(future.result()))
                while not queue.empty():
                    bar.update(queue.get())
                return [future.result() for future in futures]


def write_progress(path: Path, rows: list[dict]) -> None:
    """Rewritten after every evaluation, so a long run can be watched (and plotted) while it trains."""
    fieldnames = list(dict.fromkeys(k for row in rows for k in row))
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fieldnames)
        writer.writeheader()
        writer.writerows(rows)


def parse_value(text: str, default):
    kind = type(default)
    if kind is bool:
        return text.lower() in ("1", "true", "yes")
    return kind(text)


def parse_with_config_flags(parser: argparse.ArgumentParser, known: argparse.Namespace,
                            argv: list[str] | None) -> tuple[argparse.Namespace, dict]:
    """Parse `argv` with a flag for every field of the config of `known.algo` (its defaults for `known.dataset`
    in the help); returns the arguments and the config fields given, as typed values. A file that does not
    load is reported after `--help` had its chance."""
    config_fields, defaults = [], None
    try:
        module = impl_loader.load(known.impl).module(ALGOS[known.algo][0])
        defaults = make_config(known.algo, module, known.dataset)
        group = parser.add_argument_group(f"{ALGOS[known.algo][2]} (defaults for this dataset)")
        for field in dataclasses.fields(defaults):
            if field.name in ALGOS[known.algo][3]:
                continue
            config_fields.append(field.name)
            group.add_argument(f"--{field.name.replace('_', '-')}", type=str, default=None,
                               help=f"default {getattr(defaults, field.name)}")
    except Exception as err:
        load_error = err
    else:
        load_error = None
    args = parser.parse_args(argv)
    if load_error is not None:
        parser.exit(2, f"error: {load_error}\n")
    return args, {name: parse_value(getattr(args, name), getattr(defaults, name))
                  for name in config_fields if getattr(args, name) is not None}


def main(argv: list[str] | None = None) -> int:
    base = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
                                   add_help=False)
    base.add_argument("--algo", choices=list(ALGOS), default="iql")
    base.add_argument("--dataset", default=DEFAULT_DATASET,
                      help="a dataset id under datasets/ or in Minari's local folder (mujoco/hopper/medium-v0), or "
                           "a Minari dataset folder")
    base.add_argument("--impl", default="solutions", help="solutions | assignment | PATH to a folder")
    known, _ = base.parse_known_args(argv)

    parser = argparse.ArgumentParser(parents=[base], description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=DEFAULT_STEPS, help="gradient steps")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--eval-every", type=int, default=2_500)
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--device", default="auto", help="auto | cpu | cuda")
    parser.add_argument("--threads", type=int, default=DEFAULT_THREADS,
                        help="torch CPU threads (default 1: more are barely faster idle and much slower on a busy "
                             "machine; see `make bench`)")
    parser.add_argument("--split", choices=SPLITS, default="all",
                        help="train on all episodes or on the training split (the validation tenth held out)")
    parser.add_argument("--checkpoints", action="store_true", help="save the networks at every evaluation")
    parser.add_argument("--no-progress", action="store_true")
    args, overrides = parse_with_config_flags(parser, known, argv)
    try:
        dataset_path(args.dataset)
        final = train(args.algo, args.dataset, args.impl, args.steps, args.seed, args.eval_every,
                      args.eval_episodes, args.out, overrides, args.device, progress=not args.no_progress,
                      threads=args.threads, split=args.split, checkpoints=args.checkpoints)
    except (NotImplementedError, impl_loader.ImplementationError, DatasetError, ValueError) as err:
        parser.exit(2, f"error: {err}\n")
    print(json.dumps(final, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

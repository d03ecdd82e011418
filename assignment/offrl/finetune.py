"""Offline pre-training, then online fine-tuning: the lecture's last recommendation ("if you want offline
pre-training + online fine-tuning: implicit Q-learning seems most performant"), run on the maze.

    python -m offrl.finetune --algo iql --from results/runs/pointmaze-medium-stitch-v0/iql/seed0
    python -m offrl.finetune --algo iql --pretrain-steps 15000      # the offline run first, in this command
    python -m offrl.finetune --algo iql --scratch                   # the baseline: the same agent, no data

The agent starts from a finished offline run (`--from`, its networks.pt), from an offline run made here, or
(`--scratch`) from fresh networks. Then, for `--env-steps` environment steps in `--envs` environments side by
side, with the pieces of the student file `finetune.py` (part 11) of `--impl`:

    a_t  = exploration_action(policy, s_t)             a sample of pi(.|s_t)
    D_on <- D_on + buffer_transition(...)              (s_t, a_t, r_t, s_t+1, terminal, timeout), normalized
    then `--updates-per-step` updates per environment step, each on a mixed_batch of which online_count rows
    (a fraction `--online-fraction`, once D_on holds that many) come from D_on and the rest from the offline
    data D (uniform within each)

A timeout stays a timeout in D_on as in D: only a terminal stops the bootstrap. From scratch, D is empty and
the updates wait for `--warmup` transitions (and a whole batch). Every `--eval-every` environment steps the
deterministic policy is evaluated as `offrl.train` does. The run folder is `offrl.train`'s (config.json,
progress.csv with an `env_step` column beside `step`, the number of updates, final.json, policy.pt,
networks.pt, rollouts.npz) and online_transitions.npz, the buffer's transitions (observations normalized).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from offrl import impl as impl_loader
from offrl.data import (
    DEFAULT_DATASET,
    Batch,
    DatasetError,
    Normalizer,
    Transitions,
    load_metadata,
    load_split,
    reference_scores,
    run_name,
)
from offrl.evaluation import evaluate_policy, normalized_score
from offrl.train import (
    ALGOS,
    DEFAULT_THREADS,
    EVAL_SEED,
    NETWORKS_FILE,
    PROGRESS_EVERY,
    final_networks,
    initial_q,
    load_run_agent,
    make_config,
    make_eval_env,
    make_eval_envs,
    parse_with_config_flags,
    pick_device,
    postfix,
    seed_everything,
    torch_threads,
    train,
    write_progress,
)

FINETUNE_ALGOS = ("iql", "cql", "awac", "actor_critic")  # the methods with critics learned by TD
DEFAULT_ENV_STEPS = 20_000
DEFAULT_ONLINE_FRACTION = 0.5
ONLINE_FILE = "online_transitions.npz"  # the run's environment steps as stored in the buffer (normalized)
TRANSITION_FIELDS = tuple(f.name for f in fields(Transitions))


def transition_rows(obs, act, reward, next_obs, terminal, timeout) -> np.ndarray:
    """Transitions as float32 rows [s, a, r, s', terminal, timeout]: one row, or one per leading index."""
    def column(x):
        return np.asarray(x, np.float32)[..., None]

    return np.concatenate([np.asarray(obs, np.float32), np.asarray(act, np.float32), column(reward),
                           np.asarray(next_obs, np.float32), column(terminal), column(timeout)], axis=-1)


@dataclass
class OnlineSettings:
    env_steps: int = DEFAULT_ENV_STEPS
    online_fraction: float = DEFAULT_ONLINE_FRACTION  # of each batch, from the online buffer once it has enough
    updates_per_step: int = 1
    envs: int = 1                                     # environments stepped side by side
    warmup: int = 1_000                               # transitions collected before the first update from scratch
    eval_every: int = 2_000                           # environment steps
    eval_episodes: int = 20


class ReplayBuffer:
    """The online transitions as rows of one preallocated tensor, in the order the environment gave them."""

    def __init__(self, capacity: int, obs_dim: int, act_dim: int):
        self.widths = [obs_dim, act_dim, 1, obs_dim, 1, 1]
        self.rows = torch.zeros(capacity, sum(self.widths))
        self.size = 0

    def add(self, obs: np.ndarray, act: np.ndarray, reward: float, next_obs: np.ndarray, terminal: bool,
            timeout: bool) -> None:
        if self.size == len(self.rows):
            raise ValueError(f"the online buffer is full ({len(self.rows)} transitions)")
        self.rows[self.size] = torch.as_tensor(transition_rows(obs, act, reward, next_obs, terminal, timeout))
        self.size += 1

    def arrays(self) -> dict[str, np.ndarray]:
        """The stored transitions as Transitions' fields (observations normalized); the last episode may still
        be running."""
        obs, act, rew, next_obs, term, timeout = (p.numpy() for p in self.rows[:self.size].split(self.widths, 1))
        return dict(zip(TRANSITION_FIELDS, (obs, act, rew[:, 0], next_obs, term[:, 0] > 0, timeout[:, 0] > 0)))


class MixedSampler:
    """Batches of `batch_size` transitions mixing the online buffer and the offline data: how many from each
    (`online_count`) and which (`mixed_batch`) as the student file `finetune.py` says (part 11)."""

    def __init__(self, pieces, offline: Transitions | None, online: ReplayBuffer, batch_size: int, fraction: float,
                 seed: int):
        self.pieces, self.online, self.batch_size, self.fraction = pieces, online, batch_size, fraction
        self.offline = None if offline is None or len(offline) == 0 else torch.as_tensor(
            transition_rows(*(getattr(offline, name) for name in TRANSITION_FIELDS)))
        self.generator = torch.Generator().manual_seed(seed)

    def online_count(self) -> int:
        return int(self.pieces.online_count(self.online.size, self.batch_size, self.fraction,
                                            self.offline is not None))

    def ready(self) -> bool:
        return self.offline is not None or self.online_count() > 0

    def sample(self) -> Batch:
        rows = self.pieces.mixed_batch(self.offline, self.online.rows[:self.online.size], self.batch_size,
                                       self.online_count(), self.generator)
        if not isinstance(rows, torch.Tensor) or tuple(rows.shape) != (self.batch_size, self.online.rows.shape[1]):
            raise ValueError(f"mixed_batch returned {describe_shape(rows)}, not a tensor "
                             f"[{self.batch_size}, {self.online.rows.shape[1]}] (part 11b)")
        obs, act, rew, next_obs, term, _ = rows.split(self.online.widths, 1)
        return Batch(obs, act, rew[:, 0], next_obs, term[:, 0])


def describe_shape(x) -> str:
    return f"a tensor of shape {list(x.shape)}" if isinstance(x, torch.Tensor) else f"a {type(x).__name__}"


@dataclass
class OnlineRun:
    """What the online phase has done so far: its buffer, the returns of its finished episodes, its updates."""

    buffer: ReplayBuffer
    episodes: list[float] = field(default_factory=list)
    updates: int = 0
    train_seconds: float = 0.0
    metrics: dict = field(default_factory=dict)  # the last update's


def online_phase(agent, pieces, normalizer: Normalizer, offline: Transitions | None, envs: list,
                 settings: OnlineSettings, seed: int, device, scratch: bool, run: OnlineRun,
                 after_step: Callable[[int], None] | None = None) -> OnlineRun:
    """`settings.env_steps` environment steps, the envs taking turns, each followed by the updates: the loop
    of the module docstring with part 11's `pieces`. `envs` are gymnasium-like (reset(seed=), step(action));
    `after_step(env_step)` runs after each step and its updates (evaluation, progress)."""
    act_dim = agent.policy.log_std.shape[0]
    sampler = MixedSampler(pieces, offline, run.buffer, agent.config.batch_size, settings.online_fraction, seed)
    obs = [env.reset(seed=seed * 10_000 + i)[0] for i, env in enumerate(envs)]  # raw: the buffer normalizes
    returns = [0.0] * len(envs)
    for env_step in range(1, settings.env_steps + 1):
        i = (env_step - 1) % len(envs)
        state = torch.as_tensor(normalizer(obs[i]), device=device)
        action = np.asarray(torch.as_tensor(pieces.exploration_action(agent.policy, state)).detach().cpu(),
                            np.float32)
        if action.shape != (act_dim,):
            raise ValueError(f"exploration_action returned shape {list(action.shape)}, not [{act_dim}] (part 11c)")
        next_obs, reward, terminated, truncated, _ = envs[i].step(action)
        transition = pieces.buffer_transition(normalizer, obs[i], action, reward, next_obs, terminated, truncated)
        if not isinstance(transition, tuple) or len(transition) != 6:
            raise ValueError("buffer_transition returned no 6-tuple (s, a, r, s', terminal, timeout) (part 11d)")
        run.buffer.add(*transition)
        returns[i] += reward
        obs[i] = next_obs
        if terminated or truncated:
            run.episodes.append(returns[i])
            returns[i] = 0.0
            obs[i] = envs[i].reset(seed=seed * 10_000 + len(envs) + len(run.episodes))[0]
        if sampler.ready() and (not scratch or run.buffer.size >= settings.warmup):
            tick = time.perf_counter()
            for _ in range(settings.updates_per_step):
                run.metrics = agent.update(sampler.sample())
            run.updates += settings.updates_per_step
            run.train_seconds += time.perf_counter() - tick
        if after_step is not None:
            after_step(env_step)
    return run


def start_agent(algo: str, dataset: str, impl: str | None, seed: int, source: str | Path | None, overrides: dict,
                device) -> tuple:
    """(agent, normalizer, where it started, its dataset, its student files): a finished run's networks (its config with
    `overrides`; its student files unless `impl` names others) on the run's dataset, or fresh ones from
    scratch on `dataset`; the normalizer is the run's, from scratch the dataset's statistics (the inputs the
    offline agents get). Agents loaded from a run live on the CPU."""
    if source is not None:
        if not (Path(source) / "config.json").is_file():
            raise FileNotFoundError(f"{source} is not a run folder of offrl.train (no config.json)")
        saved = json.loads((Path(source) / "config.json").read_text())
        if saved["algo"] != algo:
            raise ValueError(f"{source} is a run of {saved['algo']}, not of {algo}")
        agent, normalizer = load_run_agent(source, impl, **overrides)
        return agent, normalizer, str(source), saved["dataset"], impl or saved["impl"]
    module = impl_loader.load(impl or "solutions").module(ALGOS[algo][0])
    data = load_split(dataset, "all")
    seed_everything(seed)
    agent = getattr(module, ALGOS[algo][1])(data.observations.shape[1], data.actions.shape[1],
                                            make_config(algo, module, dataset, overrides), device)
    return agent, Normalizer.fit(data.observations), "scratch", dataset, impl or "solutions"


def finetune(algo: str = "iql", dataset: str = DEFAULT_DATASET, impl: str | None = None, seed: int = 0,
             source: str | Path | None = None, scratch: bool = False, pretrain_steps: int = 0,
             settings: OnlineSettings | None = None, out: str | Path | None = None, overrides: dict | None = None,
             device: str = "auto", progress: bool = True, threads: int | None = DEFAULT_THREADS,
             on_progress: Callable[[int], None] | None = None) -> dict:
    """Fine-tune online (or train from scratch) and evaluate against environment steps; returns the final
    evaluation (also written to `out`/final.json). `on_progress` hears of every PROGRESS_EVERY pre-training
    updates and environment steps (`offrl.train.train_many`'s progress bar)."""
    settings = settings or OnlineSettings()
    if algo not in FINETUNE_ALGOS:
        raise ValueError(f"fine-tuning takes a method with TD critics: {', '.join(FINETUNE_ALGOS)}, not {algo!r}")
    if sum((source is not None, scratch, pretrain_steps > 0)) != 1:
        raise ValueError("start from one of: --from RUN, --pretrain-steps N, --scratch")
    if not 0.0 <= settings.online_fraction <= 1.0:
        raise ValueError(f"--online-fraction must lie in [0, 1], got {settings.online_fraction}")
    kind = "scratch" if scratch else "finetune"
    out = Path(out or Path("results") / "runs" / run_name(dataset) / f"{algo}-{kind}" / f"seed{seed}")
    with torch_threads(threads):
        dev = pick_device(device)
        if pretrain_steps:
            train(algo, dataset, impl or "solutions", pretrain_steps, seed, out=out / "pretrain", overrides=overrides,
                  device=device, progress=progress, threads=threads, on_progress=on_progress)
            source = out / "pretrain"
        agent, normalizer, started, dataset, impl = start_agent(algo, dataset, impl, seed, source, overrides or {},
                                                                dev)
        t0 = time.time()  # the online phase's wall time (a pre-training run has its own final.json)
        metadata = load_metadata(dataset)
        offline = None if scratch else normalizer.apply(load_split(dataset, "all"))
        obs_dim, act_dim = len(normalizer.mean), agent.policy.log_std.shape[0]
        pieces = impl_loader.load(impl).module("finetune")
        out.mkdir(parents=True, exist_ok=True)
        (out / "config.json").write_text(json.dumps(
            {"algo": algo, "dataset": str(dataset), "impl": impl, "seed": seed, "start": started,
             "online": vars(settings), "steps": settings.env_steps * settings.updates_per_step,
             "eval_every": settings.eval_every, "eval_episodes": settings.eval_episodes, "device": str(dev),
             "torch_threads": torch.get_num_threads(), "config": vars(agent.config),
             "normalizer": normalizer.to_json()}, indent=2) + "\n")

        seed_everything(seed)
        envs = [make_eval_env(metadata) for _ in range(settings.envs)]
        eval_envs = make_eval_envs(metadata, settings.eval_episodes)
        gamma = getattr(agent.config, "gamma", 0.99)
        rows: list[dict] = []
        run = OnlineRun(ReplayBuffer(settings.env_steps, obs_dim, act_dim))

        reference = reference_scores(metadata)

        def evaluate(env_step: int):
            result = evaluate_policy(agent.policy, eval_envs, normalizer, settings.eval_episodes, EVAL_SEED, dev)
            recent = run.episodes[-20:]
            rows.append({"env_step": env_step, "step": run.updates,
                         "normalized_score": None if reference is None else normalized_score(result.mean_return,
                                                                                              *reference),
                         "return": result.mean_return, "success_rate": result.success_rate,
                         "discounted_return": round(float(result.discounted_returns(gamma).mean()), 6),
                         **initial_q(agent, normalizer, result, dev),
                         "online_return": round(float(np.mean(recent)), 3) if recent else None,
                         "online_episodes": len(run.episodes), "train_seconds": round(run.train_seconds, 2),
                         "wall_seconds": round(time.time() - t0, 2),
                         **{k: round(v, 6) for k, v in run.metrics.items()}})
            write_progress(out / "progress.csv", rows)
            return result

        result = evaluate(0)
        bar = tqdm(total=settings.env_steps, desc=f"{algo} {kind} seed {seed}", unit="env step",
                   disable=not progress, dynamic_ncols=True, file=sys.stdout)

        reported = 0

        def after_step(env_step: int) -> None:
            nonlocal result, reported
            if env_step % settings.eval_every == 0 or env_step == settings.env_steps:
                result = evaluate(env_step)
                bar.set_postfix(postfix(rows[-1]))
            bar.update(1)
            if on_progress and (env_step % PROGRESS_EVERY == 0 or env_step == settings.env_steps):
                on_progress(env_step - reported)
                reported = env_step

        online_phase(agent, pieces, normalizer, offline, envs, settings, seed, dev, scratch, run, after_step)
        bar.close()
        torch.save(agent.policy.state_dict(), out / "policy.pt")
        torch.save(final_networks(agent), out / NETWORKS_FILE)
        np.savez_compressed(out / "rollouts.npz", *result.paths, successes=result.successes)
        np.savez_compressed(out / ONLINE_FILE, **run.buffer.arrays())
        final = {"algo": algo, "start": started, "seed": seed, "env_steps": settings.env_steps, "updates": run.updates,
                 "normalized_score": rows[-1]["normalized_score"], "return": rows[-1]["return"],
                 "success_rate": rows[-1]["success_rate"], "online_episodes": len(run.episodes),
                 "wall_seconds": round(time.time() - t0, 2), "out": str(out)}
        (out / "final.json").write_text(json.dumps(final, indent=2) + "\n")
        return final


def main(argv: list[str] | None = None) -> int:
    base = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
                                   add_help=False)
    base.add_argument("--algo", choices=FINETUNE_ALGOS, default="iql")
    base.add_argument("--dataset", default=DEFAULT_DATASET, help="a dataset id under datasets/ or a Minari folder")
    base.add_argument("--impl", default=None, help="solutions | assignment | PATH to a folder (default: the "
                      "--from run's student files, else solutions)")
    known, _ = base.parse_known_args(argv)
    parser = argparse.ArgumentParser(parents=[base], description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    start = parser.add_mutually_exclusive_group(required=True)
    start.add_argument("--from", dest="source", type=Path, help="a finished run of offrl.train (its networks.pt)")
    start.add_argument("--pretrain-steps", type=int, default=0, help="pre-train offline here first, this many steps")
    start.add_argument("--scratch", action="store_true", help="online from scratch: fresh networks, no offline data")
    defaults = OnlineSettings()
    for name, value in vars(defaults).items():
        parser.add_argument(f"--{name.replace('_', '-')}", type=type(value), default=value)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--device", default="auto", help="auto | cpu | cuda")
    parser.add_argument("--threads", type=int, default=DEFAULT_THREADS)
    parser.add_argument("--no-progress", action="store_true")
    flags_from = argparse.Namespace(**{**vars(known), "impl": known.impl or "solutions"})  # the same config fields
    args, overrides = parse_with_config_flags(parser, flags_from, argv)
    settings = OnlineSettings(**{name: getattr(args, name) for name in vars(defaults)})
    try:
        final = finetune(args.algo, args.dataset, args.impl, args.seed, args.source, args.scratch,
                         args.pretrain_steps, settings, args.out, overrides, args.device, not args.no_progress,
                         args.threads)
    except (NotImplementedError, impl_loader.ImplementationError, DatasetError, FileNotFoundError,
            ValueError) as err:
        parser.exit(2, f"error: {err}\n")
    print(json.dumps(final, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

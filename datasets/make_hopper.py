"""Generate the Hopper-v5 datasets `offrl/hopper-medium-v0` and `offrl/hopper-medium-replay-v0` in the Minari format,
with the kit's own online agent (D4RL's recipe, Fu et al., 2020, with the kit's agent in place of SAC).

1. `train`: AWAC (`solutions/awac.py`, temperature 1) learns Hopper-v5 from scratch in `offrl.finetune`'s online loop
   (`online_phase`, the reference `finetune.py`), seeded: a sample of pi at every step, one update per step
   on batches of the replay buffer. Every `--snapshot-every` steps the deterministic policy is evaluated and
   saved. The run folder keeps the snapshots, the replay buffer (raw observations) and progress.json.
2. `datasets`: the reference scores are the mean return of uniformly random actions (ref_min) and of the best
   snapshot (ref_max). "medium" is the snapshot whose return is closest to `--medium-fraction` of the best;
   `offrl/hopper-medium-v0` holds `--medium-steps` steps of that policy's samples (the policy beside it), and
   `offrl/hopper-medium-replay-v0` the replay buffer up to that snapshot (every step the agent took until
   then). Both are stored with gzip'd HDF5 datasets that Minari reads as its own.

The agent is AWAC rather than the unconstrained actor-critic (`--algo actor_critic`): AWAC's critic is only
ever asked about actions inside the action box (its samples are clipped, its policy clones the buffer's
actions), while the actor-critic's critics are evaluated on unclipped samples, which from scratch on Hopper
drives their values up without bound.

    python datasets/make_hopper.py train --out results/hopper-agent          # prints its wall time
    python datasets/make_hopper.py datasets --run results/hopper-agent --out datasets
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from importlib.metadata import version
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from make_pointmaze_stitch import compact_hdf5  # noqa: E402

from offrl import impl as impl_loader  # noqa: E402
from offrl.data import HOPPER_DATASETS, PRESET_FILE, Normalizer  # noqa: E402
from offrl.evaluation import evaluate_policy  # noqa: E402
from offrl.finetune import OnlineRun, OnlineSettings, ReplayBuffer, online_phase  # noqa: E402
from offrl.networks import GaussianPolicy  # noqa: E402
from offrl.train import seed_everything, torch_threads  # noqa: E402

ENV_ID = "Hopper-v5"
ALGO = "awac"
IDS = dict(zip(("medium", "medium-replay"), HOPPER_DATASETS))
EVAL_SEED = 20_000
BEHAVIOR_POLICY = "behavior_policy.pt"  # beside the medium dataset: the snapshot whose samples it holds
PRESET = {"description": "Hyperparameters the kit uses on this dataset: the defaults with 2x128 networks, so that "
          "the reference curves (`make hopper-curves`: five methods, three seeds, two datasets) fit a CPU. Written "
          "by datasets/make_hopper.py with the data.",
          "algos": {algo: {"hidden": 128} for algo in ("bc", "filtered_bc", "awr", "iql", "awac", "cql",
                                                       "actor_critic", "rcbc", "bcq", "mopo", "combo")}}


def identity_normalizer(obs_dim: int) -> Normalizer:
    """The online agent sees raw observations (the datasets' own normalizer is fitted when they are trained on)."""
    return Normalizer(np.zeros(obs_dim, np.float32), np.ones(obs_dim, np.float32))


def train(args: argparse.Namespace) -> None:
    """AWAC from scratch on Hopper-v5 for `args.env_steps` steps, the snapshots and the buffer in `args.out`."""
    started = time.time()
    out = args.out
    (out / "snapshots").mkdir(parents=True, exist_ok=True)
    solutions = impl_loader.load("solutions")
    module, pieces = solutions.module("awac"), solutions.module("finetune")
    env = gym.make(ENV_ID)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    with torch_threads(1):
        seed_everything(args.seed)
        agent = module.AWAC(obs_dim, act_dim, module.AWACConfig(temperature=args.temperature), "cpu")
        normalizer = identity_normalizer(obs_dim)
        settings = OnlineSettings(env_steps=args.env_steps, warmup=args.warmup)
        run = OnlineRun(ReplayBuffer(args.env_steps, obs_dim, act_dim))
        eval_envs = [gym.make(ENV_ID) for _ in range(args.eval_episodes)]
        progress = []

        def after_step(step: int) -> None:
            if step % args.snapshot_every:
                return
            result = evaluate_policy(agent.policy, eval_envs, normalizer, args.eval_episodes, EVAL_SEED, "cpu")
            torch.save(agent.policy.state_dict(), out / "snapshots" / f"step{step}.pt")
            recent = run.episodes[-10:]
            progress.append({"env_step": step, "return": round(result.mean_return, 2),
                             "online_return": round(float(np.mean(recent)), 2) if recent else None,
                             "episodes": len(run.episodes), "wall_seconds": round(time.time() - started, 1)})
            print(json.dumps(progress[-1]), flush=True)
            (out / "progress.json").write_text(json.dumps(progress, indent=1) + "\n")

        online_phase(agent, pieces, normalizer, None, [env], settings, args.seed, "cpu", True, run, after_step)
    np.savez_compressed(out / "buffer.npz", **run.buffer.arrays())
    (out / "config.json").write_text(json.dumps({"env": ENV_ID, "algo": ALGO, "config": vars(agent.config),
                                                 "online": vars(settings), **{k: str(v) for k, v in vars(args).items()
                                                                              if k != "func"}}, indent=2) + "\n")
    print(f"trained {ALGO} on {ENV_ID} for {args.env_steps} steps in {time.time() - started:.1f} s")


def random_returns(episodes: int, seed: int) -> list[float]:
    """Returns of uniformly random actions on Hopper-v5 (the reference minimum), seeded."""
    env = gym.make(ENV_ID)
    rng = np.random.default_rng(seed)
    totals = []
    for episode in range(episodes):
        env.reset(seed=seed + episode)
        total, done = 0.0, False
        while not done:
            action = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
            _, reward, terminated, truncated, _ = env.step(action)
            total, done = total + float(reward), terminated or truncated
        totals.append(total)
    return totals


def load_policy(weights: Path, hidden: int, layers: int) -> GaussianPolicy:
    """A snapshot of the agent's policy (its state_dict at `weights`)."""
    env = gym.make(ENV_ID)
    policy = GaussianPolicy(env.observation_space.shape[0], env.action_space.shape[0], hidden, layers)
    policy.load_state_dict(torch.load(weights))
    return policy


def policy_episodes(policy: GaussianPolicy, steps: int, seed: int) -> list[dict]:
    """Whole episodes of the policy's samples (clipped to the action box, as the agent acted online) until
    they hold at least `steps` steps."""
    env = gym.make(ENV_ID)
    seed_everything(seed)  # the policy's noise comes from torch's generator
    episodes, total = [], 0
    while total < steps:
        obs, _ = env.reset(seed=seed + len(episodes))
        episode = {"observations": [obs], "actions": [], "rewards": [], "terminations": [], "truncations": []}
        while True:
            action = policy.act(torch.as_tensor(obs, dtype=torch.float32)[None], deterministic=False)[0].numpy()
            obs, reward, terminated, truncated, _ = env.step(action)
            for key, value in zip(("observations", "actions", "rewards", "terminations", "truncations"),
                                  (obs, action, float(reward), bool(terminated), bool(truncated))):
                episode[key].append(value)
            if terminated or truncated:
                break
        episodes.append(episode)
        total += len(episode["actions"])
    return episodes


def buffer_episodes(run: Path, until: int) -> list[dict]:
    """The replay buffer's first `until` steps as episodes, up to the last one that ended by then."""
    buffer = np.load(run / "buffer.npz")
    ends = np.flatnonzero(buffer["terminals"][:until] | buffer["timeouts"][:until])
    episodes, start = [], 0
    for end in ends:
        span = slice(start, end + 1)
        episodes.append({"observations": np.concatenate([buffer["observations"][span],
                                                         buffer["next_observations"][end:end + 1]]),
                         "actions": buffer["actions"][span], "rewards": buffer["rewards"][span].astype(float),
                         "terminations": buffer["terminals"][span], "truncations": buffer["timeouts"][span]})
        start = end + 1
    return episodes


def deterministic_return(policy: GaussianPolicy, episodes: int) -> float:
    envs = [gym.make(ENV_ID) for _ in range(min(episodes, 10))]
    return evaluate_policy(policy, envs, identity_normalizer(envs[0].observation_space.shape[0]), episodes,
                           EVAL_SEED + 1, "cpu").mean_return


def write_dataset(episodes: list[dict], out: Path, dataset_id: str, refs: dict, description: str) -> dict:
    """`episodes` as the Minari dataset `dataset_id` under `out` (gzip'd HDF5); returns its summary."""
    import minari
    from minari.data_collector import EpisodeBuffer

    target = out / dataset_id
    if target.exists():
        shutil.rmtree(target)  # Minari refuses to write into an existing dataset folder
    env = gym.make(ENV_ID)
    buffers = [EpisodeBuffer(id=i, observations=np.asarray(ep["observations"], np.float64),
                             actions=np.asarray(ep["actions"], np.float32), rewards=list(ep["rewards"]),
                             terminations=list(map(bool, ep["terminations"])),
                             truncations=list(map(bool, ep["truncations"]))) for i, ep in enumerate(episodes)]
    previous = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(out.resolve())  # where Minari writes
    try:
        minari.create_dataset_from_buffers(
            dataset_id=dataset_id, buffer=buffers, env=env.spec, eval_env=env.spec,
            algorithm_name=f"{ALGO} (solutions/awac.py) online from scratch in offrl.finetune's loop",
            author="offrl kit", author_email="offrl@example.org",
            code_permalink="datasets/make_hopper.py", description=description, data_format="hdf5",
            requirements=[f"{name}=={version(name)}" for name in ("gymnasium", "mujoco")],
            observation_space=env.observation_space, action_space=env.action_space, **refs)
    finally:
        if previous is None:
            del os.environ["MINARI_DATASETS_PATH"]
        else:
            os.environ["MINARI_DATASETS_PATH"] = previous
    data_file = target / "data" / "main_data.hdf5"
    compact_hdf5(data_file, compression="gzip")
    (target / PRESET_FILE).write_text(json.dumps(PRESET, indent=2) + "\n")
    returns = np.array([sum(ep["rewards"]) for ep in episodes])
    summary = {"dataset_id": dataset_id, "episodes": len(episodes),
               "transitions": int(sum(len(ep["actions"]) for ep in episodes)),
               "best_return": float(returns.max()), "mean_return": float(returns.mean()),
               "megabytes": round(data_file.stat().st_size / 1e6, 2), **refs}
    return summary


def datasets(args: argparse.Namespace) -> None:
    """The two datasets from a finished `train` run, with their reference scores and summaries."""
    started = time.time()
    progress = json.loads((args.run / "progress.json").read_text())
    config = json.loads((args.run / "config.json").read_text())
    training = {"env_steps": int(config["env_steps"]), "wall_seconds": progress[-1]["wall_seconds"],
                "temperature": float(config["temperature"])}
    shape = {"hidden": config["config"]["hidden"], "layers": config["config"]["layers"]}

    def snapshot(row: dict) -> GaussianPolicy:
        return load_policy(args.run / "snapshots" / f"step{row['env_step']}.pt", **shape)

    best = max(progress, key=lambda row: row["return"])
    medium = min(progress, key=lambda row: abs(row["return"] - args.medium_fraction * best["return"]))
    random = random_returns(args.reference_episodes, seed=args.seed)
    refs = {"ref_min_score": float(np.mean(random)),
            "ref_max_score": deterministic_return(snapshot(best), args.reference_episodes)}
    agent = f"AWAC trained from scratch online (datasets/make_hopper.py, seed {args.seed})"
    made = {
        "medium": (policy_episodes(snapshot(medium), args.medium_steps, args.seed),
                   f"Hopper-v5: {args.medium_steps} steps of the samples of a policy at step {medium['env_step']} of "
                   f"{agent}, about {args.medium_fraction:g} of the best snapshot's return."),
        "medium-replay": (buffer_episodes(args.run, medium["env_step"]),
                          f"Hopper-v5: the replay buffer of {agent} up to step {medium['env_step']}, where its "
                          f"policy is the medium dataset's: every step it took while learning.")}
    summaries = {}
    for kind, (episodes, description) in made.items():
        summary = summaries[kind] = write_dataset(episodes, args.out, IDS[kind], refs, description)
        summary["generator"] = {"run": str(args.run), "medium_step": medium["env_step"],
                                "medium_snapshot_return": medium["return"], "best_step": best["env_step"],
                                "medium_fraction": args.medium_fraction, "seed": args.seed,
                                "reference_episodes": args.reference_episodes, "training": training,
                                "policy": shape}
        summary["random_return_std"] = float(np.std(random))
    shutil.copyfile(args.run / "snapshots" / f"step{medium['env_step']}.pt",  # medium's episodes come from it
                    args.out / IDS["medium"] / BEHAVIOR_POLICY)
    for kind, summary in summaries.items():  # with the time both took, collection and writing
        summary["generator"]["datasets_seconds"] = round(time.time() - started, 1)
        (args.out / IDS[kind] / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        print(json.dumps(summary, indent=2))
    print(f"wrote {', '.join(IDS.values())} in {time.time() - started:.1f} s")


def command_line() -> argparse.ArgumentParser:
    """The generator's flags; their defaults made the shipped datasets."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(required=True)
    t = sub.add_parser("train", help="the online agent, from scratch")
    t.add_argument("--out", type=Path, default=Path("results/hopper-agent"))
    t.add_argument("--env-steps", type=int, default=150_000)
    t.add_argument("--warmup", type=int, default=5_000)
    t.add_argument("--temperature", type=float, default=1.0, help="AWAC's alpha")
    t.add_argument("--snapshot-every", type=int, default=10_000)
    t.add_argument("--eval-episodes", type=int, default=5)
    t.add_argument("--seed", type=int, default=0)
    t.set_defaults(func=train)
    d = sub.add_parser("datasets", help="the medium and medium-replay datasets from a finished run")
    d.add_argument("--run", type=Path, default=Path("results/hopper-agent"))
    d.add_argument("--out", type=Path, default=Path(__file__).resolve().parent)
    d.add_argument("--medium-fraction", type=float, default=0.75)
    d.add_argument("--medium-steps", type=int, default=100_000)
    d.add_argument("--reference-episodes", type=int, default=20)
    d.add_argument("--seed", type=int, default=0)
    d.set_defaults(func=datasets)
    return parser


def main(argv=None) -> int:
    args = command_line().parse_args(argv)
    args.func(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())

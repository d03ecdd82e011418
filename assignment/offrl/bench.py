"""Throughput benchmark: gradient steps per second of each algorithm, and the cost of one evaluation.

    python -m offrl.bench [--steps 1000] [--threads 1 2] [--hidden 128 256] [--load 0 2]    (`make bench`)

Every algorithm at every network size and torch thread count, on an idle machine (`--load 0`) and while
`--load N` other processes keep N cores busy (a laptop with a browser or a second notebook running):
torch's threads wait on each other, so under load more threads can be much slower than one. Writes
results/bench.json and prints the README's table of steps/s (`markdown_table`). The kit's IQL update is also
timed against a plain one shaped as CORL's (`CorlShapedIQL`), the two in turns. Timing targets live here,
not in the tests.
"""

from __future__ import annotations

import argparse
import copy
import json
import multiprocessing as mp
import statistics
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from offrl import impl as impl_loader
from offrl.data import DEFAULT_DATASET, Normalizer, load_metadata, load_transitions
from offrl.evaluation import EVAL_ENVS, evaluate_policy
from offrl.networks import GaussianPolicy
from offrl.train import ALGOS, make_config, make_eval_envs


def steps_per_second(agent, sampler, steps: int, warmup: int = 20, max_seconds: float = 10.0) -> float:
    """Updates per second over `steps` updates, or fewer if they take longer than `max_seconds`."""
    for _ in range(warmup):
        agent.update(sampler.sample())
    start = time.perf_counter()
    done = 0
    while done < steps and (done == 0 or time.perf_counter() - start < max_seconds):
        agent.update(sampler.sample())
        done += 1
    return done / (time.perf_counter() - start)


def iql_step_floor(hidden: int, obs_dim: int, act_dim: int, batch: int = 256, layers: int = 2) -> dict:
    """The most IQL updates per second that one core's matrix products allow at this size.

    A step runs 4 networks without gradient (Q1', Q2', V(s) for the advantage, V(s') for the target) and 4
    with one (V, the policy, Q1, Q2), whose backward pass costs about twice the forward: 16 forward passes,
    8 of a Q network, 5 of V, 3 of the policy. Timed: a [batch, hidden] x [hidden, hidden] product, one thread.
    """
    def forward_flops(in_dim: int, out_dim: int) -> int:
        dims = [in_dim] + [hidden] * layers + [out_dim]
        return sum(2 * batch * a * b for a, b in zip(dims[:-1], dims[1:]))

    step_flops = (8 * forward_flops(obs_dim + act_dim, 1) + 5 * forward_flops(obs_dim, 1)
                  + 3 * forward_flops(obs_dim, act_dim))
    x, w = torch.randn(batch, hidden), torch.randn(hidden, hidden)
    for _ in range(20):
        x @ w
    start, n = time.perf_counter(), 0
    while n < 200 or time.perf_counter() - start < 0.5:
        x @ w
        n += 1
    gflops = 2 * batch * hidden * hidden * n / (time.perf_counter() - start) / 1e9
    return {"gflops": round(gflops, 1), "step_mflop": round(step_flops / 1e6, 1),
            "steps_per_second": round(gflops * 1e9 / step_flops, 1)}


class CorlShapedIQL:
    """IQL's update as public single-file implementations write it (the shape of CORL's
    `algorithms/offline/iql.py`), the yardstick for the code around the kit's: `nn.Sequential` MLPs, two
    critic networks and their targets, `torch.optim.Adam` as constructed by default, a cosine schedule on the
    policy's learning rate, batch indices drawn by numpy and gathered column by column, each loss read with
    `.item()`, and the targets' Polyak average parameter by parameter. The same work per step as the kit's
    IQL but one V(s) forward pass (the kit's policy step reads the updated V): V(s') and the target critics
    without gradient, then the V, Q and policy steps. CORL wraps each Sequential in two more modules; this
    yardstick does not, so if anything it is a little faster than CORL's update."""

    def __init__(self, data, hidden: int, batch_size: int = 256, seed: int = 0, expectile: float = 0.7,
                 temperature: float = 3.0, gamma: float = 0.99, tau: float = 0.005):
        torch.manual_seed(seed)
        self.rng = np.random.default_rng(seed)
        self.columns = [torch.as_tensor(x, dtype=torch.float32) for x in
                        (data.observations, data.actions, data.rewards, data.next_observations, data.terminals)]
        self.batch_size, self.expectile, self.beta = batch_size, expectile, temperature
        self.gamma, self.tau = gamma, tau
        s_dim, a_dim = data.observations.shape[1], data.actions.shape[1]

        def mlp(n_in: int, n_out: int, *last: nn.Module) -> nn.Sequential:
            return nn.Sequential(nn.Linear(n_in, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, n_out), *last)

        self.q1, self.q2, self.v = mlp(s_dim + a_dim, 1), mlp(s_dim + a_dim, 1), mlp(s_dim, 1)
        self.mean, self.log_std = mlp(s_dim, a_dim, nn.Tanh()), nn.Parameter(torch.zeros(a_dim))
        self.q1_target = copy.deepcopy(self.q1).requires_grad_(False)
        self.q2_target = copy.deepcopy(self.q2).requires_grad_(False)
        self.q_optimizer = torch.optim.Adam([*self.q1.parameters(), *self.q2.parameters()], lr=3e-4)
        self.v_optimizer = torch.optim.Adam(self.v.parameters(), lr=3e-4)
        self.pi_optimizer = torch.optim.Adam([*self.mean.parameters(), self.log_std], lr=3e-4)
        self.pi_schedule = torch.optim.lr_scheduler.CosineAnnealingLR(self.pi_optimizer, 1_000_000)

    def sample(self) -> list[torch.Tensor]:
        idx = self.rng.integers(0, len(self.columns[0]), size=self.batch_size)
        return [column[idx] for column in self.columns]

    def update(self, batch: list[torch.Tensor]) -> dict[str, float]:
        s, a, r, s_next, done = batch
        log = {}
        with torch.no_grad():
            next_v = self.v(s_next).squeeze(-1)
            sa = torch.cat([s, a], 1)
            target_q = torch.min(self.q1_target(sa), self.q2_target(sa)).squeeze(-1)
        adv = target_q - self.v(s).squeeze(-1)
        v_loss = torch.mean(torch.abs(self.expectile - (adv < 0).float()) * adv ** 2)
        log["value_loss"] = v_loss.item()
        self.v_optimizer.zero_grad()
        v_loss.backward()
        self.v_optimizer.step()

        y = r + (1.0 - done) * self.gamma * next_v
        sa = torch.cat([s, a], 1)  # as CORL's twin critics: one concatenation for the targets, one here
        q_loss = (F.mse_loss(self.q1(sa).squeeze(-1), y) + F.mse_loss(self.q2(sa).squeeze(-1), y)) / 2
        log["q_loss"] = q_loss.item()
        self.q_optimizer.zero_grad()
        q_loss.backward()
        self.q_optimizer.step()
        for target, online in ((self.q1_target, self.q1), (self.q2_target, self.q2)):
            for t, o in zip(target.parameters(), online.parameters()):
                t.data.copy_((1 - self.tau) * t.data + self.tau * o.data)

        weights = torch.exp(self.beta * adv.detach()).clamp(max=100.0)
        policy = torch.distributions.Normal(self.mean(s), torch.exp(self.log_std.clamp(-20.0, 2.0)))
        pi_loss = torch.mean(weights * -policy.log_prob(a).sum(-1))
        log["actor_loss"] = pi_loss.item()
        self.pi_optimizer.zero_grad()
        pi_loss.backward()
        self.pi_optimizer.step()
        self.pi_schedule.step()
        return log


def paired_rates(timed: dict, steps: int, rounds: int = 5) -> dict[str, float]:
    """Median steps/s of each {name: (agent, sampler)}, timed in turns over `rounds` (the machine's drift
    falls on all alike)."""
    rates = {name: [] for name in timed}
    for _ in range(rounds):
        for name, (agent, sampler) in timed.items():
            rates[name].append(steps_per_second(agent, sampler, steps))
    return {name: statistics.median(r) for name, r in rates.items()}


def _burn(stop) -> None:
    """A competing job: one core busy until `stop` is set."""
    x = 0
    while not stop.is_set():
        for _ in range(100_000):
            x += 1


@contextmanager
def competing_load(processes: int):
    """`processes` busy processes for the duration (none for 0)."""
    stop = mp.Event()
    workers = [mp.Process(target=_burn, args=(stop,), daemon=True) for _ in range(processes)]
    for w in workers:
        w.start()
    try:
        yield
    finally:
        stop.set()
        for w in workers:
            w.join(10)


def markdown_table(rows: list[dict]) -> str:
    """Steps/s as a Markdown table: a column per algorithm, a row per network size, thread count and load."""
    algos = list(dict.fromkeys(r["algo"] for r in rows))
    settings = list(dict.fromkeys((r["hidden"], r["threads"], r["load"]) for r in rows))
    rate = {(r["algo"], r["hidden"], r["threads"], r["load"]): r["steps_per_second"] for r in rows}
    lines = ["| steps/s | " + " | ".join(algos) + " |", "|---|" + "---|" * len(algos)]
    for hidden, threads, load in sorted(settings, key=lambda s: (s[0], s[2], s[1])):
        busy = f"{load} busy core{'s' if load > 1 else ''}" if load else "idle"
        name = f"2x{hidden}, {threads} thread{'s' if threads > 1 else ''}, {busy}"
        cells = [f"{rate[(a, hidden, threads, load)]:.0f}" if (a, hidden, threads, load) in rate else "" for a in algos]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", default=DEFAULT_DATASET)
    parser.add_argument("--impl", default="solutions")
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="torch CPU thread counts")
    parser.add_argument("--hidden", type=int, nargs="+", default=[128, 256])
    parser.add_argument("--load", type=int, nargs="+", default=[0, 2], help="competing busy processes")
    parser.add_argument("--algos", nargs="+", default=list(ALGOS), choices=list(ALGOS))
    parser.add_argument("--out", type=Path, default=Path("results/bench.json"))
    args = parser.parse_args(argv)
    implementation = impl_loader.load(args.impl)
    metadata, data = load_metadata(args.dataset), load_transitions(args.dataset)
    normalizer = Normalizer.fit(data.observations)
    normalized = normalizer.apply(data)
    rows = []
    for load in args.load:
        with competing_load(load):
            for hidden in args.hidden:
                for threads in args.threads:
                    torch.set_num_threads(threads)
                    for algo in args.algos:
                        module = getattr(implementation, ALGOS[algo][0])
                        config = make_config(algo, module, args.dataset, {"hidden": hidden})
                        torch.manual_seed(0)
                        agent = getattr(module, ALGOS[algo][1])(data.observations.shape[1], data.actions.shape[1],
                                                                config)
                        rate = steps_per_second(agent, agent.sampler(normalized, 0), args.steps)
                        rows.append({"algo": algo, "hidden": hidden, "threads": threads, "load": load,
                                     "steps_per_second": round(rate, 1), "seconds_per_1k_steps": round(1000 / rate, 2)})
                        print(f"{algo:<12} 2x{hidden:<4} {threads} thread(s), {load} busy core(s): {rate:7.0f} "
                              f"steps/s ({1000 / rate:.2f} s per 1k steps)", flush=True)
    torch.set_num_threads(1)
    floors = {}
    for hidden in args.hidden:
        floors[hidden] = iql_step_floor(hidden, data.observations.shape[1], data.actions.shape[1])
        measured = [r["steps_per_second"] for r in rows if r["algo"] == "iql" and r["hidden"] == hidden
                    and r["threads"] == 1 and r["load"] == 0]
        share = f", IQL reaches {100 * measured[0] / floors[hidden]['steps_per_second']:.0f}% of it" if measured else ""
        print(f"IQL 2x{hidden}: one core's matrix products ({floors[hidden]['gflops']:.0f} GFLOP/s, "
              f"{floors[hidden]['step_mflop']:.0f} MFLOP a step) allow at most "
              f"{floors[hidden]['steps_per_second']:.0f} steps/s{share}", flush=True)
    versus_corl = {}
    if "iql" in args.algos:
        module = getattr(implementation, ALGOS["iql"][0])
        for hidden in args.hidden:
            torch.manual_seed(0)
            agent = getattr(module, ALGOS["iql"][1])(data.observations.shape[1], data.actions.shape[1],
                                                     make_config("iql", module, args.dataset, {"hidden": hidden}))
            corl = CorlShapedIQL(normalized, hidden)
            rates = paired_rates({"kit": (agent, agent.sampler(normalized, 0)), "corl_shaped": (corl, corl)},
                                 max(1, args.steps // 5))
            versus_corl[hidden] = {**{k: round(v, 1) for k, v in rates.items()},
                                   "ratio": round(rates["kit"] / rates["corl_shaped"], 2)}
            print(f"IQL 2x{hidden}, 1 thread, idle: the kit {rates['kit']:.0f} steps/s, a CORL-shaped update "
                  f"{rates['corl_shaped']:.0f} ({versus_corl[hidden]['ratio']:.2f}x; 5 rounds in turns, medians)",
                  flush=True)
    evaluation = {}
    torch.manual_seed(0)  # an untrained policy: every episode runs its full 120 decisions
    policy = GaussianPolicy(data.observations.shape[1], data.actions.shape[1], args.hidden[0])
    for envs in (1, EVAL_ENVS):
        made = make_eval_envs(metadata, envs)  # once per run in training: not timed
        start = time.perf_counter()
        result = evaluate_policy(policy, made, normalizer, 20, 0)
        evaluation[envs] = round(time.perf_counter() - start, 2)
        print(f"one evaluation of an untrained 2x{args.hidden[0]} policy (20 episodes, "
              f"{sum(len(p) - 1 for p in result.paths)} decisions) on {envs} env(s): "
              f"{evaluation[envs]:.2f} s", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"updates": rows, "iql_matmul_floor": floors, "iql_versus_corl": versus_corl,
                                    "evaluation_20_episodes_seconds": evaluation,
                                    "torch": torch.__version__}, indent=2) + "\n")
    print("\n" + markdown_table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

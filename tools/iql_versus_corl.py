"""The kit's IQL update against a plain one shaped as CORL's, the two timed in turns (`make bench`'s second step).

    python tools/iql_versus_corl.py [--hidden 128 256] [--steps 200] [--rounds 5]

One torch thread, an idle machine, batch 256, the embedded maze (obs 4, act 2). The yardstick is a whole IQL
update, the homework's answer: it lives here, outside the student package. Writes results/iql_versus_corl.json
(one entry per network size, and the machine that measured it), a section of `make bench`'s docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import copy
import json
import statistics
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from offrl import impl as impl_loader
from offrl.bench import stamp, steps_per_second
from offrl.data import DEFAULT_DATASET, Normalizer, load_transitions
from offrl.train import ALGOS, make_config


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


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", default=DEFAULT_DATASET)
    parser.add_argument("--impl", default="solutions")
    parser.add_argument("--hidden", type=int, nargs="+", default=[128, 256])
    parser.add_argument("--steps", type=int, default=200, help="updates per timing, each round")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--out", type=Path, default=Path("results/iql_versus_corl.json"))
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    module = getattr(impl_loader.load(args.impl), ALGOS["iql"][0])
    data = load_transitions(args.dataset)
    normalized = Normalizer.fit(data.observations).apply(data)
    results = stamp("python tools/iql_versus_corl.py", argv)
    for hidden in args.hidden:
        torch.manual_seed(0)
        agent = getattr(module, ALGOS["iql"][1])(data.observations.shape[1], data.actions.shape[1],
                                                 make_config("iql", module, args.dataset, {"hidden": hidden}))
        corl = CorlShapedIQL(normalized, hidden)
        rates = paired_rates({"kit": (agent, agent.sampler(normalized, 0)), "corl_shaped": (corl, corl)},
                             args.steps, args.rounds)
        results[hidden] = {**{k: round(v, 1) for k, v in rates.items()},
                           "ratio": round(rates["kit"] / rates["corl_shaped"], 2)}
        print(f"IQL 2x{hidden}, 1 thread, idle: the kit {rates['kit']:.0f} steps/s, a CORL-shaped update "
              f"{rates['corl_shaped']:.0f}: {results[hidden]['ratio']:.2f}x ({args.rounds} rounds in turns, medians)",
              flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

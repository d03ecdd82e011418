"""Throughput benchmark: gradient steps per second of each algorithm, and the cost of one evaluation.

    python -m offrl.bench [--steps 1000] [--threads 1 2] [--hidden 128 256] [--load 0 2] [--workers 1 2 3 4]

Every algorithm at every network size and torch thread count, on an idle machine (`--load 0`) and while
`--load N` other processes keep N cores busy (a laptop with a browser or a second notebook running):
torch's threads wait on each other, so under load more threads can be much slower than one. `--workers`:
IQL in that many single-thread processes at once, their steps/s added up (what `offrl.train.train_many`'s
choice of workers rests on). Writes results/bench.json, stamped with the machine (`machine`), and prints the
table of steps/s (`markdown_table`); `make bench` puts it in docs/benchmarks.md. Timing targets live here,
not in the tests (the kit's IQL update against a CORL-shaped one: tools/iql_versus_corl.py).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import shlex
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import torch

from offrl import impl as impl_loader
from offrl.data import DEFAULT_DATASET, Normalizer, load_metadata, load_transitions
from offrl.evaluation import EVAL_ENVS, evaluate_policy
from offrl.networks import GaussianPolicy
from offrl.train import ALGOS, default_workers, make_config, make_eval_envs

METHODS = (*ALGOS, "fqe")  # fqe: part 10's fit of one untrained policy, as `offrl.selection` runs it
# MOPO's and COMBO's agents fit the dynamics ensemble before their first update, untimed: a short fit (the same
# networks, so the same cost per step) keeps the benchmark short
MODEL_STEPS = 100


def make_agent(implementation, method: str, dataset: str, hidden: int, obs_dim: int, act_dim: int):
    """The method's agent with the dataset's preset at this network size, from seed 0."""
    torch.manual_seed(0)
    if method == "fqe":
        module = implementation.fqe
        return module.FQE(obs_dim, act_dim, GaussianPolicy(obs_dim, act_dim, hidden), module.FQEConfig(hidden=hidden))
    module = getattr(implementation, ALGOS[method][0])
    overrides = {"hidden": hidden, **({"model_steps": MODEL_STEPS} if ALGOS[method][0] == "mopo" else {})}
    config = make_config(method, module, dataset, overrides)
    return getattr(module, ALGOS[method][1])(obs_dim, act_dim, config)


def cpu() -> str:
    """The CPU's model and widest vector unit: what decides the digits of a float sum."""
    info = {}
    try:
        with open("/proc/cpuinfo") as lines:
            for line in lines:
                key, _, value = line.partition(":")
                info.setdefault(key.strip(), value.strip())
    except OSError:
        pass
    flags = set(info.get("flags", info.get("Features", "")).split())
    vector = next((name for name in ("avx512f", "avx2", "avx", "asimd", "sve") if name in flags), "none")
    return f"{info.get('model name', platform.processor() or platform.machine())} ({vector})"


def machine() -> dict:
    """What a measurement depends on: when, the CPU, how many CPU threads this process may use, torch's
    version, and the load average over the minute before (other jobs on the machine)."""
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    return {"date": time.strftime("%Y-%m-%d %H:%M %Z"), "cpu": cpu(), "cpu_threads": default_workers(),
            "torch": torch.__version__, "load_average": None if load is None else round(load, 2)}


def stamp(program: str, argv: list[str] | None) -> dict:
    """A result file's "machine" and "command" (the command line as typed, `argv` or this process's)."""
    return {"machine": machine(), "command": shlex.join([*program.split(), *(sys.argv[1:] if argv is None else argv)])}


def steps_per_second(agent, sampler, steps: int, warmup: int = 20, max_seconds: float = 10.0) -> float:
    """Updates per second over `steps` updates, or fewer if they take longer than `max_seconds`, after `warmup`
    untimed ones (fewer if they take longer than `max_seconds`: a machine that busy needs no more)."""
    start = time.perf_counter()
    for _ in range(warmup):
        agent.update(sampler.sample())
        if time.perf_counter() - start > max_seconds:
            break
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


def _timed_worker(impl: str, dataset: str, hidden: int, seconds: float, start, rates) -> None:
    """One of `--workers`: IQL on one torch thread, warmed up, then timed for `seconds` from the common start."""
    torch.set_num_threads(1)
    data = load_transitions(dataset)
    agent = make_agent(impl_loader.load(impl), "iql", dataset, hidden, data.observations.shape[1],
                       data.actions.shape[1])
    sampler = agent.sampler(Normalizer.fit(data.observations).apply(data), 0)
    for _ in range(20):
        agent.update(sampler.sample())
    start.wait()
    rates.put(steps_per_second(agent, sampler, 10**9, warmup=0, max_seconds=seconds))


def workers_rate(workers: int, impl: str, dataset: str, hidden: int, seconds: float) -> float:
    """IQL's steps/s summed over `workers` single-thread processes training at the same time."""
    ctx = mp.get_context("spawn")
    start, rates = ctx.Barrier(workers), ctx.Queue()
    processes = [ctx.Process(target=_timed_worker, args=(impl, dataset, hidden, seconds, start, rates))
                 for _ in range(workers)]
    for p in processes:
        p.start()
    total = sum(rates.get(timeout=600) for _ in processes)
    for p in processes:
        p.join(60)
    return total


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
    parser.add_argument("--algos", nargs="+", default=list(METHODS), choices=list(METHODS))
    parser.add_argument("--workers", type=int, nargs="*", default=[1, 2, 3, 4],
                        help="IQL in this many single-thread processes at once (none: `--workers` alone)")
    parser.add_argument("--worker-seconds", type=float, default=10.0, help="how long each --workers setting runs")
    parser.add_argument("--out", type=Path, default=Path("results/bench.json"))
    args = parser.parse_args(argv)
    stamped = stamp("python -m offrl.bench", argv)  # before the benchmark's own load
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
                        agent = make_agent(implementation, algo, args.dataset, hidden, data.observations.shape[1],
                                           data.actions.shape[1])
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
    together = {}
    for workers in args.workers:
        together[workers] = round(workers_rate(workers, args.impl, args.dataset, args.hidden[0],
                                               args.worker_seconds), 1)
        print(f"IQL 2x{args.hidden[0]} in {workers} single-thread process(es) at once: {together[workers]:.0f} "
              "steps/s in all", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"updates": rows, "iql_matmul_floor": floors,
                                    "evaluation_20_episodes_seconds": evaluation,
                                    "iql_workers": {"hidden": args.hidden[0], "steps_per_second": together},
                                    "torch": torch.__version__, "cpu": cpu(), **stamped}, indent=2) + "\n")
    print("\n" + markdown_table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

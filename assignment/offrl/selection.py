"""Choosing among trained policies without rollouts (HOMEWORK.md section 10): offline selection criteria.

    python -m offrl.selection --dataset offrl/pointmaze-medium-routes-v0
    python -m offrl.selection --standin --impl assignment     # part 10d's public stand-in, with your fqe.py

A dataset's candidate set (`candidates/` beside its data, made by `tools/make_candidates.py`) holds policies
trained on the training split, each with its true discounted return measured in rollouts. Each criterion
below scores every candidate from the data alone; a criterion is judged by the Spearman rank correlation of
its scores with the true returns and by the regret of trusting it, the true return of the best candidate
minus that of the candidate the criterion ranks first:

    fqe             FQE's estimate of J(pi) from the task's start states (fitted on the training split)
    q_data          the candidate's own critics on held-out data:  mean min(Q1, Q2)(s, a), (s, a) in D_val
    q_policy        ... on its own actions:                        mean min(Q1, Q2)(s, pi(s)), s in D_val
    td_error        minus its critics' Bellman error for pi on held-out transitions:
                    -mean (Q(s, a) - r - gamma (1 - terminal) Q(s', pi(s')))^2    (larger is better)
    log_likelihood  mean log pi(a | s) of the held-out data's actions

Only methods with critics (IQL, CQL, AWAC, the actor-critic) have q_data, q_policy and td_error; the others
are left out of those criteria's correlations. The CQL paper's heuristic for early stopping reads q_data
along training: stop where it peaks before it declines.

`--standin` runs part 10d as the grader does, on a public set made by the grader's recipe with another seed
(candidates-10d/): your FQE with 10d's settings fitted to each policy, ranked against their true returns, and
judged by 10d's published pass marks (STANDIN_CHECK_FILE, written with the handout's tables).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from offrl import impl as impl_loader
from offrl.data import (
    ROUTES_DATASET,
    Normalizer,
    Transitions,
    dataset_path,
    kit_root,
    load_metadata,
    load_transitions,
    split_validation,
)
from offrl.evaluation import spearman
from offrl.networks import GaussianPolicy, TwinQ, ValueNet
from offrl.offline_eval import (
    DEFAULT_FQE_STEPS,
    RANKING_FQE_CONFIG,
    RANKING_FQE_STEPS,
    fit_fqe,
    initial_observations,
)
from offrl.train import default_workers, is_gaussian_policy, torch_threads

CRITERIA = ("fqe", "q_data", "q_policy", "td_error", "log_likelihood")
CANDIDATES_FILE = "candidates.json"
STANDIN_FOLDER = "candidates-10d"  # beside candidates/: the grader's recipe for 10d on another seed
STANDIN_CHECK_FILE = "check.json"  # in it: 10d's pass marks, from autograder/thresholds.json


def kit_relative(folder: Path) -> str:
    """A folder as the files the kit ships name it: relative to the kit's top, never one machine's path."""
    try:
        return str(Path(folder).resolve().relative_to(kit_root()))
    except ValueError:
        return Path(folder).name


def candidates_folder(dataset: str | os.PathLike) -> Path:
    """The dataset's public candidate set: candidates/ beside its data."""
    return dataset_path(dataset) / "candidates"


def standin_folder(dataset: str | os.PathLike = ROUTES_DATASET) -> Path:
    """Part 10d's public stand-in set, beside the dataset's candidates/."""
    return dataset_path(dataset) / STANDIN_FOLDER


@dataclass
class Candidate:
    info: dict                  # its entry of candidates.json: name, method, settings, true returns
    policy: GaussianPolicy
    q: TwinQ | None = None      # its own critics, where its method trains them
    value: ValueNet | None = None

    @property
    def name(self) -> str:
        return self.info["name"]


def read_listing(folder: str | os.PathLike) -> dict:
    """A candidate folder's candidates.json; FileNotFoundError or ValueError, with a message, otherwise."""
    path = Path(folder) / CANDIDATES_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{folder} holds no candidate set ({CANDIDATES_FILE}): make it with "
                                "tools/make_candidates.py")
    try:
        listing = json.loads(path.read_text())
        missing = {"dataset", "act_dim", "normalizer", "candidates"} - set(listing)
        missing |= {key for c in listing.get("candidates", []) for key in ("name", "hidden", "layers") if key not in c}
    except (ValueError, TypeError) as err:
        raise ValueError(f"{path} is not a candidate listing ({type(err).__name__}: {err})") from None
    if missing:
        raise ValueError(f"{path} is not a candidate listing (no {', '.join(sorted(missing))})")
    return listing


def load_candidates(folder: str | os.PathLike) -> tuple[dict, list[Candidate]]:
    """(the set's description, its candidates) from a folder of candidates.json and <name>.pt files."""
    folder = Path(folder)
    listing = read_listing(folder)
    obs_dim, act_dim = len(listing["normalizer"]["mean"]), listing["act_dim"]
    candidates = []
    for info in listing["candidates"]:
        saved = torch.load(folder / f"{info['name']}.pt", weights_only=True)
        if not is_gaussian_policy(saved.get("policy", {})):
            raise ValueError(f"{folder}: candidate {info['name']}'s policy is not the kit's Gaussian policy (BCQ's "
                             "has no log pi(a|s) for log_likelihood): the candidates are policies of the Gaussian "
                             "methods")
        size = (info["hidden"], info["layers"])
        candidate = Candidate(info, GaussianPolicy(obs_dim, act_dim, *size))
        candidate.policy.load_state_dict(saved["policy"])
        if "q" in saved:
            candidate.q = TwinQ(obs_dim, act_dim, *size)
            candidate.q.load_state_dict(saved["q"])
        if "value" in saved:
            candidate.value = ValueNet(obs_dim, *size)
            candidate.value.load_state_dict(saved["value"])
        for network in (candidate.policy, candidate.q, candidate.value):
            if network is not None:
                network.eval().requires_grad_(False)
        candidates.append(candidate)
    return listing, candidates


@torch.no_grad()
def data_criteria(candidate: Candidate, validation: Transitions, gamma: float) -> dict:
    """q_data, q_policy, td_error (critics only) and log_likelihood on normalized held-out transitions."""
    s, a = torch.as_tensor(validation.observations), torch.as_tensor(validation.actions)
    scores = {"log_likelihood": float(candidate.policy.log_prob(s, a).mean())}
    if candidate.q is not None:
        s_next = torch.as_tensor(validation.next_observations)
        r, done = torch.as_tensor(validation.rewards), torch.as_tensor(validation.terminals, dtype=torch.float32)
        q_data = torch.min(*candidate.q(s, a))
        target = r + gamma * (1.0 - done) * torch.min(*candidate.q(s_next, candidate.policy.act(s_next)))
        q_policy = torch.min(*candidate.q(s, candidate.policy.act(s)))
        scores.update(q_data=float(q_data.mean()), q_policy=float(q_policy.mean()),
                      td_error=-float((q_data - target).pow(2).mean()))
    return scores


def fqe_criterion(candidate: Candidate, module, training: Transitions, normalizer: Normalizer, initial: np.ndarray,
                  steps: int, seed: int, config: dict) -> float:
    """FQE's estimate of the candidate's discounted return from the start states (`module`: an fqe.py; `config`:
    FQEConfig's settings that differ from its defaults)."""
    agent = fit_fqe(module, candidate.policy, training, normalizer, steps, seed, config, progress=False)
    return float(module.fqe_estimate(agent.q, candidate.policy, torch.as_tensor(normalizer(initial))))


def regret(scores, true_returns) -> float:
    """The best candidate's true return minus that of the candidate with the highest score."""
    true_returns = np.asarray(true_returns, dtype=float)
    return float(true_returns.max() - true_returns[int(np.argmax(scores))])


def judge(rows: list[dict], criterion: str) -> dict | None:
    """Rank correlation and regret of one criterion over the candidates that have it (None: none has it)."""
    have = [row for row in rows if row.get(criterion) is not None]
    if not have:
        return None
    scores = [row[criterion] for row in have]
    truth = [row["discounted_return"] for row in have]
    return {"candidates": len(have), "spearman": spearman(scores, truth), "regret": regret(scores, truth),
            "picked": have[int(np.argmax(scores))]["name"]}


_WORK = {}


def _init(folder: str, fqe_impl: str | None) -> None:
    torch.set_num_threads(1)
    listing, candidates = load_candidates(folder)
    data = load_transitions(listing["dataset"])
    training, validation = split_validation(data)
    normalizer = Normalizer.from_json(listing["normalizer"])
    _WORK.update(listing=listing, candidates={c.name: c for c in candidates}, training=training,
                 validation=normalizer.apply(validation), normalizer=normalizer,
                 module=impl_loader.load(fqe_impl).module("fqe") if fqe_impl else None,
                 initial=initial_observations(load_metadata(listing["dataset"])))


def _score(job: tuple[str, int, dict, int]) -> dict:
    name, fqe_steps, fqe_config, seed = job
    w, candidate = _WORK, _WORK["candidates"][name]
    gamma = candidate.info.get("gamma", 0.99)
    t0 = time.time()
    row = {"name": name, "discounted_return": candidate.info["discounted_return"],
           **data_criteria(candidate, w["validation"], gamma)}
    if w["module"] is not None:
        row["fqe"] = fqe_criterion(candidate, w["module"], w["training"], w["normalizer"], w["initial"],
                                   fqe_steps, seed, {**fqe_config, "gamma": gamma})
    row["seconds"] = round(time.time() - t0, 1)
    return row


def score_candidates(folder: str | os.PathLike, fqe_impl: str | None = "solutions",
                     fqe_steps: int = DEFAULT_FQE_STEPS, seed: int = 0, workers: int | None = None,
                     fqe_config: dict | None = None) -> list[dict]:
    """Every criterion for every candidate of the set in `folder`, the FQE fits (with `fqe_impl`'s fqe.py;
    None: no FQE; `fqe_config`: FQEConfig settings other than the kit's) spread over worker processes, one torch
    thread each; a row per candidate, in the set's order."""
    names = [info["name"] for info in read_listing(folder)["candidates"]]
    jobs = [(name, fqe_steps, fqe_config or {}, seed) for name in names]
    workers = 1 if fqe_impl is None else max(1, min(workers or default_workers(), len(jobs)))
    if workers == 1:
        with torch_threads(1):
            _init(str(folder), fqe_impl and str(fqe_impl))
            return [_score(job) for job in jobs]
    import multiprocessing as mp
    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_init,
                             initargs=(str(folder), fqe_impl and str(fqe_impl))) as pool:
        return list(pool.map(_score, jobs))


def criteria_table(rows: list[dict]) -> dict:
    return {criterion: judge(rows, criterion) for criterion in CRITERIA}


def standin_marks(folder: Path) -> dict:
    """10d's pass marks for the stand-in in `folder`: {"spearman": at least, "error": at most}."""
    path = folder / STANDIN_CHECK_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing: the stand-in's pass marks come with the handout "
                                "(`make release` writes them)")
    return json.loads(path.read_text())


def judge_standin(rows: list[dict], marks: dict) -> dict:
    """10d's verdict on the stand-in's rows: the estimates' rank correlation with the true returns and their
    mean absolute error to them, each against its mark."""
    estimates, truth = np.array([r["fqe"] for r in rows]), np.array([r["discounted_return"] for r in rows])
    measured = {"spearman": spearman(estimates, truth), "error": float(np.mean(np.abs(estimates - truth)))}
    return {**measured, "passed": measured["spearman"] >= marks["spearman"] and measured["error"] <= marks["error"]}


def standin_report(verdict: dict, policies: int, marks: dict) -> str:
    return (f"part 10d stand-in, {policies} policies: Spearman {verdict['spearman']:.2f} (pass if at least "
            f"{marks['spearman']:.3g}), mean absolute error {verdict['error']:.1f} (pass if at most "
            f"{marks['error']:.3g}): {'PASS' if verdict['passed'] else 'FAIL'}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", default="offrl/pointmaze-medium-routes-v0")
    parser.add_argument("--candidates", type=Path, help="a candidate folder (default: the dataset's own set)")
    parser.add_argument("--standin", action="store_true",
                        help="part 10d's public stand-in: its set, 10d's FQE settings and pass marks")
    parser.add_argument("--impl", default="solutions", help="whose fqe.py: solutions, assignment or a folder")
    parser.add_argument("--fqe-steps", type=int, default=DEFAULT_FQE_STEPS)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=None)
    parser.add_argument("--out", type=Path, help="write the rows and the table as JSON here")
    args = parser.parse_args(argv)
    folder = args.candidates or (standin_folder(args.dataset) if args.standin else candidates_folder(args.dataset))
    steps, config = (RANKING_FQE_STEPS, RANKING_FQE_CONFIG) if args.standin else (args.fqe_steps, None)
    try:
        t0 = time.time()
        marks = standin_marks(folder) if args.standin else None
        rows = score_candidates(folder, args.impl, steps, args.seed, args.workers, config)
    except (FileNotFoundError, ValueError, NotImplementedError, impl_loader.ImplementationError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"{'candidate':36s} {'true':>7s} " + " ".join(f"{c:>14s}" for c in CRITERIA))
    for row in rows:
        cells = " ".join(f"{row[c]:14.2f}" if row.get(c) is not None else f"{'-':>14s}" for c in CRITERIA)
        print(f"{row['name']:36s} {row['discounted_return']:7.1f} {cells}")
    table = criteria_table(rows)
    for criterion, verdict in table.items():
        if verdict is None:
            continue
        print(f"{criterion:15s} Spearman {verdict['spearman']:5.2f}  regret {verdict['regret']:5.1f}  "
              f"over {verdict['candidates']:2d}  picks {verdict['picked']}")
    print(f"{len(rows)} candidates in {time.time() - t0:.0f} s")
    verdict = None if marks is None else judge_standin(rows, marks)
    if verdict is not None:
        print(standin_report(verdict, len(rows), marks))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"candidates": kit_relative(folder), "fqe_steps": steps,
                                        "seed": args.seed, "rows": rows, "table": table}, indent=1) + "\n")
    return 0 if verdict is None or verdict["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())

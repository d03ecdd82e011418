"""A learned model of the maze: an ensemble of Gaussian MLPs, the model of MOPO and COMBO (Yu et al. 2020,
2021; the ensemble of Chua et al. 2018 and Janner et al. 2019).

    python -m offrl.dynamics --dataset offrl/pointmaze-medium-gap-v0          # train, then map its errors
    python -m offrl.dynamics --study --seeds 0 1 2 --save-reference          # `make dynamics-study`

Each member i predicts the change of the normalized state and the reward as a Gaussian,

    y = [s' - s, r] ~ N(mu_i(s, a), diag(sigma_i^2(s, a)))           (y standardized by the data's statistics)

and is trained on its own stream of batches of the training split by the Gaussian negative log-likelihood

    L_i = mean_b,d [ (mu_i - y)^2 / sigma_i^2 + log sigma_i^2 ]  +  0.01 (sum max_log_var - sum min_log_var)

with log sigma^2 softly kept between two learned bounds. The `elites` members with the lowest mean squared
error on the validation split are the model. A step of the model picks one elite per row, samples y from it,
and ends the episode where the sampled reward is nearer the data's terminal reward than its other one (the
maze's sparse reward: 0 on reaching the goal, -1 otherwise). MOPO's premise is that where the model is
wrong its members disagree; what it penalizes is

    u(s, a) = max_i || sigma_i(s, a) ||_2          over the elites, in the standardized units of y

(each member's own predicted noise), beside which `elite_disagreement` is how far the elites' means lie apart.
The loss and u are those of a mopo.py (`ensemble_nll` and `uncertainty`, HOMEWORK.md section 13): `fit` takes
them as `ModelTerms`, and `--impl` says whose (the reference's by default).
`error_map` checks the premise with the simulator: per maze cell, both against the model's true one-step
error. Not a student file; the model itself needs no simulator (the error map does).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F
from tqdm import tqdm

from offrl import impl
from offrl.data import (
    DEFAULT_DATASET,
    GAP_DATASET,
    ROUTES_DATASET,
    DatasetError,
    Normalizer,
    Transitions,
    kit_root,
    load_metadata,
    load_split,
    split_validation,
)
from offrl.impl import ImplementationError
from offrl.networks import EnsembleLinear

MODEL_FILE = "dynamics.pt"


@dataclass
class EnsembleConfig:
    members: int = 7
    elites: int = 5
    hidden: int = 128
    layers: int = 3
    lr: float = 1e-3
    weight_decay: float = 1e-5
    batch_size: int = 256
    steps: int = 4000  # updates of the whole ensemble (every member one batch each)


class GaussianEnsemble(nn.Module):
    """`members` MLPs computed together: (s, a) [B, S + A] -> mean and log-variance of y, each [M, B, S + 1]."""

    def __init__(self, obs_dim: int, act_dim: int, config: EnsembleConfig, terms: ModelTerms):
        super().__init__()
        self.config, self.obs_dim, self.terms = config, obs_dim, terms
        out = obs_dim + 1
        dims = [obs_dim + act_dim] + [config.hidden] * config.layers
        blocks = []
        for a, b in zip(dims[:-1], dims[1:]):
            blocks += [EnsembleLinear(config.members, a, b), nn.SiLU()]
        self.net = nn.Sequential(*blocks, EnsembleLinear(config.members, dims[-1], 2 * out))
        self.max_log_var = nn.Parameter(torch.full((1, 1, out), 0.5))
        self.min_log_var = nn.Parameter(torch.full((1, 1, out), -10.0))
        self.register_buffer("y_mean", torch.zeros(out))
        self.register_buffer("y_std", torch.ones(out))
        self.register_buffer("elites", torch.arange(config.elites))
        self.register_buffer("rewards", torch.tensor([-1.0, 0.0]))  # the data's other and terminal reward

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(mean, log-variance) of standardized y for every member: [M, B, S + 1] each. Inputs [B, S], [B, A],
        or [M, B, .] for one batch per member."""
        x = torch.cat([obs, act], -1)
        if x.dim() == 2:
            x = x.unsqueeze(0).expand(self.config.members, -1, -1)
        mean, raw = self.net(x).chunk(2, dim=-1)
        log_var = self.max_log_var - F.softplus(self.max_log_var - raw)
        return mean, self.min_log_var + F.softplus(log_var - self.min_log_var)

    def targets(self, data: Transitions) -> torch.Tensor:
        """y of the (normalized) transitions, standardized: [N, S + 1]."""
        return (raw_targets(data) - self.y_mean) / self.y_std

    # Each from every member's outputs ([M, B, S + 1], `forward`'s), [B] or [B, S + 1]:
    def spread(self, log_var: torch.Tensor) -> torch.Tensor:
        """u over the elites, computed by the model's terms (mopo.py's `uncertainty`)."""
        return self.terms.uncertainty(log_var[self.elites])

    def elite_disagreement(self, mean: torch.Tensor) -> torch.Tensor:
        """|| std over the elites of their means ||_2: how far the members' predictions lie apart."""
        return mean[self.elites].std(0).norm(dim=-1)

    def elite_mean(self, mean: torch.Tensor) -> torch.Tensor:
        """The elites' mean prediction of standardized y."""
        return mean[self.elites].mean(0)

    @torch.no_grad()
    def uncertainty(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """u(s, a): [B]."""
        return self.spread(self(obs, act)[1])

    @torch.no_grad()
    def mean_prediction(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """The elites' mean prediction of standardized y at (s, a): [B, S + 1]."""
        return self.elite_mean(self(obs, act)[0])

    @torch.no_grad()
    def step(self, obs: torch.Tensor, act: torch.Tensor, generator: torch.Generator, terminal_fn=None
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """One imagined step from normalized states: (s' [B, S], r [B], terminal [B] bool, the elites'
        log-variances at (s, a) [E, B, S + 1], from which mopo.py's `uncertainty` is u), each row from one
        elite drawn at random, y sampled from it. With `terminal_fn` (normalized s' [B, S] ->
        [B] bool, the task's own rule) the episode ends where it says and the reward is the data's terminal
        reward there, its other reward elsewhere: a rare reward that regression smooths away (the maze's goal)
        then still ends imagined episodes."""
        mean, log_var = self(obs, act)
        pick = self.elites[torch.randint(len(self.elites), (obs.shape[0],), generator=generator)]
        rows = torch.arange(obs.shape[0])
        noise = torch.randn(mean.shape[1:], generator=generator)
        y = (mean[pick, rows] + log_var[pick, rows].mul(0.5).exp() * noise) * self.y_std + self.y_mean
        next_obs, reward = obs + y[:, :-1], y[:, -1]
        if terminal_fn is None:
            terminal = (reward - self.rewards[1]).abs() < (reward - self.rewards[0]).abs()
        else:
            terminal = terminal_fn(next_obs)
            reward = torch.where(terminal, self.rewards[1], self.rewards[0])
        return next_obs, reward, terminal, log_var[self.elites]


class NearestEnd:
    """The task's own rule for where an episode ends, read off the data instead of regressed (a regression
    smooths a rare end away): a next state s' ends an episode where the data's next state nearest to it, in
    the leading `dims` coordinates (normalized), ended one, and lies within `reach` of it. Only the data's next
    states within `reach` of an end take part, so that a query is one small distance matrix."""

    def __init__(self, data: Transitions, dims: int, reach: float):
        points = torch.as_tensor(data.next_observations[:, :dims])
        ends = torch.as_tensor(data.terminals)
        near = torch.zeros(len(points), dtype=torch.bool)
        if ends.any():
            for chunk in torch.arange(len(points)).split(8192):
                near[chunk] = torch.cdist(points[chunk], points[ends]).amin(1) <= reach
        self.points, self.ends, self.dims, self.reach = points[near], ends[near], dims, reach

    def __call__(self, next_obs: torch.Tensor) -> torch.Tensor:
        """[B] bool: which normalized next states [B, S] end their episode."""
        if len(self.points) == 0:
            return torch.zeros(len(next_obs), dtype=torch.bool)
        distance, nearest = torch.cdist(next_obs[:, :self.dims], self.points).min(1)
        return (distance <= self.reach) & self.ends[nearest]


def raw_targets(data: Transitions) -> torch.Tensor:
    """[s' - s, r] of each transition: [N, S + 1]."""
    return torch.as_tensor(np.concatenate([data.next_observations - data.observations, data.rewards[:, None]], 1))


@dataclass(frozen=True)
class ModelTerms:
    """The ensemble's two pieces that part 13 asks for, from a mopo.py (`model_terms`): its training loss and
    MOPO's uncertainty u."""
    nll: Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]  # (mean, log_var, target) -> scalar
    uncertainty: Callable[[torch.Tensor], torch.Tensor]  # the elites' log-variances [E, B, D] -> u [B]


def model_terms(implementation: str = "solutions") -> ModelTerms:
    """The terms of the mopo.py of an implementation (`solutions`, `assignment` or a folder)."""
    mopo = impl.load(implementation).module("mopo")
    return ModelTerms(mopo.ensemble_nll, mopo.uncertainty)


def fit(data: Transitions, terms: ModelTerms, config: EnsembleConfig | None = None, seed: int = 0,
        progress: bool = True) -> tuple[GaussianEnsemble, dict]:
    """An ensemble trained on the training split of normalized transitions `data` by the negative
    log-likelihood `terms.nll`, its elites picked on the validation split; returns it and its metrics (each
    member's validation error, the elites, the time)."""
    config = config or EnsembleConfig()
    torch.manual_seed(seed)
    training, validation = split_validation(data)
    model = GaussianEnsemble(data.observations.shape[1], data.actions.shape[1], config, terms)
    y_all = raw_targets(training)
    model.y_mean.copy_(y_all.mean(0))
    model.y_std.copy_(y_all.std(0).clamp_min(1e-6))
    rewards = np.unique(training.rewards[training.terminals]), np.unique(training.rewards[~training.terminals])
    if len(rewards[0]) == 1 and len(rewards[1]) == 1:
        model.rewards.copy_(torch.tensor([float(rewards[1][0]), float(rewards[0][0])]))
    x = (torch.as_tensor(training.observations), torch.as_tensor(training.actions))
    y = model.targets(training)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    generator = torch.Generator().manual_seed(seed)
    start = time.time()
    for _ in tqdm(range(config.steps), desc="dynamics ensemble", unit="step", disable=not progress,
                  dynamic_ncols=True, file=sys.stdout):
        rows = torch.randint(len(y), (config.members, config.batch_size), generator=generator)
        mean, log_var = model(x[0][rows], x[1][rows])
        loss = terms.nll(mean, log_var, y[rows]) + 0.01 * (model.max_log_var.sum() - model.min_log_var.sum())
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with torch.no_grad():
        mean, log_var = model(torch.as_tensor(validation.observations), torch.as_tensor(validation.actions))
        target = model.targets(validation)
        errors = (mean - target).pow(2).mean((1, 2))
        likelihoods = [terms.nll(m, v, target) for m, v in zip(mean, log_var)]
    model.elites.copy_(torch.argsort(errors)[:config.elites])
    metrics = {"validation_mse": [round(float(e), 6) for e in errors],
               "validation_nll": [round(float(e), 6) for e in likelihoods], "elites": model.elites.tolist(),
               "validation_mse_of_the_mean": round(float(target.pow(2).mean()), 6),
               "seconds": round(time.time() - start, 1)}
    return model.eval(), metrics


def save(model: GaussianEnsemble, normalizer: Normalizer, metrics: dict, folder: Path) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    torch.save(model.state_dict(), folder / MODEL_FILE)
    (folder / "dynamics.json").write_text(json.dumps(
        {"config": asdict(model.config), "obs_dim": model.obs_dim, "act_dim": model.net[0].weight.shape[1] -
         model.obs_dim, "normalizer": normalizer.to_json(), "metrics": metrics}, indent=2) + "\n")


def load(folder: Path, terms: ModelTerms) -> tuple[GaussianEnsemble, Normalizer]:
    saved = json.loads((Path(folder) / "dynamics.json").read_text())
    model = GaussianEnsemble(saved["obs_dim"], saved["act_dim"], EnsembleConfig(**saved["config"]), terms)
    model.load_state_dict(torch.load(Path(folder) / MODEL_FILE, weights_only=True))
    return model.eval(), Normalizer.from_json(saved["normalizer"])


# ------------------------------------------------------------------------------ the premise, measured
def true_steps(states: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The simulator's next state and reward from each raw state (x, y, vx, vy) under each action:
    ([N, 4], [N])."""
    from offrl.maze import PointMazeTask

    env = PointMazeTask()
    env.reset(seed=0)
    next_states, rewards = np.empty_like(states, dtype=np.float32), np.empty(len(states), np.float32)
    for i, (state, action) in enumerate(zip(states, actions)):
        env._env.point_env.set_state(state[:2].astype(np.float64), state[2:].astype(np.float64))
        next_states[i], rewards[i] = env.step(action)[:2]
    return next_states, rewards


def one_step_measures(model: GaussianEnsemble, normalizer: Normalizer, states: np.ndarray, actions: np.ndarray
                      ) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """From raw states [N, 4] under actions [N, 2], one step each: u, the elites' disagreement and the true error
    (|| the elites' mean prediction of y - the simulator's y ||_2, standardized units), each [N]; and that mean
    prediction [N, S + 1]."""
    next_states, rewards = true_steps(states, actions)
    truth = Transitions(normalizer(states), actions, rewards, normalizer(next_states),
                        np.zeros(len(states), bool), np.ones(len(states), bool))
    with torch.no_grad():
        mean, log_var = model(torch.as_tensor(truth.observations), torch.as_tensor(actions))
    predicted = model.elite_mean(mean)
    return {"uncertainty": model.spread(log_var), "disagreement": model.elite_disagreement(mean),
            "error": (predicted - model.targets(truth)).norm(dim=1)}, predicted


def error_map(model: GaussianEnsemble, normalizer: Normalizer, data: Transitions, per_cell: int = 64,
              seed: int = 0) -> dict:
    """Per free cell of the maze: u(s, a) and the model's true one-step error, both averaged over `per_cell`
    states (a uniform position in the cell, a velocity of a random row of `data`, raw) and uniform actions.
    The true error is || the elites' mean prediction of y - the simulator's y ||_2, in u's standardized units.
    Returns the cells, their visits in `data`, both averages and their rank correlation over the cells."""
    from offrl.evaluation import spearman
    from offrl.maze import MAZES, PointMazeTask, free_cells

    env = PointMazeTask()
    rng = np.random.default_rng(seed)
    cells = free_cells(MAZES[env.task.maze])
    raw = normalizer.inverse(data.observations)
    visits = {cell: 0 for cell in cells}
    for xy in raw[:, :2]:
        cell = env.cell_of(xy)
        if cell in visits:
            visits[cell] += 1
    rows, samples = [], {"uncertainty": [], "disagreement": [], "error": []}
    for cell in cells:
        centre = env.cell_center(cell)
        states = np.concatenate([centre + rng.uniform(-0.35, 0.35, (per_cell, 2)),
                                 raw[rng.integers(len(raw), size=per_cell), 2:]], 1).astype(np.float32)
        actions = rng.uniform(-1, 1, (per_cell, 2)).astype(np.float32)
        measured, _ = one_step_measures(model, normalizer, states, actions)
        rows.append({"cell": list(cell), "visits": visits[cell],
                     **{name: round(float(values.mean()), 6) for name, values in measured.items()}})
        for name, values in measured.items():
            samples[name] += values.tolist()
    over_cells = {name: [r[name] for r in rows] for name in samples}
    return {"cells": rows, "per_cell": per_cell,
            "rank_correlation": {name: {"over_cells": round(spearman(over_cells[name], over_cells["error"]), 4),
                                        "over_samples": round(spearman(samples[name], samples["error"]), 4)}
                                 for name in ("uncertainty", "disagreement")}}


POINT_RADIUS = 0.1  # the point's own radius: how near its centre comes to a wall face


def wall_contacts(model: GaussianEnsemble, normalizer: Normalizer, per_face: int = 16, seed: int = 0) -> dict:
    """The model where a wall stops the point: for every face between a free cell and a wall, `per_face`
    states touching it (the centre within 0.05 of the nearest it can come, moving toward the wall at up to 2,
    raw) under a full push into the wall, beside the same states moved to the cell's centre line (the open
    floor, nothing to hit within a step). For both: the mean true one-step error, u and disagreement (as in
    `error_map`), and at the walls the fraction of steps the model moves the point into the wall."""
    from offrl.maze import MAZES, PointMazeTask, free_cells

    env = PointMazeTask()
    rng = np.random.default_rng(seed)
    maze = MAZES[env.task.maze]
    free = set(free_cells(maze))
    sides = ((1, 0), (-1, 0), (0, 1), (0, -1))
    faces = [(cell, (cell[0] + dr, cell[1] + dc)) for cell in sorted(free) for dr, dc in sides
             if (cell[0] + dr, cell[1] + dc) not in free]
    measured = {place: {"uncertainty": [], "disagreement": [], "error": []} for place in ("wall", "open")}
    into_wall = []
    for cell, wall in faces:
        centre = env.cell_center(cell)
        inward = env.cell_center(wall) - centre  # a unit vector: cells are 1 apart
        across = np.array([-inward[1], inward[0]])
        along, reach = rng.uniform(-0.3, 0.3, per_face), 0.5 - POINT_RADIUS - rng.uniform(0, 0.05, per_face)
        velocity = rng.uniform(0, 2, per_face)[:, None] * inward + rng.normal(0, 0.3, per_face)[:, None] * across
        actions = np.tile(inward, (per_face, 1)).astype(np.float32)
        places = {"wall": centre + reach[:, None] * inward + along[:, None] * across,
                  "open": centre + along[:, None] * across}
        for place, xy in places.items():
            states = np.concatenate([xy, velocity], 1).astype(np.float32)
            values, predicted = one_step_measures(model, normalizer, states, actions)
            for name, value in values.items():
                measured[place][name] += value.tolist()
            if place == "wall":
                step = (predicted * model.y_std + model.y_mean)[:, :-1].numpy()
                moved = normalizer.inverse(normalizer(states) + step)
                into_wall += ((moved[:, :2] - centre) @ inward > 0.5 - POINT_RADIUS + 0.02).tolist()
    return {"faces": len(faces), "per_face": per_face,
            **{place: {name: round(float(np.mean(v)), 4) for name, v in values.items()}
               for place, values in measured.items()},
            "model_moves_into_the_wall": round(float(np.mean(into_wall)), 4)}


# ------------------------------------------------------------------------------------ the study
STUDY_DATASETS = (DEFAULT_DATASET, ROUTES_DATASET, GAP_DATASET)
REFERENCE_FILE = "reference_dynamics.json"  # in notebooks/, written by `make dynamics-study`


def study_run(dataset: str, seed: int, config: dict, per_cell: int, implementation: str) -> dict:
    """One ensemble fitted on all of `dataset` and its error map: its metrics."""
    torch.set_num_threads(1)
    raw = load_split(dataset, "all")
    normalizer = Normalizer.fit(raw.observations)
    model, metrics = fit(normalizer.apply(raw), model_terms(implementation), EnsembleConfig(**config), seed,
                         progress=False)
    return {"dataset": dataset, "seed": seed, **metrics,
            "error_map": error_map(model, normalizer, normalizer.apply(raw), per_cell, seed),
            "wall_contacts": wall_contacts(model, normalizer, seed=seed)}


def study(seeds: list[int], datasets=STUDY_DATASETS, config: EnsembleConfig | None = None, per_cell: int = 64,
          workers: int = 2, implementation: str = "solutions") -> dict:
    """Every (dataset, seed) run, `workers` processes at a time (one torch thread each), with the commit."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    from offrl.demo import git_commit

    config = config or EnsembleConfig()
    jobs = [(dataset, seed) for dataset in datasets for seed in seeds]
    start = time.time()
    with ProcessPoolExecutor(max(1, workers), mp_context=mp.get_context("spawn")) as pool:
        futures = [pool.submit(study_run, dataset, seed, asdict(config), per_cell, implementation)
                   for dataset, seed in jobs]
        runs = [f.result() for f in tqdm(futures, desc=f"dynamics study: {len(jobs)} runs", unit="run",
                                         dynamic_ncols=True, file=sys.stdout)]
    return {"commit": git_commit(), "config": asdict(config), "per_cell": per_cell, "seeds": seeds,
            "workers": workers, "wall_seconds": round(time.time() - start, 1), "runs": runs}


def main(argv: list[str] | None = None) -> int:
    from offrl.maze import TASK_ENV_ID  # the simulator: the error map only, never the model itself

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", default=DEFAULT_DATASET)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--impl", default="solutions", help="whose mopo.py trains the model and computes u: "
                        "solutions | assignment | PATH to a folder")
    parser.add_argument("--out", type=Path, default=None, help="default: results/dynamics/<dataset>/seed<seed>")
    parser.add_argument("--per-cell", type=int, default=64, help="states per maze cell in the error map")
    for name, value in asdict(EnsembleConfig()).items():
        parser.add_argument(f"--{name.replace('_', '-')}", type=type(value), default=value)
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--study", action="store_true", help=f"every seed of --seeds on {', '.join(STUDY_DATASETS)}")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--save-reference", action="store_true", help=f"--study: write notebooks/{REFERENCE_FILE}")
    args = parser.parse_args(argv)
    config = EnsembleConfig(**{name: getattr(args, name) for name in asdict(EnsembleConfig())})
    if args.study:
        result = study(args.seeds, STUDY_DATASETS, config, args.per_cell, args.workers, args.impl)
        path = kit_root() / "notebooks" / REFERENCE_FILE if args.save_reference else Path(
            args.out or Path("results") / "dynamics" / REFERENCE_FILE)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(result, indent=1) + "\n")
        print(f"wrote {path} ({result['wall_seconds']:.0f} s)")
        return 0
    torch.set_num_threads(1)
    try:
        raw = load_split(args.dataset, "all")
    except DatasetError as err:
        parser.exit(2, f"error: {err}\n")
    normalizer = Normalizer.fit(raw.observations)
    try:
        terms = model_terms(args.impl)
    except ImplementationError as err:
        parser.exit(2, f"error: {err}\n")
    model, metrics = fit(normalizer.apply(raw), terms, config, args.seed, not args.no_progress)
    out = args.out or Path("results") / "dynamics" / Path(args.dataset).name / f"seed{args.seed}"
    save(model, normalizer, metrics, out)
    if json.loads(load_metadata(args.dataset).get("eval_env_spec") or "{}").get("id") == TASK_ENV_ID:
        metrics["error_map"] = error_map(model, normalizer, normalizer.apply(raw), args.per_cell, args.seed)
        save(model, normalizer, metrics, out)
    summary = {k: v for k, v in metrics.items() if k != "error_map"}
    if "error_map" in metrics:
        summary["rank_correlation_with_the_true_error"] = metrics["error_map"]["rank_correlation"]
    print(json.dumps({**summary, "out": str(out)}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

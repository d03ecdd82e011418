"""Probes for the notebooks' exercise cells: run one cell alone, call the function it defines on plain
inputs, and describe what came back as plain JSON.

The same probe runs twice per case: in the trusted grader on the source notebook's cell, and in the
sandboxed child on the student's cell. The child has numpy and torch but not the kit (an exercise must not
be answerable by importing it), so this file imports nothing of the kit: the names a notebook gives its
exercise cells besides their own imports are defined here (`cell_namespace`). It holds no expected values
and no reference code.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np
import torch

MAX_ITEMS = 10_000  # the largest answer described; anything longer is "other"


# ------------------------------------------------------------------- what an exercise cell may use
def episode_slices(episode_ends) -> list[slice]:
    """The index range of each episode, in dataset order (the kit's `offrl.data.episode_slices`)."""
    ends = np.flatnonzero(np.asarray(episode_ends, dtype=bool))
    starts = np.concatenate([[0], ends[:-1] + 1])
    return [slice(int(s), int(e) + 1) for s, e in zip(starts, ends)]


@dataclass(frozen=True)
class MazeCells:
    """The maze's cells as notebook 2's `task` gives them (gymnasium-robotics' medium point maze: 8 x 8 cells
    of size 1 centred on the origin, row 0 at the top)."""
    rows: int = 8
    columns: int = 8
    size: float = 1.0
    start_cell: tuple[int, int] = (6, 6)
    goal_cell: tuple[int, int] = (6, 1)

    def cell_of(self, xy) -> tuple[int, int]:
        x, y = (float(v) for v in np.asarray(xy, dtype=np.float64)[:2])
        return (math.floor((self.rows / 2 * self.size - y) / self.size),
                math.floor((x + self.columns / 2 * self.size) / self.size))


@dataclass
class Dataset:
    """A dataset with the fields of the kit's `Transitions` (episodes contiguous)."""
    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_observations: np.ndarray
    terminals: np.ndarray
    timeouts: np.ndarray

    @property
    def episode_ends(self) -> np.ndarray:
        return self.terminals | self.timeouts

    def __len__(self) -> int:
        return len(self.rewards)


class Policy(torch.nn.Module):
    """A policy with the kit's `GaussianPolicy` interface: `mean(obs)`, `act(obs, deterministic=True)`."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 8):
        super().__init__()
        self.mean_net = torch.nn.Sequential(torch.nn.Linear(obs_dim, hidden), torch.nn.ReLU(),
                                            torch.nn.Linear(hidden, act_dim))
        self.log_std = torch.nn.Parameter(torch.full((act_dim,), -0.5))

    def mean(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.mean_net(obs))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.mean(obs)

    def act(self, obs: torch.Tensor, deterministic: bool = True) -> torch.Tensor:
        if deterministic:
            return self.mean(obs)
        return (self.mean(obs) + self.log_std.exp() * torch.randn_like(self.mean(obs))).clamp(-1.0, 1.0)


def cell_namespace() -> dict:
    """The globals an exercise cell runs with: the notebooks' imports and the helpers they name."""
    return {"__name__": "exercise_cell", "np": np, "torch": torch, "json": json, "math": math,
            "episode_slices": episode_slices, "task": MazeCells()}


# --------------------------------------------------------------------------------------- answers
def describe(x, depth: int = 0) -> dict:
    """An answer as plain data: numbers, arrays and tensors by shape and values; lists, tuples, dicts and
    slices by their items; anything else by the word "other"."""
    if depth > 4:
        return {"kind": "other"}
    if isinstance(x, torch.Tensor):
        t = x.detach()
        if t.numel() > MAX_ITEMS or not (t.is_floating_point() or t.dtype in (torch.int64, torch.int32, torch.bool)):
            return {"kind": "other"}
        return {"kind": "tensor", "shape": list(t.shape), "values": t.double().reshape(-1).tolist()}
    if isinstance(x, np.ndarray):
        if x.dtype.kind not in "fiub" or x.size > MAX_ITEMS:
            return {"kind": "other"}
        return {"kind": "array", "shape": list(x.shape), "values": x.astype(np.float64).reshape(-1).tolist()}
    if isinstance(x, (bool, np.bool_)):
        return {"kind": "bool", "values": [float(x)]}
    if isinstance(x, (int, float, np.integer, np.floating)):
        return {"kind": "number", "integer": isinstance(x, (int, np.integer)), "values": [float(x)]}
    if isinstance(x, slice):
        bounds = [x.start, x.stop, x.step]
        if not all(b is None or isinstance(b, (int, np.integer)) for b in bounds):
            return {"kind": "other"}
        return {"kind": "slice", "values": [None if b is None else int(b) for b in bounds]}
    if isinstance(x, (list, tuple)) and len(x) <= MAX_ITEMS:
        return {"kind": type(x).__name__ if type(x) in (list, tuple) else "other",
                "items": [describe(item, depth + 1) for item in x]}
    if type(x) is dict and len(x) <= MAX_ITEMS and all(type(k) is str for k in x):
        return {"kind": "dict", "keys": list(x), "items": [describe(v, depth + 1) for v in x.values()]}
    return {"kind": "other"}


def dataset(case: dict) -> Dataset:
    obs = np.asarray(case["observations"], dtype=np.float32)
    ends = np.asarray(case["ends"], dtype=bool)
    terminals = np.asarray(case["terminals"], dtype=bool) & ends
    return Dataset(observations=obs, actions=np.asarray(case["actions"], dtype=np.float32),
                   rewards=np.asarray(case["rewards"], dtype=np.float32), next_observations=obs + 0.05,
                   terminals=terminals, timeouts=ends & ~terminals)


def policy(seed: int, obs_dim: int, act_dim: int) -> Policy:
    torch.manual_seed(seed)
    return Policy(obs_dim, act_dim)


# ---------------------------------------------------------------------------------------- probes
def call(function, case):
    """The function on the case's arguments: plain numbers and lists, numpy arrays where `arrays` says so."""
    arrays = set(case.get("arrays", ()))
    return function(*[np.asarray(a) if i in arrays else a for i, a in enumerate(case["args"])])


def episodes_from(function, case):
    return function(dataset(case), tuple(case["cell"]))


def action_disagreement(function, case):
    policy_a = policy(case["seed_a"], case["obs_dim"], case["act_dim"])
    policy_b = policy(case["seed_b"], case["obs_dim"], case["act_dim"])
    states = torch.tensor(case["states"], dtype=torch.float32)
    torch.manual_seed(case["seed_a"] + 1)  # a sampled action, were one drawn, is the same on both sides
    return function(policy_a, policy_b, states)


def with_plain_data(function, case):
    return function(json.loads(json.dumps(case["data"])))


PROBES = {"call": call, "episodes_from": episodes_from,
          "action_disagreement": action_disagreement, "with_plain_data": with_plain_data}


def run_cell(source: str, function: str, probe: str, cases: list[dict]) -> dict:
    """Run the cell's source in a fresh namespace, then the probe on each case: {"status", "results"}."""
    namespace = cell_namespace()
    try:
        exec(compile(source, "<exercise cell>", "exec", dont_inherit=True), namespace)  # noqa: S102
    except BaseException as err:  # noqa: BLE001 - SystemExit included: the cell is the student's
        return {"status": "cell_error", "error": {"type": type(err).__name__[:40]}}
    graded = namespace.get(function)
    if not callable(graded):
        return {"status": "undefined"}
    results = []
    for case in cases:
        try:
            results.append({"ok": True, "out": describe(PROBES[probe](graded, case))})
        except NotImplementedError:
            results.append({"ok": False, "not_implemented": True})
        except Exception as err:  # noqa: BLE001 - the student's exception is data here
            results.append({"ok": False, "error": {"type": type(err).__name__[:40]}})
    return {"status": "ok", "results": results}

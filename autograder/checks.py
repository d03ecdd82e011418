"""The hidden tests: which cases each part is probed on, how answers are compared, and the points.

Cases come from a fixed grading seed, so every grading of the same files gives the same score. Student
answers are compared with the reference's answers to the same probe on the same case. Feedback says
what was checked and how many cases matched, never the inputs or the expected values.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

GRADING_SEED = 7_246_113


@dataclass
class Check:
    name: str                 # what is checked, shown to the student
    points: float
    cases: list[dict]
    compare: Callable[[dict, dict], str | None]  # (student result, reference result) -> None or what differs


@dataclass
class Part:
    id: str                   # "3a"
    function: str             # "expectile_loss"
    probe: str
    files: list[str]
    checks: list[Check] = field(default_factory=list)
    wall_seconds: float = 60.0

    @property
    def points(self) -> float:
        return sum(c.points for c in self.checks)


# ------------------------------------------------------------------------------------------ compare
def values(desc) -> np.ndarray:
    """The flat values of a description: a list of plain numbers, or ValueError."""
    flat = desc.get("values")
    if not isinstance(flat, list) or not all(type(x) in (int, float) for x in flat):
        raise ValueError("values are not a flat list of numbers")
    return np.asarray(flat, dtype=np.float64)


def shape_of(desc) -> list[int] | None:
    shape = desc.get("shape")
    if not isinstance(shape, list) or len(shape) > 8 or not all(type(d) is int and 0 <= d for d in shape):
        return None
    return shape


def one_digit(x: float) -> str:
    """A number with one significant digit: all that feedback reveals of a value the student's code set."""
    return f"{float(f'{x:.1g}'):g}"


def same_values(student, reference, rtol=1e-4, atol=1e-5, need=("tensor",), scalar=False) -> str | None:
    """None if the student's description matches the reference's, else a reason from a fixed vocabulary
    (no shapes, types or values the student's code chose, except one digit of the largest difference)."""
    if reference is None:
        return None if student is None else "a gradient where none should be"
    if not isinstance(student, dict) or "kind" not in student:
        return "nothing comparable was returned" if student is None else "an unexpected answer"
    kind = student.get("kind")
    if kind not in ("tensor", "array", "number"):
        return f"returned something that is not a {' or '.join(KIND_NAMES[k] for k in need)}"
    if "tensor" in need and kind != "tensor" and reference.get("kind") == "tensor":
        return f"returned a {KIND_NAMES[kind]}, expected a torch tensor"
    s_shape, r_shape = shape_of(student), list(reference["shape"])
    if s_shape is None:
        return "the answer could not be read"
    if scalar:
        if int(np.prod(s_shape)) != 1:
            return "returned several values, expected a scalar"
    elif len(s_shape) != len(r_shape):
        return "returned the wrong number of dimensions"
    elif s_shape != r_shape:
        return "returned the wrong shape"
    s, r = values(student), values(reference)
    if s.shape != r.shape:
        return "returned the wrong number of values"
    if not np.allclose(s, r, rtol=rtol, atol=atol, equal_nan=False):
        if not np.all(np.isfinite(s)):
            return "values are NaN or infinite where the reference's are finite"
        return f"values differ (largest difference about {one_digit(float(np.max(np.abs(s - r))))})"
    return None


KIND_NAMES = {"tensor": "torch tensor", "array": "numpy array", "number": "number"}


def compare_keys(*keys, scalar_out=False, rtol=1e-4, atol=1e-5, need=("tensor",)):
    """Compare the listed result keys with the reference's, recursively through lists and dicts."""
    def compare_any(s, r, where: str) -> str | None:
        if isinstance(r, dict) and "kind" in r or r is None:
            why = same_values(s, r, rtol, atol, need, scalar=scalar_out and where == "out")
            return None if why is None else (why if where == "out" else f"{where}: {why}")
        if isinstance(r, dict):
            if not isinstance(s, dict):
                return f"{where}: missing"
            for k, rv in r.items():
                why = compare_any(s.get(k), rv, f"{where}.{k}" if where != "metrics" else k)
                if why:
                    return why
            return None
        if isinstance(r, list):
            if not isinstance(s, list) or len(s) != len(r):
                return f"{where}: a different number of entries"
            for i, (si, ri) in enumerate(zip(s, r)):
                why = compare_any(si, ri, f"{where}[{i}]")
                if why:
                    return why
            return None
        if isinstance(r, bool):
            return None if s is r else f"{where}: differs from the reference"
        if not isinstance(s, (int, float)) or isinstance(s, bool) or \
                not math.isclose(float(s), float(r), rel_tol=max(rtol, 1e-9), abs_tol=atol):
            return f"{where}: differs from the reference"
        return None

    def compare(student: dict, reference: dict) -> str | None:
        for key in keys:
            why = compare_any(student.get(key), reference.get(key), key)
            if why:
                return why
        return None
    return compare


def exact_rows(student: dict, reference: dict) -> str | None:
    for key in ("out", "observations", "actions", "ends"):
        if key not in reference:
            continue
        why = same_values(student.get(key), reference[key], rtol=0, atol=1e-6, need=("array", "tensor"))
        if why:
            return "kept transitions differ from the reference's: " + why
    return None


# ------------------------------------------------------------------------------------------- inputs
def episodes(rng, n_episodes, max_len=8, integer_rewards=False, terminal_fraction=0.3):
    lengths = rng.integers(1, max_len + 1, n_episodes)
    n = int(lengths.sum())
    ends = np.zeros(n, bool)
    ends[np.cumsum(lengths) - 1] = True
    rewards = rng.integers(-3, 4, n).astype(float) if integer_rewards else rng.normal(size=n)
    terminals = ends & (rng.random(n) < terminal_fraction)
    return rewards, ends, terminals


def dataset_case(rng, n_episodes, top_percent, integer_rewards=True, max_len=6):
    rewards, ends, terminals = episodes(rng, n_episodes, max_len, integer_rewards)
    n = len(rewards)
    return {"rewards": rewards.tolist(), "ends": ends.tolist(), "terminals": terminals.tolist(),
            "observations": rng.normal(size=(n, 3)).round(3).tolist(),
            "actions": rng.uniform(-1, 1, size=(n, 2)).round(3).tolist(), "top_percent": top_percent}


def policy_case(rng, batch):
    return {"seed": int(rng.integers(1 << 30)), "obs_dim": 3, "act_dim": 2,
            "log_std": rng.uniform(-1, 0.5, 2).tolist(), "obs": rng.normal(size=(batch, 3)).tolist(),
            "act": rng.uniform(-1, 1, size=(batch, 2)).tolist()}


def batch(rng, n=48, obs_dim=4, act_dim=2):
    return {"observations": rng.normal(size=(n, obs_dim)).tolist(),
            "actions": rng.uniform(-1, 1, size=(n, act_dim)).tolist(),
            "rewards": rng.choice([-1.0, 0.0], n, p=[0.85, 0.15]).tolist(),
            "next_observations": rng.normal(size=(n, obs_dim)).tolist(),
            "terminals": (rng.random(n) < 0.15).astype(float).tolist()}


def iql_case(rng, steps, **config):
    return {"seed": int(rng.integers(1 << 30)), "obs_dim": 4, "act_dim": 2,
            "config": {"hidden": 32, "expectile": 0.8, "temperature": 0.5, "tau": 0.05, **config},
            "batches": [batch(rng) for _ in range(steps)], "stride": 3}


# -------------------------------------------------------------------------------------------- parts
def unit_parts() -> list[Part]:
    rng = np.random.default_rng(GRADING_SEED)
    shapes = [[7], [4, 3], [2, 3, 5], [1]]

    def returns_cases(n, **kw):
        out = []
        for i in range(n):
            rewards, ends, _ = episodes(rng, int(rng.integers(1, 20)), **kw)
            out.append({"rewards": rewards.tolist(), "ends": ends.tolist(), "dtype": ["float32", "float64"][i % 2]})
        return out

    def rtg_cases(n, gammas, max_len=8):
        out = []
        for i in range(n):
            rewards, ends, _ = episodes(rng, int(rng.integers(1, 12)), max_len)
            out.append({"rewards": rewards.tolist(), "ends": ends.tolist(), "dtype": ["float64", "float32"][i % 2],
                        "gamma": gammas[i % len(gammas)]})
        return out

    def expectile_cases(n, expectiles, dtypes=("float32", "float64")):
        out = []
        for i in range(n):
            shape = shapes[i % len(shapes)]
            diff = rng.normal(scale=2.0, size=shape)
            diff.reshape(-1)[0] = 0.0
            out.append({"diff": diff.reshape(-1).tolist(), "shape": shape, "dtype": dtypes[i % len(dtypes)],
                        "expectile": expectiles[i % len(expectiles)]})
        return out

    one_step = {"rewards": [1.5, -2.0, 0.25], "ends": [True, True, True], "dtype": "float64"}
    one_episode = {"rewards": rng.normal(size=9).tolist(), "ends": [False] * 8 + [True], "dtype": "float32"}
    ties = [dataset_case(rng, 10, p, integer_rewards=True, max_len=2) for p in (10, 20, 30)]
    weights_cases = [{"advantages": rng.normal(scale=2, size=12).tolist(), "temperature": t, "max_weight": w,
                      "dtype": d} for t, w, d in ((1 / 3, 100.0, "float32"), (0.1, 100.0, "float64"),
                                                  (2.0, 5.0, "float32"), (1.0, None, "float32"))]
    huge = [{"advantages": (rng.uniform(5, 50, 10) * s).tolist(), "temperature": 0.1, "max_weight": w,
             "dtype": "float32"} for s, w in ((1, 100.0), (1, 7.5), (-1, 100.0))]
    q_target_cases = [{"rewards": rng.normal(size=9).tolist(), "terminals": (rng.random(9) < 0.4).astype(float).tolist(),
                       "next_v": rng.normal(size=9).tolist(), "gamma": g, "bool_terminals": b}
                      for g, b in ((0.99, False), (0.9, True), (0.0, False), (1.0, True))]
    loss_pairs = [{"q1": rng.normal(size=n).tolist(), "q2": rng.normal(size=n).tolist(), "y": rng.normal(size=n).tolist()}
                  for n in (1, 6, 33)]

    return [
        Part("1a", "trajectory_returns", "trajectory_returns", ["filtered_bc"], [
            Check("values on random datasets (float32 and float64, 1 to 19 episodes)", 3, returns_cases(6),
                  compare_keys("out", need=("array", "tensor"))),
            Check("edge cases: a single episode, episodes of one step", 2, [one_step, one_episode],
                  compare_keys("out", need=("array", "tensor")))]),
        Part("1b", "filter_top_trajectories", "filter_top_trajectories", ["filtered_bc"], [
            Check("keeps whole top episodes, in dataset order", 5,
                  [dataset_case(rng, e, p, integer_rewards=False) for e, p in ((8, 25), (20, 10), (5, 60), (12, 50))],
                  exact_rows),
            Check("k = max(1, ceil(E * p / 100)): small and fractional percentages, 100%, one episode", 3,
                  [dataset_case(rng, 7, 1, False), dataset_case(rng, 9, 33.3, False), dataset_case(rng, 6, 100, False),
                   dataset_case(rng, 1, 10, False)], exact_rows),
            Check("ties in return: the earlier episode wins", 2, ties, exact_rows)]),
        Part("1c", "bc_loss", "bc_loss", ["filtered_bc"], [
            Check("value of -mean log pi(a|s)", 3, [policy_case(rng, b) for b in (1, 7, 64)],
                  compare_keys("out", scalar_out=True)),
            Check("gradient reaches every policy parameter", 2, [policy_case(rng, 16)], compare_keys("grads"))]),
        Part("2a", "discounted_returns_to_go", "discounted_returns_to_go", ["awr"], [
            Check("values on random datasets (gamma 0.99 and 0.5)", 5, rtg_cases(6, [0.99, 0.5]),
                  compare_keys("out", need=("array", "tensor"))),
            Check("no leak across episode ends; episodes of one step; a single episode", 3,
                  [{**one_step, "gamma": 0.99}, {**one_episode, "gamma": 0.9}] + rtg_cases(2, [0.95], max_len=2),
                  compare_keys("out", need=("array", "tensor"))),
            Check("gamma 0 and gamma 1", 2, rtg_cases(4, [0.0, 1.0]), compare_keys("out", need=("array", "tensor")))]),
        Part("2b", "value_mse_loss", "value_mse_loss", ["awr"], [
            Check("value and gradient of mean((V(s) - R)^2)", 3,
                  [{"seed": int(rng.integers(1 << 30)), "obs_dim": 3, "obs": rng.normal(size=(b, 3)).tolist(),
                    "returns": rng.normal(scale=5, size=b).tolist()} for b in (1, 10, 50)],
                  compare_keys("out", "grads", scalar_out=True))]),
        Part("2c", "awr_weights", "awr_weights", ["awr"], [
            Check("values of exp(A / temperature): the temperature divides", 4, weights_cases, compare_keys("out")),
            Check("the clip at max_weight binds for huge advantages", 2, huge, compare_keys("out")),
            Check("the weights carry no gradient (checked from values: d sum(w * A) / dA = w)", 1,
                  weights_cases[:1], compare_keys("out", "grad_through"))]),
        Part("2d", "weighted_bc_loss", "weighted_bc_loss", ["awr"], [
            Check("value of -mean(w * log pi(a|s))", 3,
                  [{**policy_case(rng, b), "weights": rng.uniform(0, 5, b).tolist()} for b in (1, 9, 40)],
                  compare_keys("out", scalar_out=True)),
            Check("gradient reaches every policy parameter", 2,
                  [{**policy_case(rng, 12), "weights": rng.uniform(0, 3, 12).tolist()}], compare_keys("grads"))]),
        Part("3a", "expectile_loss", "expectile_loss", ["awr", "iql"], [
            Check("values on random inputs of several shapes and dtypes", 4, expectile_cases(6, [0.7, 0.9, 0.1]),
                  compare_keys("out")),
            Check("expectile 0.5 is half the squared error", 2, expectile_cases(2, [0.5]), compare_keys("out"))]),
        Part("3b", "iql_value_loss", "iql_value_loss", ["awr", "iql"], [
            Check("value of mean(L_tau(target_q - v))", 2,
                  [{"v": rng.normal(size=n).tolist(), "target_q": rng.normal(size=n).tolist(), "expectile": e}
                   for n, e in ((5, 0.7), (40, 0.9), (1, 0.5))], compare_keys("out", scalar_out=True)),
            Check("the gradient with respect to V", 2,
                  [{"v": rng.normal(size=20).tolist(), "target_q": rng.normal(size=20).tolist(), "expectile": 0.8}],
                  compare_keys("v_grad"))]),
        Part("3c", "iql_q_target", "iql_q_target", ["awr", "iql"], [
            Check("values of r + gamma (1 - terminal) V(s')", 3, q_target_cases[:2], compare_keys("out")),
            Check("terminals as bools or floats; gamma 0 and 1", 2, q_target_cases[2:], compare_keys("out")),
            Check("the target carries no gradient (checked from values: d sum(y * V') / dV' = y)", 1,
                  q_target_cases[:1], compare_keys("out", "grad_through"))]),
        Part("3d", "iql_q_loss", "iql_q_loss", ["awr", "iql"], [
            Check("value of mean((q1 - y)^2) + mean((q2 - y)^2)", 2, loss_pairs, compare_keys("out", scalar_out=True)),
            Check("gradients with respect to both critics", 2, loss_pairs[1:], compare_keys("q1_grad", "q2_grad"))]),
        Part("3e", "soft_update", "soft_update", ["awr", "iql"], [
            Check("Polyak averaging for tau 0.005, 0.3 and 1", 3,
                  [{"seed": int(rng.integers(1 << 30)), "tau": t} for t in (0.005, 0.3, 1.0)],
                  compare_keys("out", rtol=1e-5, atol=1e-7)),
            Check("in place, and the source network untouched", 2, [{"seed": 5, "tau": 0.5}],
                  compare_keys("out", "held_params", "source_params", rtol=1e-5, atol=1e-7))]),
        Part("3f", "IQL.update", "iql_update", ["awr", "iql"], [
            Check("one update from identical weights: returned losses", 5, [iql_case(rng, 1)],
                  compare_keys("metrics")),
            Check("one update from identical weights: V, policy, Q and target-Q parameters", 5, [iql_case(rng, 1)],
                  compare_keys("params", rtol=1e-4, atol=1e-6)),
            Check("five updates in a row (other expectile, temperature and tau)", 5,
                  [iql_case(rng, 5, expectile=0.6, temperature=2.0, tau=0.3)],
                  compare_keys("metrics", "params", rtol=1e-3, atol=1e-5))], wall_seconds=90.0),
    ]


def rankdata(x: np.ndarray) -> np.ndarray:
    order = np.argsort(x, kind="stable")
    ranks = np.empty(len(x))
    ranks[order] = np.arange(len(x))
    for value in np.unique(x):  # ties share their mean rank
        tie = x == value
        ranks[tie] = ranks[tie].mean()
    return ranks


def spearman(a, b) -> float:
    ra, rb = rankdata(np.asarray(a, float)), rankdata(np.asarray(b, float))
    if ra.std() == 0 or rb.std() == 0:
        return 0.0
    return float(np.corrcoef(ra, rb)[0, 1])

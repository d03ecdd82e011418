"""Part 4, the learning checks: short seeded trainings of the student's own algorithms, judged by trusted code.

The sandboxed child trains the student's class on a file of transitions, starting from networks that both
sides build from one seed, and answers with the trained networks' parameters as plain numbers. The grader
loads them into the kit's own network classes and measures them here, on states the child never saw:

- 4a filtered BC, on the maze: the policy's actions on the top episodes of a held-out tenth of the
  dataset (by return, cut at the training data's top-10% return), mean squared error to the data's actions.
- 4b AWR, on the maze: V on held-out states against their Monte-Carlo returns, mean squared error.
- 4c IQL, on a U-shaped corridor made here: the goal sits at the foot of one arm, and the foot of the other
  arm is two units away in a straight line but six along the corridor. V must rank the corridor's centre
  line by its distance along the corridor, both over the whole corridor and over the far arm alone, where
  the straight-line distance gets the order backwards: a value that ignores the wall scores -1 there.
  The data are short random walks: only TD backups across them reach the far arm (stitching, in small).
- 10d FQE (optional part 10), on the full routes: the child fits the student's FQE to each of the grader's
  own candidate policies (autograder/candidates/, made by tools/make_candidates.py --hidden: other seeds and
  settings than the public set, policies that imitate the data well and badly at every level of return) on
  the training split. Here, with the kit's networks: each Q's estimate mean Q(s0, pi(s0)) from the task's
  start states, ranked against the candidates' true discounted returns (Spearman). Two conditions, their
  limits calibrated as the thresholds are (thresholds.json's "conditions"): the estimates' mean absolute
  error to the true returns (a constant at the returns' median is the trivial learner), and the agreement
  of the Q networks with the reference FQE's (trained here, on the same seed) on held-out state-action pairs
  of the validation split, once each policy's Q has the mean over the policies taken out: what tells one
  policy's value from another's at the same (s, a). A Q that is one number per policy (chosen by how well
  the policy imitates the data, say) agrees with nothing there. The child gets the policies' weights under
  anonymous names, never their returns, and no simulator to roll them out in.
- 11e fine-tuning (optional part 11), on the gap maze in coordinates the grader turned a quarter turn
  (`autograder.online`): the child's student IQL starts from the kit's offline IQL checkpoint, which never
  reaches the goal, and fine-tunes with the student's part 11 pieces in the kit's loop for a fixed number of
  environment steps, which the grader serves (the simulator runs here) and counts. Here: the success rate
  of the returned policy from the start, in the grader's own rollouts.

Every network must also have moved from its initial weights: a submission whose algorithm never updates
its networks gets nothing. No metric is computed by code that ran in the child.
"""

from __future__ import annotations

import atexit
import copy
import json
import math
import os
import shutil
import tempfile
import threading
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch

from autograder import online
from autograder.checks import one_digit, shape_of, values
from autograder.probes import TRANSITION_FIELDS, initial_networks
from offrl.data import DEFAULT_DATASET, ROUTES_DATASET, load_preset
from offrl.evaluation import spearman
from offrl.offline_eval import RANKING_FQE_CONFIG, RANKING_FQE_STEPS

HERE = Path(__file__).resolve().parent
THRESHOLDS = HERE / "thresholds.json"
LEARNING_SEED = 0           # the student's runs; calibration uses others
HOLDOUT_SEED = 90_417       # which maze episodes the child never gets
HOLDOUT_FRACTION = 0.1
PROBE_STATES = 512
NETWORK_LABELS = {"policy": "policy", "value": "value network", "q": "Q networks"}
HIDDEN_CANDIDATES = HERE / "candidates" / Path(ROUTES_DATASET).name
CANDIDATE_ORDER_SEED = 4_127  # the order (and so the anonymous names) the child gets the candidates in
FQE_PAIRS, FQE_PAIRS_SEED = 1024, 77  # 10d's held-out state-action pairs of the validation split
FQE_CONDITIONS = {"error": ("mean absolute error of the estimates to the true discounted returns", "max"),
                  "agreement": ("agreement with the reference FQE's Q from one policy to the next on held-out "
                                "state-action pairs", "min")}


class AnswerError(ValueError):
    """The child's answer cannot be measured; the message is from a fixed vocabulary."""


@dataclass(frozen=True)
class LearningCheck:
    id: str
    what: str            # shown to the student
    file: str            # the student file, and the class and config it trains
    cls: str
    config_class: str
    config: dict
    task: str            # "maze" or "corridor"
    networks: tuple      # trained networks sent back and measured
    steps: int
    points: float
    metric: str          # the measurement's name, shown with the threshold
    direction: str       # "max": the value must stay at most the threshold; "min": at least
    probe: str = "learn"  # the child's probe (probes.py)
    unit: str = "steps"   # what `steps` counts
    seconds: int = 120    # the child's wall-clock and CPU limit, at least
    graded: tuple = ()    # the student functions an exception is attributed to (default: the class's)

    @property
    def files(self) -> list[str]:
        """The student files the check imports (iql.py imports awr.py; 11e fine-tunes the student's IQL)."""
        return {"iql": ["iql", "awr"], "finetune": ["finetune", "iql", "awr"]}.get(self.file, [self.file])

    @property
    def functions(self) -> tuple[str, ...]:
        return self.graded or tuple(f"{self.file}.py:{self.cls}.{method}" for method in ("__init__", "update"))


MAZE_PRESET = load_preset(DEFAULT_DATASET)  # the dataset's hyperparameters (preset.json), as the CLI uses them
CHECKS = {
    "4a": LearningCheck("4a", "filtered BC fits the actions of the top episodes on held-out data", "filtered_bc",
                        "FilteredBC", "FilteredBCConfig", {**MAZE_PRESET.get("filtered_bc", {}), "top_percent": 10.0},
                        "maze", ("policy",), 1500, 5, "mean squared action error on held-out top episodes", "max"),
    "4b": LearningCheck("4b", "AWR's value fits the Monte-Carlo returns of held-out data", "awr", "AWR", "AWRConfig",
                        MAZE_PRESET.get("awr", {}), "maze", ("policy", "value"), 3000, 5,
                        "mean squared error of V to held-out returns", "max"),
    # The corridor is small and its walks short: the maze's IQL settings with a faster target and step size.
    "4c": LearningCheck("4c", "IQL's value learns the distance around a wall from short random walks", "iql", "IQL",
                        "IQLConfig", {**MAZE_PRESET.get("iql", {}), "tau": 0.05, "lr": 1e-3},
                        "corridor", ("policy", "value", "q"), 1500, 5,
                        "rank correlation of V with minus the distance along the corridor (the lower of whole "
                        "corridor and far arm)", "min"),
    # FQE of each hidden candidate with the kit's ranking settings (those of the public stand-in too)
    "10d": LearningCheck("10d", "your FQE ranks policies it has never seen by their true returns", "fqe", "FQE",
                         "FQEConfig", RANKING_FQE_CONFIG, "candidates", ("q",), RANKING_FQE_STEPS, 5,
                         "rank correlation of your FQE's estimates with the true discounted returns", "min"),
    # the shipped offline IQL's own settings; the steps are the grader's environment's, served and counted
    "11e": LearningCheck("11e", "fine-tuning online lifts offline IQL across the gap to the goal", "finetune", "IQL",
                         "IQLConfig", online.checkpoint_config()["config"], "finetune", ("policy",), online.ENV_STEPS,
                         4, f"success rate from the start over {online.EPISODES} of the grader's episodes", "min",
                         probe="finetune_learn", unit="environment steps", seconds=300,
                         graded=("finetune.py:online_count", "finetune.py:mixed_batch",
                                 "finetune.py:exploration_action", "finetune.py:buffer_transition",
                                 "iql.py:IQL.__init__", "iql.py:IQL.update")),
}


# ------------------------------------------------------------------------------------------ the tasks
def maze_split():
    """The embedded maze dataset without its held-out episodes, and the held-out episodes."""
    from offrl.data import episode_ids, load_transitions

    data = load_transitions(DEFAULT_DATASET, cache=False)  # no file another process could have written
    ids = episode_ids(data.episode_ends)
    n_episodes = int(ids[-1]) + 1
    rng = np.random.default_rng(HOLDOUT_SEED)
    held = np.zeros(n_episodes, bool)
    held[rng.choice(n_episodes, int(n_episodes * HOLDOUT_FRACTION), replace=False)] = True
    return data.select(~held[ids]), data.select(held[ids])


CORRIDOR_STEP, CORRIDOR_GOAL, CORRIDOR_RADIUS = 0.5, np.array([0.5, 0.5]), 0.3


def corridor_free(points: np.ndarray) -> np.ndarray:
    """The U: [0, 3]^2 less the wall (1, 2) x [0, 2); the arms are x < 1 (the goal's) and x > 2."""
    x, y = points[..., 0], points[..., 1]
    return (x >= 0) & (x <= 3) & (y >= 0) & (y <= 3) & ~((x > 1) & (x < 2) & (y < 2))


def corridor_transitions(episodes: int = 2000, length: int = 10, seed: int = 5):
    """Random walks of `length` moves of at most 0.5 per axis from uniform free starts; a move into the
    wall stays put; reward -1 per move, 0 and a terminal within 0.3 of the goal; timeouts otherwise."""
    from offrl.data import Transitions

    rng = np.random.default_rng(seed)
    rows: dict[str, list] = {name: [] for name in TRANSITION_FIELDS}
    for _ in range(episodes):
        state = rng.uniform(0, 3, 2)
        while not corridor_free(state) or np.linalg.norm(state - CORRIDOR_GOAL) <= CORRIDOR_RADIUS:
            state = rng.uniform(0, 3, 2)
        for step in range(length):
            action = rng.uniform(-1, 1, 2)
            next_state = state + CORRIDOR_STEP * action
            if not corridor_free(next_state):
                next_state = state
            done = bool(np.linalg.norm(next_state - CORRIDOR_GOAL) <= CORRIDOR_RADIUS)
            for name, value in zip(TRANSITION_FIELDS, (state, action, 0.0 if done else -1.0, next_state, done,
                                                       step == length - 1 and not done)):
                rows[name].append(value)
            state = next_state
            if done:
                break
    dtypes = {"terminals": bool, "timeouts": bool}
    return Transitions(**{name: np.asarray(column, dtypes.get(name, np.float32)) for name, column in rows.items()})


def corridor_probe() -> tuple[np.ndarray, np.ndarray, slice]:
    """Points along the centre line, their distance to the goal along it, and the far arm's slice."""
    up = np.linspace(0.5, 2.5, 9)
    points = np.array([(0.5, y) for y in up] + [(x, 2.5) for x in up[1:]] + [(2.5, y) for y in up[::-1][1:]])
    along = np.r_[up - 0.5, 2 + up[1:] - 0.5, 4 + (2.5 - up[::-1][1:])]
    return points, along, slice(2 * len(up) - 1, None)


_CANDIDATES_LOCK = threading.Lock()
_candidates: tuple[dict, dict] | None = None


def candidate_inputs() -> tuple[dict, dict]:
    """10d's inputs, made once on first use (only a course that grades 10d pays for them)."""
    global _candidates
    with _CANDIDATES_LOCK:
        if _candidates is None:
            _candidates = _make_candidate_inputs(learning_inputs()[0])
        return _candidates


def prepare(part_ids) -> None:
    """The inputs of these learning checks, made before grading threads start."""
    learning_inputs()
    if "10d" in part_ids:
        candidate_inputs()
    if "11e" in part_ids:
        online.finetune_inputs()


def _make_candidate_inputs(folder: Path) -> tuple[dict, dict]:
    """The hidden candidates for 10d: the child's task (the routes' training split, the candidates' policy
    files under anonymous names in a fixed shuffled order) and the trusted side's probe (their true returns,
    their policies and the task's start states)."""
    from autograder import probes
    from offrl import impl
    from offrl.data import Normalizer, kit_root, load_metadata, load_transitions, split_validation
    from offrl.networks import GaussianPolicy
    from offrl.offline_eval import initial_observations

    listing = json.loads((HIDDEN_CANDIDATES / "candidates.json").read_text())
    training = split_validation(load_transitions(listing["dataset"], cache=False))[0]  # no cache: as maze_split
    norm = Normalizer.from_json(listing["normalizer"])
    obs_dim, act_dim = training.observations.shape[1], training.actions.shape[1]
    path = folder / "candidates.npz"
    np.savez(path, **{name: getattr(training, name) for name in TRANSITION_FIELDS})
    order = np.random.default_rng(CANDIDATE_ORDER_SEED).permutation(len(listing["candidates"]))
    sizes = {(candidate["hidden"], candidate["layers"]) for candidate in listing["candidates"]}
    assert len(sizes) == 1, "the hidden candidates share one network size"
    (size,) = sizes
    policies, files = [], []
    for i, index in enumerate(order):
        weights = torch.load(HIDDEN_CANDIDATES / f"{listing['candidates'][index]['name']}.pt",
                             weights_only=True)["policy"]
        policy = GaussianPolicy(obs_dim, act_dim, *size)
        policy.load_state_dict(weights)
        policies.append(policy.eval().requires_grad_(False))
        files.append(folder / f"policy{i}.pt")
        torch.save(weights, files[-1])
    for file in [path, *files]:
        os.chmod(file, 0o644)
    task = {"data_file": str(path), "mean": norm.mean.tolist(), "std": norm.std.tolist(), "obs_dim": obs_dim,
            "act_dim": act_dim, "policies": [str(f) for f in files], "policy_size": list(size)}
    held = split_validation(load_transitions(listing["dataset"], cache=False))[1]
    pick = np.random.default_rng(FQE_PAIRS_SEED).choice(len(held.rewards), FQE_PAIRS, replace=False)
    pairs = (torch.as_tensor(norm.apply(held).observations[pick]), torch.as_tensor(held.actions[pick]))
    trusted = {"targets": np.array([listing["candidates"][i]["discounted_return"] for i in order]),
               "policies": policies, "states": initial_observations(load_metadata(listing["dataset"])),
               "pairs": pairs}
    reference = impl.load(kit_root() / "solutions").module("fqe")  # the child's training run, done here
    answer = probes.learn(SimpleNamespace(fqe=reference), _case(CHECKS["10d"], task, LEARNING_SEED))
    trusted["reference_q"] = q_on_pairs(_fqe_networks(CHECKS["10d"], task, answer["networks"]["q"], LEARNING_SEED,
                                                      len(policies)), pairs)
    return task, trusted


@lru_cache(maxsize=1)
def learning_inputs() -> tuple[Path, dict]:
    """The files the children read (training data only) and, per check, the trusted side's probe."""
    from offrl import impl
    from offrl.data import Normalizer, episode_ids, kit_root

    folder = Path(tempfile.mkdtemp(prefix="offrl-grader-data-"))
    atexit.register(shutil.rmtree, folder, True)
    os.chmod(folder, 0o755)
    reference = impl.load(kit_root() / "solutions")
    train, held = maze_split()
    corridor = corridor_transitions()
    tasks = {}
    for task, data in (("maze", train), ("corridor", corridor)):
        path = folder / f"{task}.npz"
        np.savez(path, **{name: getattr(data, name) for name in TRANSITION_FIELDS})
        os.chmod(path, 0o644)
        norm = Normalizer.fit(data.observations)
        tasks[task] = {"data_file": str(path), "mean": norm.mean.tolist(), "std": norm.std.tolist(),
                        "obs_dim": data.observations.shape[1], "act_dim": data.actions.shape[1]}
    rng = np.random.default_rng(HOLDOUT_SEED + 1)
    cutoff = np.sort(reference.filtered_bc.trajectory_returns(train.rewards, train.episode_ends))[::-1]
    cutoff = cutoff[max(1, math.ceil(len(cutoff) * CHECKS["4a"].config["top_percent"] / 100)) - 1]
    held_returns = reference.filtered_bc.trajectory_returns(held.rewards, held.episode_ends)
    top = held.select(held_returns[episode_ids(held.episode_ends)] >= cutoff)
    pick = rng.choice(len(top), min(PROBE_STATES, len(top)), replace=False)
    gamma = reference.awr.AWRConfig(**CHECKS["4b"].config).gamma
    returns = reference.awr.discounted_returns_to_go(held.rewards, held.episode_ends, gamma)
    pick_all = rng.choice(len(held), PROBE_STATES, replace=False)
    points, along, far = corridor_probe()
    trusted = {"4a": {"states": top.observations[pick], "targets": top.actions[pick]},
               "4b": {"states": held.observations[pick_all], "targets": returns[pick_all]},
               "4c": {"states": points.astype(np.float32), "targets": -along, "far": far}}
    return folder, {"tasks": tasks, "trusted": trusted}


def learning_case(part_id: str, seed: int = LEARNING_SEED) -> dict:
    """What the child gets: the training file, the normalization, the class, config, steps and seed."""
    check = CHECKS[part_id]
    if check.task == "candidates":
        task = candidate_inputs()[0]
    elif check.task == "finetune":
        task = online.finetune_inputs()[0]
    else:
        task = learning_inputs()[1]["tasks"][check.task]
    return _case(check, task, seed)


def input_folders(part_id: str) -> list[Path]:
    """The folders of the files the check's child reads (bound read-only into its sandbox)."""
    folders = [learning_inputs()[0]]
    return folders + [online.finetune_inputs()[1]["folder"]] if CHECKS[part_id].task == "finetune" else folders


def env_server(part_id: str, seed: int = LEARNING_SEED) -> online.EnvServer | None:
    """The environment the grader serves to the check's child, or None (only 11e's child has one)."""
    return online.server(seed) if CHECKS[part_id].task == "finetune" else None


def _case(check: LearningCheck, task: dict, seed: int) -> dict:
    return {**task, "file": check.file, "class": check.cls, "config_class": check.config_class,
            "config": check.config, "steps": check.steps, "seed": seed, "networks": list(check.networks)}


def thresholds() -> dict:
    return json.loads(THRESHOLDS.read_text())


# --------------------------------------------------------------------------------------- measuring
def load_network(name: str, plain, start: torch.nn.Module) -> torch.nn.Module:
    """A copy of `start` (the kit's network `name`) with the child's parameters, checked key by key;
    AnswerError otherwise."""
    wrong = AnswerError(f"the trained {NETWORK_LABELS[name]} is not the kit's network of the configured size")
    expected = start.state_dict()
    if not isinstance(plain, dict) or set(plain) != set(expected):
        raise wrong
    state = {}
    for key, like in expected.items():
        desc = plain[key]
        if not isinstance(desc, dict) or shape_of(desc) != list(like.shape):
            raise wrong
        flat = values(desc)
        if flat.size != like.numel():
            raise wrong
        if not np.all(np.isfinite(flat)):
            raise AnswerError(f"the trained {NETWORK_LABELS[name]} has NaN or infinite weights")
        state[key] = torch.tensor(flat, dtype=torch.float32).reshape(like.shape)
    net = copy.deepcopy(start)
    net.load_state_dict(state)
    return net


def moved(net: torch.nn.Module, start: torch.nn.Module) -> bool:
    """The parameters changed by more than a thousandth of their size since the start."""
    now = torch.cat([param.detach().reshape(-1) for param in net.parameters()])
    before = torch.cat([param.detach().reshape(-1) for param in start.parameters()])
    return bool((now - before).norm() > 1e-3 * before.norm())


def measure(part_id: str, answer, seed: int = LEARNING_SEED, record: dict | None = None) -> float:
    """The check's metric of the child's trained networks, computed here; AnswerError when not measurable
    (10d: or when a condition fails). With `record` (the calibration's), 10d's conditions' values go there
    instead of being judged."""
    check = CHECKS[part_id]
    case = learning_case(part_id, seed)
    networks = answer.get("networks") if isinstance(answer, dict) else None
    if not isinstance(networks, dict):
        raise AnswerError("no trained networks came back")
    if part_id == "10d":
        return measure_fqe(check, case, networks.get("q"), seed, record)
    if part_id == "11e":
        start = online.finetune_inputs()[1]["start_policy"]
        policy = load_network("policy", networks.get("policy"), start)
        if not moved(policy, start):
            raise AnswerError("the policy never changed from the checkpoint's: fine-tuning did not update it")
        return online.success_rate(policy)
    hidden, layers = check.config.get("hidden", 256), check.config.get("layers", 2)
    start = initial_networks(seed, case["obs_dim"], case["act_dim"], hidden, layers, list(check.networks))
    trained = {name: load_network(name, networks.get(name), start[name]) for name in check.networks}
    for name in check.networks:
        if not moved(trained[name], start[name]):
            raise AnswerError(f"the {NETWORK_LABELS[name]} never changed from its initial weights: "
                              "the algorithm did not update it")
    probe = learning_inputs()[1]["trusted"][part_id]
    mean, std = np.asarray(case["mean"], np.float32), np.asarray(case["std"], np.float32)
    states = torch.as_tensor((np.asarray(probe["states"], np.float32) - mean) / std)
    with torch.no_grad():
        if part_id == "4a":
            actions = trained["policy"].act(states, deterministic=True).double().numpy()
            return float(np.mean((actions - probe["targets"]) ** 2))
        v = trained["value"](states).double().numpy()
    if part_id == "4b":
        return float(np.mean((v - probe["targets"]) ** 2))
    far = probe["far"]
    return min(spearman(v, probe["targets"]), spearman(v[far], probe["targets"][far]))


def _fqe_networks(check: LearningCheck, case: dict, answers, seed: int, count: int) -> list[torch.nn.Module]:
    """The child's Q networks, one per policy, each the kit's network and moved from the shared start."""
    if not isinstance(answers, list) or len(answers) != count:
        raise AnswerError("not one trained Q network per policy came back")
    start = initial_networks(seed, case["obs_dim"], case["act_dim"], check.config["hidden"],
                             check.config.get("layers", 2), ["fqe_q"])["fqe_q"]
    networks = [load_network("q", plain, start) for plain in answers]
    if not all(moved(q, start) for q in networks):
        raise AnswerError("a Q network never changed from its initial weights: FQE did not update it")
    return networks


def agreement(q: np.ndarray, reference: np.ndarray) -> float:
    """Mean over policies (rows) of the correlation over pairs (columns) of each row less the mean row, with
    the same of `reference`'s; a row without spread, or values that are not finite, agree with nothing (0)."""
    if not np.all(np.isfinite(q)):
        return 0.0
    own, theirs = q - q.mean(0), reference - reference.mean(0)
    scores = []
    for row, reference_row in zip(own, theirs):
        spread = row.std() * reference_row.std()
        scores.append(float(np.mean((row - row.mean()) * (reference_row - reference_row.mean())) / spread)
                      if spread > 1e-9 else 0.0)
    return float(np.mean(scores))


def q_on_pairs(networks: list[torch.nn.Module], pairs) -> np.ndarray:
    with torch.no_grad():
        return np.stack([q(*pairs).double().numpy() for q in networks])


def measure_fqe(check: LearningCheck, case: dict, answers, seed: int, record: dict | None = None) -> float:
    """10d: the Spearman correlation of the estimates (computed here) with the true returns, once every Q
    came back as the kit's network and moved from its start, its estimates lie near the true returns and its
    values agree with the reference FQE's (the limits of thresholds.json's "conditions"; with `record`,
    the values go there unjudged)."""
    probe = candidate_inputs()[1]
    networks = _fqe_networks(check, case, answers, seed, len(probe["policies"]))
    mean, std = np.asarray(case["mean"], np.float32), np.asarray(case["std"], np.float32)
    initial = torch.as_tensor((np.asarray(probe["states"], np.float32) - mean) / std)
    with torch.no_grad():
        estimates = [float(q(initial, policy.act(initial)).mean()) for q, policy in zip(networks, probe["policies"])]
    measured = {"error": float(np.mean(np.abs(np.asarray(estimates) - probe["targets"]))),
                "agreement": agreement(q_on_pairs(networks, probe["pairs"]), probe["reference_q"])}
    if record is not None:
        record.update(measured)
        return spearman(estimates, probe["targets"])
    limits = thresholds()["10d"]["conditions"]
    for name, (what, direction) in FQE_CONDITIONS.items():
        if not within(measured[name], limits[name]["limit"], direction):
            bound = "more than" if direction == "max" else "less than"
            raise AnswerError(f"your FQE's {what} is about {one_digit(measured[name])}, {bound} "
                              f"{limits[name]['limit']:.3g} (the reference: {min(limits[name]['reference']):.3g} to "
                              f"{max(limits[name]['reference']):.3g})")
    return spearman(estimates, probe["targets"])


def trivial_conditions() -> dict[str, float]:
    """What a learner without FQE reaches on 10d's conditions: a constant at the returns' median, one number
    per policy (no agreement)."""
    targets = candidate_inputs()[1]["targets"]
    return {"error": float(np.mean(np.abs(targets - np.median(targets)))), "agreement": 0.0}


def trivial_value(part_id: str) -> float:
    """What a learner without the algorithm reaches, by trusted code: the best constant action (4a), the best
    constant V (4b), V = minus the straight-line distance to the goal, which ignores the wall (4c)."""
    if part_id == "11e":
        return online.success_rate(online.finetune_inputs()[1]["start_policy"])
    probe = candidate_inputs()[1] if part_id == "10d" else learning_inputs()[1]["trusted"][part_id]
    targets = np.asarray(probe["targets"], np.float64)
    if part_id == "10d":
        return spearman(np.zeros_like(targets), targets)
    if part_id == "4a":
        return float(np.mean((targets - targets.mean(0)) ** 2))
    if part_id == "4b":
        return float(np.var(targets))
    v = -np.linalg.norm(np.asarray(probe["states"], np.float64) - CORRIDOR_GOAL, axis=1)
    far = probe["far"]
    return min(spearman(v, targets), spearman(v[far], targets[far]))


TRIVIAL = {"4a": "the best constant action", "4b": "the best constant V",
           "4c": "V = minus the straight-line distance, which ignores the wall",
           "10d": "one estimate for every policy", "11e": "the offline checkpoint, not fine-tuned"}


def within(value: float, bound: float, direction: str) -> bool:
    """`value` on the right side of `bound`: at most it for a "max" metric, at least it for a "min" one."""
    return value <= bound if direction == "max" else value >= bound


def passes(part_id: str, value: float, limit: dict) -> bool:
    return within(value, limit["threshold"], CHECKS[part_id].direction)


def verdict(part_id: str, value: float, limit: dict) -> str:
    """The feedback line: the measured value to one significant digit, the threshold, the reference."""
    check = CHECKS[part_id]
    bound = "at most" if check.direction == "max" else "at least"
    reference = limit["reference"]
    return (f"{'passed' if passes(part_id, value, limit) else 'failed'}: {check.metric} after {check.steps} "
            f"{check.unit} is about {one_digit(value)}, needs {bound} {limit['threshold']:.3g} (the reference: "
            f"{min(reference):.3g} to {max(reference):.3g} over {len(reference)} seeds; {TRIVIAL[part_id]}: "
            f"{limit['trivial']:.3g})")

"""The hidden tests: which cases each part is probed on, how answers are compared, and the points.

Cases come from a fixed grading seed, one generator per part (so a case added to one part changes no other
part's inputs), and every grading of the same files gives the same score. Student answers are compared
with the reference's answers to the same probe on the same case; for IQL.update also with the answers of
known wrong variants (the reference with one convention of the handout changed), computed here, never in
the child. Feedback says what was checked, how many cases matched, which steps of an update differ and
which convention a known variant breaks, in fixed words: never the inputs or the expected values.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Iterable

import numpy as np

GRADING_SEED = 7_246_113
Compare = Callable[[dict, dict], "str | None"]  # (student result, reference result) -> None or what differs


@dataclass
class Check:
    name: str                 # what is checked, shown to the student
    points: float
    cases: list[dict]
    compare: Compare
    variants: tuple[str, ...] = ()  # known wrong variants whose answers the grader computes to name them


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
        return sum(check.points for check in self.checks)


# ------------------------------------------------------------------------------------------ compare
def values(desc) -> np.ndarray:
    """The flat values of a description: a list of plain numbers, or ValueError."""
    flat = desc.get("values")
    if not isinstance(flat, list) or not all(type(number) in (int, float) for number in flat):
        raise ValueError("values are not a flat list of numbers")
    return np.asarray(flat, dtype=np.float64)


def shape_of(desc) -> list[int] | None:
    shape = desc.get("shape")
    if not isinstance(shape, list) or len(shape) > 8 or not all(type(size) is int and 0 <= size for size in shape):
        return None
    return shape


def one_digit(value: float) -> str:
    """A number with one significant digit: all that feedback reveals of a value the student's code set."""
    return f"{float(f'{value:.1g}'):g}"


NOT_FINITE = "values are NaN or infinite where the reference's are finite"


def value_difference(student: np.ndarray, reference: np.ndarray, rtol: float, atol: float,
                     not_finite: str = NOT_FINITE) -> str | None:
    """None where the values are close (np.allclose), else `not_finite` when the student's are not all finite,
    else one digit of the largest difference."""
    if np.allclose(student, reference, rtol=rtol, atol=atol, equal_nan=False):
        return None
    if not np.all(np.isfinite(student)):
        return not_finite
    return f"values differ (largest difference about {one_digit(float(np.max(np.abs(student - reference))))})"


KIND_NAMES = {"tensor": "torch tensor", "array": "numpy array", "number": "number"}


def _kind_reason(student, reference: dict, need: tuple[str, ...]) -> str | None:
    """Why the student's description is not of a kind the reference's can be compared with."""
    if not isinstance(student, dict) or "kind" not in student:
        return "nothing comparable was returned" if student is None else "an unexpected answer"
    kind = student.get("kind")
    if kind not in ("tensor", "array", "number"):
        return f"returned something that is not a {' or '.join(KIND_NAMES[name] for name in need)}"
    if "tensor" in need and kind != "tensor" and reference.get("kind") == "tensor":
        return f"returned a {KIND_NAMES[kind]}, expected a torch tensor"
    return None


def _shape_reason(student: dict, reference: dict, scalar: bool) -> str | None:
    """Why the student's shape is not the reference's (with `scalar`: not a single value)."""
    student_shape, reference_shape = shape_of(student), list(reference["shape"])
    if student_shape is None:
        return "the answer could not be read"
    if scalar:
        return "returned several values, expected a scalar" if int(np.prod(student_shape)) != 1 else None
    if len(student_shape) != len(reference_shape):
        return "returned the wrong number of dimensions"
    if student_shape != reference_shape:
        return "returned the wrong shape"
    return None


def same_values(student, reference, rtol=1e-4, atol=1e-5, need=("tensor",), scalar=False) -> str | None:
    """None if the student's description matches the reference's, else a reason from a fixed vocabulary
    (no shapes, types or values the student's code chose, except one digit of the largest difference)."""
    if reference is None:
        return None if student is None else "a gradient where none should be"
    why = _kind_reason(student, reference, need) or _shape_reason(student, reference, scalar)
    if why:
        return why
    student_values, reference_values = values(student), values(reference)
    if student_values.shape != reference_values.shape:
        return "returned the wrong number of values"
    return value_difference(student_values, reference_values, rtol, atol)


def first_reason(reasons: Iterable[str | None]) -> str | None:
    """The first reason given (the rest are not computed), or None."""
    return next((why for why in reasons if why), None)


def _same_number(student, reference: float | bool, where: str, rtol: float, atol: float) -> str | None:
    if isinstance(reference, bool):
        return None if student is reference else f"{where}: differs from the reference"
    if not isinstance(student, (int, float)) or isinstance(student, bool) or \
            not math.isclose(float(student), float(reference), rel_tol=max(rtol, 1e-9), abs_tol=atol):
        return f"{where}: differs from the reference"
    return None


def compare_keys(*keys, scalar_out=False, rtol=1e-4, atol=1e-5, need=("tensor",)) -> Compare:
    """Compare the listed result keys with the reference's, recursively through lists and dicts."""
    def compare_any(student, reference, where: str) -> str | None:
        if isinstance(reference, dict) and "kind" in reference or reference is None:
            why = same_values(student, reference, rtol, atol, need, scalar=scalar_out and where == "out")
            return None if why is None else (why if where == "out" else f"{where}: {why}")
        if isinstance(reference, dict):
            if not isinstance(student, dict):
                return f"{where}: missing"
            return first_reason(compare_any(student.get(key), item, f"{where}.{key}" if where != "metrics" else key)
                                for key, item in reference.items())
        if isinstance(reference, list):
            if not isinstance(student, list) or len(student) != len(reference):
                return f"{where}: a different number of entries"
            return first_reason(compare_any(student_item, reference_item, f"{where}[{i}]")
                                for i, (student_item, reference_item) in enumerate(zip(student, reference)))
        return _same_number(student, reference, where, rtol, atol)

    def compare(student: dict, reference: dict) -> str | None:
        return first_reason(compare_any(student.get(key), reference.get(key), key) for key in keys)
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
    n_steps = int(lengths.sum())
    ends = np.zeros(n_steps, bool)
    ends[np.cumsum(lengths) - 1] = True
    rewards = rng.integers(-3, 4, n_steps).astype(float) if integer_rewards else rng.normal(size=n_steps)
    terminals = ends & (rng.random(n_steps) < terminal_fraction)
    return rewards, ends, terminals


def dataset_case(rng, n_episodes, top_percent, integer_rewards=True, max_len=6):
    rewards, ends, terminals = episodes(rng, n_episodes, max_len, integer_rewards)
    n_steps = len(rewards)
    return {"rewards": rewards.tolist(), "ends": ends.tolist(), "terminals": terminals.tolist(),
            "observations": rng.normal(size=(n_steps, 3)).round(3).tolist(),
            "actions": rng.uniform(-1, 1, size=(n_steps, 2)).round(3).tolist(), "top_percent": top_percent}


def ties_case(rng, n_episodes, top_percent):
    """Episodes of one or two steps whose returns tie across the cut: the k-th best and the best left out
    have the same return, so only the tie rule (the earlier episode wins) decides which is kept."""
    case = dataset_case(rng, n_episodes, top_percent, integer_rewards=True, max_len=2)
    rewards, ends = np.asarray(case["rewards"]), np.asarray(case["ends"], bool)
    starts = np.concatenate([[0], np.flatnonzero(ends)[:-1] + 1])
    returns = np.add.reduceat(rewards, starts)
    k = max(1, math.ceil(len(returns) * top_percent / 100))
    order = np.argsort(-returns, kind="stable")
    rewards[starts[order[k]]] += returns[order[k - 1]] - returns[order[k]]
    return {**case, "rewards": rewards.tolist()}


def policy_case(rng, batch):
    return {"seed": int(rng.integers(1 << 30)), "obs_dim": 3, "act_dim": 2,
            "log_std": rng.uniform(-1, 0.5, 2).tolist(), "obs": rng.normal(size=(batch, 3)).tolist(),
            "act": rng.uniform(-1, 1, size=(batch, 2)).tolist()}


def batch(rng, size=48, obs_dim=4, act_dim=2):
    return {"observations": rng.normal(size=(size, obs_dim)).tolist(),
            "actions": rng.uniform(-1, 1, size=(size, act_dim)).tolist(),
            "rewards": rng.choice([-1.0, 0.0], size, p=[0.85, 0.15]).tolist(),
            "next_observations": rng.normal(size=(size, obs_dim)).tolist(),
            "terminals": (rng.random(size) < 0.15).astype(float).tolist()}


def iql_case(rng, steps, **config):
    return {"seed": int(rng.integers(1 << 30)), "obs_dim": 4, "act_dim": 2,
            "config": {"hidden": 32, "expectile": 0.8, "temperature": 0.5, "tau": 0.05, **config},
            "batches": [batch(rng) for _ in range(steps)], "stride": 3}


def sampler_case(rng, steps, n_episodes=16, unlike_targets=True, **config):
    """Updates on batches that IQL.sampler draws from a small dataset of short episodes ending in a mix of
    terminals and timeouts (at least two of each), from target critics unlike the online ones (or, without
    `unlike_targets`, equal to them)."""
    lengths = rng.integers(1, 5, n_episodes)
    n_steps = int(lengths.sum())
    ends = np.zeros(n_steps, bool)
    ends[np.cumsum(lengths) - 1] = True
    terminals = ends & (rng.random(n_steps) < 0.5)
    last = np.flatnonzero(ends)
    terminals[last[:2]], terminals[last[2:4]] = True, False
    dataset = {"rewards": np.where(terminals, 0.0, -1.0).tolist(), "ends": ends.tolist(),
               "terminals": terminals.tolist(), "observations": rng.normal(size=(n_steps, 4)).tolist(),
               "actions": rng.uniform(-1, 1, size=(n_steps, 2)).tolist()}
    seed, target_seed = int(rng.integers(1 << 30)), int(rng.integers(1 << 30))
    return {"seed": seed, **({"target_seed": target_seed} if unlike_targets else {}), "obs_dim": 4, "act_dim": 2,
            "config": {"hidden": 32, "expectile": 0.8, "temperature": 0.5, "tau": 0.05, "batch_size": 48, **config},
            "dataset": dataset, "sampler_seed": int(rng.integers(1 << 30)), "steps": steps, "stride": 3}


# ------------------------------------------------------------------------------ part 3f, step by step
# An update's steps leave their marks on separate answers: the V step on V's parameters and value_loss, the
# policy step on the policy's and policy_loss, the Q step on the Q networks' and q_loss, the soft update on
# the target critics (judged from the submission's own Q networks: target = (1 - tau) target + tau Q).
STEP_NAMES = ("V step", "policy step", "Q step", "soft update")
STEP_ANSWERS = {"V step": ("value", "value_loss"), "policy step": ("policy", "policy_loss"), "Q step": ("q", "q_loss"),
                "soft update": ("q_target", None)}
ORDINALS = ("1st", "2nd", "3rd", "4th", "5th", "6th", "7th", "8th", "9th")

CRITICS = "section 0, conventions: the target critics, min(Q1', Q2')(s, a), for V's target and for the advantage"
ORDER = "section 0, conventions: V step, policy step with the new V, Q step with the new V(s'), soft update"
TIMEOUTS = "timeouts are not terminals (section 0, Data)"


@dataclass(frozen=True)
class Convention:
    """How the grader's own IQL.update (`variant_update`) computes an update: by default the handout's
    conventions; a known wrong variant is that update with one of them changed, and `feedback` what is said of
    an answer that matches it (the convention and where the handout states it, in fixed words)."""
    feedback: str = ""
    online_v_target: bool = False        # V regresses on min(Q1, Q2) of the online critics, not the targets
    online_advantage: bool = False       # the advantage takes the online critics, not the targets
    advantage_v_before: bool = False     # the advantage takes V from before the V step, not the new V
    order: tuple[str, ...] = STEP_NAMES  # the update's steps (STEP_NAMES), in the order they are taken
    q_loss_scale: float = 1.0            # 0.5: the mean of the two critics' errors instead of their sum
    timeouts_as_terminals: bool = False  # the sampler's batches mark timeouts as terminals


HANDOUT = Convention()  # no convention changed: it must reproduce the reference's own answers
VARIANTS = {
    "online": Convention(f"it matches an update that uses the online critics for V's target and the advantage "
                         f"({CRITICS})", online_v_target=True, online_advantage=True),
    "online_v": Convention(f"it matches an update whose V regresses on the online critics ({CRITICS})",
                           online_v_target=True),
    "online_adv": Convention(f"it matches an update whose advantage uses the online critics ({CRITICS})",
                             online_advantage=True),
    "stale_v": Convention("it matches an update whose advantage uses V from before the V step (section 0, "
                          "conventions: the policy step uses the new V)", advantage_v_before=True),
    "q_first": Convention(f"it matches an update that takes the Q step before the V step ({ORDER})",
                          order=("Q step", "V step", "policy step", "soft update")),
    "soft_first": Convention(f"it matches an update that soft-updates the target critics before the Q step ({ORDER})",
                             order=("V step", "policy step", "soft update", "Q step")),
    "corl": Convention("it matches an update whose Q loss is the mean of the two critics' errors (section 3, L_Q: "
                       "the sum of the two critics' mean squared errors)", q_loss_scale=0.5),
    "timeouts": Convention(f"it matches an update on batches where timeouts are terminals: {TIMEOUTS}",
                           timeouts_as_terminals=True),
}
SAMPLED_TIMEOUTS = f"the batches from IQL.sampler mark timeouts as terminals: {TIMEOUTS}"
OTHER_ROWS = "the batch from IQL.sampler holds other transitions than the given sampler's"


def _join(names: list[str]) -> str:
    return names[0] if len(names) == 1 else f"{', '.join(names[:-1])} and {names[-1]}"


def _loss(metrics, key: str) -> float:
    value = metrics.get(key) if isinstance(metrics, dict) else None
    if type(value) not in (int, float):
        raise ValueError("a loss that is not a number")
    return float(value)


def _soft_update_reason(student_update: dict, previous_target: np.ndarray, tau: float, rtol: float,
                        atol: float) -> str | None:
    """Why the target critics after an update are not (1 - tau) previous + tau Q of the submission's own Q."""
    target, q = values(student_update["q_target"]), values(student_update["q"])
    if not len(target) == len(q) == len(previous_target):
        return "returned the wrong number of values"
    return value_difference(target, (1 - tau) * previous_target + tau * q, rtol, atol,
                            not_finite="values are NaN or infinite")


def _step_reason(step: str, student_update: dict, reference_update: dict, previous_target: np.ndarray | None,
                 tau: float, rtol: float, atol: float, conditional: bool = True) -> str | None:
    """Why one step of one update differs (None: it matches). With `conditional`, the soft update is judged
    from the submission's own Q networks and previous target critics, so that it stands apart from the Q step."""
    network, loss = STEP_ANSWERS[step]
    if step == "soft update" and conditional:
        why = _soft_update_reason(student_update, previous_target, tau, rtol, atol)
    else:
        why = same_values(student_update.get(network), reference_update[network], rtol, atol)
    if why:
        return f"its parameters: {why}"
    if loss and not math.isclose(_loss(student_update.get("metrics"), loss), _loss(reference_update["metrics"], loss),
                                 rel_tol=rtol, abs_tol=1e-5):
        return "the loss it returns differs from the reference's"
    return None


def _batch_reason(student_update: dict, reference_update: dict) -> str | None:
    """The batch an update trained on, where IQL.sampler drew it: the same transitions as the given sampler's."""
    if "batch" not in reference_update:
        return None
    student_batch, reference_batch = student_update.get("batch"), reference_update["batch"]
    if not isinstance(student_batch, dict):
        raise ValueError("no batch")
    if same_values(student_batch.get("observations"), reference_batch["observations"], rtol=0, atol=1e-6,
                   need=("tensor", "array")):
        return OTHER_ROWS
    if same_values(student_batch.get("terminals"), reference_batch["terminals"], rtol=0, atol=1e-6,
                   need=("tensor", "array")):
        return "the batch from IQL.sampler has other terminals than the given sampler's"
    return None


def _same_answer(student: dict, variant: dict, steps, rtol: float, atol: float) -> bool:
    """Whether the submission's answer is `variant`'s in every listed step of every update."""
    try:
        student_updates, variant_updates = student["updates"], variant["updates"]
        if not isinstance(student_updates, list) or len(student_updates) != len(variant_updates):
            return False
        for student_update, variant_update in zip(student_updates, variant_updates):
            if _batch_reason(student_update, variant_update) or any(
                    _step_reason(step, student_update, variant_update, None, 0.0, rtol, atol, conditional=False)
                    for step in steps):
                return False
        return True
    except Exception:  # noqa: BLE001 - an answer that cannot be read matches nothing
        return False


def _update_feedback(batch: str | None, reasons: dict[str, str | None]) -> list[str]:
    """What differs in one update: the batch, and which of the shown steps match and which differ."""
    good = [step for step, why in reasons.items() if not why]
    bad = [step for step, why in reasons.items() if why]
    pieces = [batch] if batch else []
    if bad and batch != OTHER_ROWS:  # on other transitions every step differs: no use saying so
        head = f"your {_join(good)} match{'es' if len(good) == 1 else ''}, the " if good else "your "
        pieces.append(f"{head}{_join(bad)} differ{'s' if len(bad) == 1 else ''} ({reasons[bad[0]]})")
    return pieces


def _matched_variant(student: dict, reference: dict, judge, rtol: float, atol: float) -> str | None:
    """The feedback of the first known wrong variant whose answer the submission's is, if any."""
    return next((VARIANTS[name].feedback for name, answer in (reference.get("variants") or {}).items()
                 if _same_answer(student, answer, judge, rtol, atol)), None)


def iql_steps(judge, show=(), rtol=1e-4, atol=1e-6) -> Compare:
    """Compare IQL.update's answers step by step: the steps in `judge` decide, those in `show` are only
    reported; at the first update that differs, say which steps match and which differ, and name the known
    wrong variant (the reference's answers with one convention changed) that the answer matches, if any."""
    shown = [step for step in STEP_NAMES if step in judge or step in show]

    def compare(student: dict, reference: dict) -> str | None:
        student_updates, reference_updates = student.get("updates"), reference["updates"]
        if not isinstance(student_updates, list) or len(student_updates) != len(reference_updates):
            return "the answer could not be read"
        previous_target, tau = values(reference["start"]["q_target"]), float(reference["tau"])
        count = len(reference_updates)
        for index, (student_update, reference_update) in enumerate(zip(student_updates, reference_updates)):
            if not isinstance(student_update, dict):
                return "the answer could not be read"
            batch = _batch_reason(student_update, reference_update)
            reasons = {step: _step_reason(step, student_update, reference_update, previous_target, tau, rtol, atol)
                       for step in shown}
            if batch or any(reasons[step] for step in judge):
                pieces = _update_feedback(batch, reasons)
                variant = _matched_variant(student, reference, judge, rtol, atol)
                where = f"in the {ORDINALS[index]} of {count} updates, " if count > 1 else ""
                return where + "; ".join(pieces + ([variant] if variant else []))
            previous_target = values(student_update["q_target"])
        return None
    return compare


def _rows(data_obs: np.ndarray, batch_obs: np.ndarray) -> np.ndarray:
    """The dataset row of each batch row (exactly equal observations), -1 where there is none."""
    same = np.all(np.abs(batch_obs[:, None, :] - data_obs[None, :, :]) <= 1e-6, axis=2)
    return np.where(same.any(axis=1), same.argmax(axis=1), -1)


def _sampled_batch_reason(batch: dict, obs: np.ndarray, terminals: np.ndarray, timeouts: np.ndarray) -> str | None:
    """Why one batch IQL.sampler drew is not rows of the dataset with the dataset's terminal flags."""
    batch_obs, batch_terminals = values(batch["observations"]), values(batch["terminals"])
    if batch_obs.size == 0 or batch_obs.size != batch_terminals.size * obs.shape[1]:
        return "the batches from IQL.sampler could not be read"
    rows = _rows(obs, batch_obs.reshape(-1, obs.shape[1]))
    if np.any(rows < 0):
        return "the batches from IQL.sampler hold transitions that are not in the dataset"
    if np.array_equal(batch_terminals, terminals[rows].astype(float)):
        return None
    if np.array_equal(batch_terminals, (terminals | timeouts)[rows].astype(float)):
        return SAMPLED_TIMEOUTS
    return "the batches from IQL.sampler mark other transitions as terminals than the dataset does (section 0, Data)"


def sampler_terminals(student: dict, reference: dict) -> str | None:
    """The batches IQL.sampler drew (whatever its way of drawing): each row one of the dataset's transitions,
    with the dataset's terminal flag for it, not its episode end; graded only where the student's V step on
    them is the reference's (the sampler is given code: without correct code of the student's, no points;
    V's step does not read the terminals, so a sampler that marks timeouts is still told as such)."""
    data = reference["data"]
    obs = values(data["observations"]).reshape(len(values(data["terminals"])), -1)
    terminals, timeouts = values(data["terminals"]) > 0.5, values(data["timeouts"]) > 0.5
    student_updates = student.get("updates")
    if not isinstance(student_updates, list) or len(student_updates) != len(reference["updates"]):
        return "the answer could not be read"
    why = first_reason(_sampled_batch_reason(student_update["batch"], obs, terminals, timeouts)
                       for student_update in student_updates)
    if why:
        return why
    first, start = student_updates[0], reference["start"]
    if all(np.array_equal(values(first[net]), values(start[net])) for net in ("value", "policy", "q")):
        return "the update trained no network: the batches count only with an update that trains"
    # V's step does not read the terminals, nor, from target critics equal to the online ones, tell any named
    # variant apart; its parameters and loss must be the reference's (Adam's first step moves each parameter
    # by about lr * sign(gradient), so the parameters alone would not tell)
    if _step_reason("V step", first, reference["updates"][0], None, reference["tau"], 1e-4, 1e-6):
        return "your V step on these batches differs: the batches count only with an update whose V step is right"
    return None


# ------------------------------------------------------------------- part 3f, the known wrong variants
# Computed by the grader alone, never in the child: the reference's own helpers (3a-3e, 2c, 2d) in the
# handout's update with one convention changed. HANDOUT changes nothing: it must give the reference's own
# answers, or no variant is named at all (so that a drift of the reference never names a wrong one).
def variant_update(impl, convention: Convention) -> Callable:
    """IQL.update as `convention` has it, from the student files' helpers of `impl` (the reference's), as
    `update(agent, batch) -> losses`."""
    import torch

    iql, awr = impl.iql, impl.awr

    def update(agent, batch) -> dict:
        config = agent.config
        s, a, r, s_next, done = (batch.observations, batch.actions, batch.rewards, batch.next_observations,
                                 batch.terminals)
        losses: dict[str, float] = {}

        def critics(online: bool) -> torch.Tensor:
            with torch.no_grad():
                return torch.min(*(agent.q if online else agent.q_target)(s, a))

        def step(optimizer, loss) -> float:
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            return loss.item()

        def v_step() -> None:
            target_q = critics(convention.online_v_target)
            losses["value_loss"] = step(agent.value_optimizer, iql.iql_value_loss(agent.value(s), target_q,
                                                                                config.expectile))

        def policy_step() -> None:
            with torch.no_grad():
                advantages = critics(convention.online_advantage) - (
                    v_before if convention.advantage_v_before else agent.value(s))
            weights = awr.awr_weights(advantages, config.temperature, config.max_weight)
            losses["policy_loss"] = step(agent.policy_optimizer, awr.weighted_bc_loss(agent.policy, s, a, weights))

        def q_step() -> None:
            with torch.no_grad():
                y = iql.iql_q_target(r, done, agent.value(s_next), config.gamma)
            q1, q2 = agent.q(s, a)
            losses["q_loss"] = step(agent.q_optimizer, iql.iql_q_loss(q1, q2, y) * convention.q_loss_scale)

        def soft_update() -> None:
            iql.soft_update(agent.q_target, agent.q, config.tau)

        with torch.no_grad():
            v_before = agent.value(s)
        steps = {"V step": v_step, "policy step": policy_step, "Q step": q_step, "soft update": soft_update}
        for name in convention.order:
            steps[name]()
        return {key: losses[key] for key in ("value_loss", "policy_loss", "q_loss")}
    return update


def variant_sampler(convention: Convention) -> Callable | None:
    """IQL.sampler as `convention` has it, or None for the agent's own."""
    if not convention.timeouts_as_terminals:
        return None
    from dataclasses import replace

    return lambda agent, data, seed: agent.sampler(replace(data, terminals=data.terminals | data.timeouts), seed)


def add_variants(part: Part, answers: list[dict], impl) -> None:
    """Attach to each reference answer of a check with variants the variants' answers to the same case,
    those that this case tells apart from the reference (trusted: computed here, from the reference's files,
    `impl`)."""
    import sys
    import traceback

    from autograder import probes

    def run(case: dict, convention: Convention) -> dict:
        return {"ok": True, **probes.iql_update(impl, case, update=variant_update(impl, convention),
                                                sampler=variant_sampler(convention))}

    cases = [(check, case) for check in part.checks for case in check.cases]
    for (check, case), answer in zip(cases, answers):
        if not check.variants or answer.get("ok") is not True:
            continue
        try:
            if check.compare(run(case, HANDOUT), answer) is not None:
                print(f"part {part.id}: the grader's variants of the update no longer reproduce the reference; "
                      f"no variant is named", file=sys.stderr)
                continue
            found = {}
            for name in check.variants:
                got = run(case, VARIANTS[name])
                if check.compare(got, answer) is not None:
                    found[name] = got
            answer["variants"] = found
        except Exception:  # noqa: BLE001 - without variants the feedback is the step-by-step one
            print(f"part {part.id}: computing the variants failed:\n{traceback.format_exc()}", file=sys.stderr)


# -------------------------------------------------------------------------------------------- parts
def case_rng(part_id: str) -> np.random.Generator:
    """The generator of one part's hidden inputs, derived from GRADING_SEED and the part id alone: adding,
    removing or reordering a case in one part leaves every other part's inputs as they were."""
    return np.random.default_rng([GRADING_SEED, *part_id.encode()])


SHAPES = [[7], [4, 3], [2, 3, 5], [1]]
ONE_STEP = {"rewards": [1.5, -2.0, 0.25], "ends": [True, True, True], "dtype": "float64"}


def one_episode(rng, dtype="float32"):
    return {"rewards": rng.normal(size=9).tolist(), "ends": [False] * 8 + [True], "dtype": dtype}


def returns_cases(rng, count, **kw):
    cases = []
    for i in range(count):
        rewards, ends, _ = episodes(rng, int(rng.integers(1, 20)), **kw)
        cases.append({"rewards": rewards.tolist(), "ends": ends.tolist(), "dtype": ["float32", "float64"][i % 2]})
    return cases


def rtg_cases(rng, count, gammas, max_len=8):
    cases = []
    for i in range(count):
        rewards, ends, _ = episodes(rng, int(rng.integers(1, 12)), max_len)
        cases.append({"rewards": rewards.tolist(), "ends": ends.tolist(), "dtype": ["float64", "float32"][i % 2],
                      "gamma": gammas[i % len(gammas)]})
    return cases


def expectile_cases(rng, count, expectiles, dtypes=("float32", "float64")):
    cases = []
    for i in range(count):
        shape = SHAPES[i % len(SHAPES)]
        diff = rng.normal(scale=2.0, size=shape)
        diff.reshape(-1)[0] = 0.0
        cases.append({"diff": diff.reshape(-1).tolist(), "shape": shape, "dtype": dtypes[i % len(dtypes)],
                      "expectile": expectiles[i % len(expectiles)]})
    return cases


def part_1a(rng):
    return Part("1a", "trajectory_returns", "trajectory_returns", ["filtered_bc"], [
        Check("values on random datasets (float32 and float64, 1 to 19 episodes)", 3, returns_cases(rng, 6),
              compare_keys("out", need=("array", "tensor"))),
        Check("edge cases: a single episode, episodes of one step", 2, [ONE_STEP, one_episode(rng)],
              compare_keys("out", need=("array", "tensor")))])


def part_1b(rng):
    return Part("1b", "filter_top_trajectories", "filter_top_trajectories", ["filtered_bc"], [
        Check("keeps whole top episodes, in dataset order", 5,
              [dataset_case(rng, n_episodes, percent, integer_rewards=False)
               for n_episodes, percent in ((8, 25), (20, 10), (5, 60), (12, 50))],
              exact_rows),
        Check("k = max(1, ceil(E * p / 100)): small and fractional percentages, 100%, one episode", 3,
              [dataset_case(rng, 7, 1, False), dataset_case(rng, 9, 33.3, False), dataset_case(rng, 6, 100, False),
               dataset_case(rng, 1, 10, False)], exact_rows),
        Check("ties in return: the earlier episode wins", 2,
              [ties_case(rng, 10, percent) for percent in (10, 20, 30)], exact_rows)])


def part_1c(rng):
    return Part("1c", "bc_loss", "bc_loss", ["filtered_bc"], [
        Check("value of -mean log pi(a|s)", 3, [policy_case(rng, size) for size in (1, 7, 64)],
              compare_keys("out", scalar_out=True)),
        Check("gradient reaches every policy parameter", 2, [policy_case(rng, 16)], compare_keys("grads"))])


def part_2a(rng):
    return Part("2a", "discounted_returns_to_go", "discounted_returns_to_go", ["awr"], [
        Check("values on random datasets (gamma 0.99 and 0.5)", 5, rtg_cases(rng, 6, [0.99, 0.5]),
              compare_keys("out", need=("array", "tensor"))),
        Check("no leak across episode ends; episodes of one step; a single episode", 3,
              [{**ONE_STEP, "gamma": 0.99}, {**one_episode(rng), "gamma": 0.9}] + rtg_cases(rng, 2, [0.95], max_len=2),
              compare_keys("out", need=("array", "tensor"))),
        Check("gamma 0 and gamma 1", 2, rtg_cases(rng, 4, [0.0, 1.0]), compare_keys("out", need=("array", "tensor")))])


def part_2b(rng):
    return Part("2b", "value_mse_loss", "value_mse_loss", ["awr"], [
        Check("value and gradient of mean((V(s) - R)^2)", 3,
              [{"seed": int(rng.integers(1 << 30)), "obs_dim": 3, "obs": rng.normal(size=(size, 3)).tolist(),
                "returns": rng.normal(scale=5, size=size).tolist()} for size in (1, 10, 50)],
              compare_keys("out", "grads", scalar_out=True))])


def part_2c(rng):
    weights_cases = [{"advantages": rng.normal(scale=2, size=12).tolist(), "temperature": temperature,
                      "max_weight": max_weight, "dtype": dtype}
                     for temperature, max_weight, dtype in ((1 / 3, 100.0, "float32"), (0.1, 100.0, "float64"),
                                                            (2.0, 5.0, "float32"), (1.0, None, "float32"))]
    huge = [{"advantages": (rng.uniform(5, 50, 10) * sign).tolist(), "temperature": 0.1, "max_weight": max_weight,
             "dtype": "float32"} for sign, max_weight in ((1, 100.0), (1, 7.5), (-1, 100.0))]
    return Part("2c", "awr_weights", "awr_weights", ["awr"], [
        Check("values of exp(A / temperature): the temperature divides", 4, weights_cases, compare_keys("out")),
        Check("the clip at max_weight binds for huge advantages", 2, huge, compare_keys("out")),
        Check("the weights carry no gradient (checked from values: d sum(w * A) / dA = w)", 1,
              weights_cases[:1], compare_keys("out", "grad_through"))])


def part_2d(rng):
    return Part("2d", "weighted_bc_loss", "weighted_bc_loss", ["awr"], [
        Check("value of -mean(w * log pi(a|s))", 3,
              [{**policy_case(rng, size), "weights": rng.uniform(0, 5, size).tolist()} for size in (1, 9, 40)],
              compare_keys("out", scalar_out=True)),
        Check("gradient reaches every policy parameter", 2,
              [{**policy_case(rng, 12), "weights": rng.uniform(0, 3, 12).tolist()}], compare_keys("grads"))])


def part_3a(rng):
    return Part("3a", "expectile_loss", "expectile_loss", ["awr", "iql"], [
        Check("values on random inputs of several shapes and dtypes", 4, expectile_cases(rng, 6, [0.7, 0.9, 0.1]),
              compare_keys("out")),
        Check("expectile 0.5 is half the squared error", 2, expectile_cases(rng, 2, [0.5]), compare_keys("out"))])


def part_3b(rng):
    return Part("3b", "iql_value_loss", "iql_value_loss", ["awr", "iql"], [
        Check("value of mean(L_tau(target_q - v))", 2,
              [{"v": rng.normal(size=size).tolist(), "target_q": rng.normal(size=size).tolist(), "expectile": expectile}
               for size, expectile in ((5, 0.7), (40, 0.9), (1, 0.5))], compare_keys("out", scalar_out=True)),
        Check("the gradient with respect to V", 2,
              [{"v": rng.normal(size=20).tolist(), "target_q": rng.normal(size=20).tolist(), "expectile": 0.8}],
              compare_keys("v_grad"))])


def part_3c(rng):
    q_target_cases = [{"rewards": rng.normal(size=9).tolist(),
                       "terminals": (rng.random(9) < 0.4).astype(float).tolist(),
                       "next_v": rng.normal(size=9).tolist(), "gamma": gamma, "bool_terminals": bool_terminals}
                      for gamma, bool_terminals in ((0.99, False), (0.9, True), (0.0, False), (1.0, True))]
    return Part("3c", "iql_q_target", "iql_q_target", ["awr", "iql"], [
        Check("values of r + gamma (1 - terminal) V(s')", 3, q_target_cases[:2], compare_keys("out")),
        Check("terminals as bools or floats; gamma 0 and 1", 2, q_target_cases[2:], compare_keys("out")),
        Check("the target carries no gradient (checked from values: d sum(y * V') / dV' = y)", 1,
              q_target_cases[:1], compare_keys("out", "grad_through"))])


def part_3d(rng):
    loss_pairs = [{"q1": rng.normal(size=size).tolist(), "q2": rng.normal(size=size).tolist(),
                   "y": rng.normal(size=size).tolist()} for size in (1, 6, 33)]
    return Part("3d", "iql_q_loss", "iql_q_loss", ["awr", "iql"], [
        Check("value of mean((q1 - y)^2) + mean((q2 - y)^2)", 2, loss_pairs, compare_keys("out", scalar_out=True)),
        Check("gradients with respect to both critics", 2, loss_pairs[1:], compare_keys("q1_grad", "q2_grad"))])


def part_3e(rng):
    return Part("3e", "soft_update", "soft_update", ["awr", "iql"], [
        Check("Polyak averaging for tau 0.005, 0.3 and 1", 3,
              [{"seed": int(rng.integers(1 << 30)), "tau": tau} for tau in (0.005, 0.3, 1.0)],
              compare_keys("out", rtol=1e-5, atol=1e-7)),
        Check("in place, and the source network untouched", 2, [{"seed": int(rng.integers(1 << 30)), "tau": 0.5}],
              compare_keys("out", "held_params", "source_params", rtol=1e-5, atol=1e-7))])


def part_3f(rng):
    """IQL.update: a check per convention of the handout (section 0), each on a single update whose other
    steps cannot hide or fake it, then five updates in a row on batches from the student's own sampler.
    Single updates start from target critics unlike the online ones (built from the case's seed on both
    sides), so a mix-up of the two shows at once."""
    def update(target=True, frozen=(), **config):
        case = iql_case(rng, 1, **config)
        if target:
            case["target_seed"] = int(rng.integers(1 << 30))
        if frozen:
            case["frozen"] = list(frozen)
        return case

    return Part("3f", "IQL.update", "iql_update", ["awr", "iql"], [
        Check("V step: V regresses on min(Q1', Q2') of the target critics (one update, target critics unlike "
              "the online ones)", 2, [update(), update(expectile=0.6)],
              iql_steps(judge=("V step",)), variants=("online_v",)),
        Check("policy step: the advantage uses the target critics (one update, the V step made a no-op)", 2,
              [update(frozen=("value",))], iql_steps(judge=("policy step",)), variants=("online_adv",)),
        Check("policy step: the advantage uses the new V, after the V step (one update)", 2,
              [update(target=False)], iql_steps(judge=("policy step",), show=("V step",)), variants=("stale_v",)),
        Check("Q step: the TD target uses the new V(s'), the loss sums the two critics' errors (one update)", 2,
              [update(target=False)], iql_steps(judge=("Q step",), show=("V step",)), variants=("q_first", "corl")),
        Check("soft update of both target critics, after the Q step (one update)", 2, [update(tau=0.3)],
              iql_steps(judge=("soft update",)), variants=("soft_first",)),
        Check("IQL.sampler on data with timeouts and terminals: a timeout is not a terminal", 2,
              [sampler_case(rng, 1, unlike_targets=False)], sampler_terminals),  # (no critics' bug fails V here)
        Check("five updates in a row on batches from IQL.sampler (other expectile, temperature and tau)", 3,
              [sampler_case(rng, 5, expectile=0.6, temperature=2.0, tau=0.3)],
              iql_steps(judge=STEP_NAMES, rtol=1e-3, atol=1e-5), variants=tuple(VARIANTS))], wall_seconds=90.0)


# ----------------------------------------------------------------- optional parts 7, 8, 9 and 10
def scripted_case(rng, n_states, samples=1, obs_dim=4, act_dim=2):
    """A scripted policy's states, means and K samples per state (each unlike the mean), and critics' seed."""
    return {"seed": int(rng.integers(1 << 30)), "obs_dim": obs_dim, "act_dim": act_dim,
            "policy_obs": rng.normal(size=(n_states, obs_dim)).tolist(),
            "means": rng.uniform(-0.5, 0.5, size=(n_states, act_dim)).tolist(),
            "samples": rng.uniform(-1, 1, size=(n_states, samples, act_dim)).tolist()}


def _update_reason(student_update, reference_update: dict, networks: tuple[str, ...], metrics: tuple[str, ...],
                   rtol: float, atol: float) -> str | None:
    """Why one update's answer differs: the parameters of a listed network, or a listed metric."""
    if not isinstance(student_update, dict):
        return "an unexpected answer"
    for net in networks:
        if same_values(student_update.get(net), reference_update[net], rtol, atol):
            return f"the parameters of {net} differ from the reference's"
    student_metrics = student_update.get("metrics")
    for key in metrics:
        value = (student_metrics or {}).get(key) if isinstance(student_metrics, dict) else None
        if type(value) not in (int, float) or not math.isclose(value, reference_update["metrics"][key],
                                                                rel_tol=rtol, abs_tol=atol):
            return f"{key} differs from the reference's"
    return None


def update_steps(networks: tuple[str, ...], metrics: tuple[str, ...] = (), rtol=1e-4, atol=1e-6) -> Compare:
    """Compare an update probe's answers: the listed networks' parameters and metrics after each update."""
    def compare(student: dict, reference: dict) -> str | None:
        student_updates, reference_updates = student.get("updates"), reference["updates"]
        if not isinstance(student_updates, list) or len(student_updates) != len(reference_updates):
            return "a different number of updates"
        count = len(reference_updates)
        for index, (student_update, reference_update) in enumerate(zip(student_updates, reference_updates)):
            why = _update_reason(student_update, reference_update, networks, metrics, rtol, atol)
            if why:
                return (f"in the {ORDINALS[index]} of {count} updates, " if count > 1 else "") + why
        return None
    return compare


def update_case(rng, algo, steps, metrics, target=True, **config):
    case = {"algo": algo, "seed": int(rng.integers(1 << 30)), "obs_dim": 4, "act_dim": 2,
            "config": {"hidden": 32, "tau": 0.05, **config}, "batches": [batch(rng) for _ in range(steps)],
            "metrics": list(metrics)}
    if target:
        case["target_seed"] = int(rng.integers(1 << 30))
    return case


def part_7a(rng):
    def case(gamma, bool_terminals, n_states=9):
        return {**scripted_case(rng, n_states), "rewards": rng.choice([-1.0, 0.0, 0.5], n_states).tolist(),
                "terminals": (rng.random(n_states) < 0.4).astype(float).tolist(), "gamma": gamma,
                "bool_terminals": bool_terminals}
    return Part("7a", "awac_critic_target", "awac_critic_target", ["awr", "awac"], [
        Check("values of r + gamma (1 - terminal) min(Q1', Q2')(s', a'), a' sampled from the policy", 3,
              [case(0.99, False), case(0.9, False, 1)], compare_keys("out")),
        Check("terminals as bools or floats; gamma 0", 1, [case(0.0, True), case(0.95, True)], compare_keys("out")),
        Check("the target carries no gradient into the target critics", 1, [case(0.99, False)],
              compare_keys("out", "q_grads"))])


def part_7b(rng):
    def case(samples, n_states=8):
        return {**scripted_case(rng, n_states, samples=samples), "act": rng.uniform(-1, 1, size=(n_states, 2)).tolist(),
                "num_samples": samples}
    return Part("7b", "awac_advantages", "awac_advantages", ["awr", "awac"], [
        Check("values of min Q(s, a) - min Q(s, a_1) with one sample a_1 of the policy", 2, [case(1), case(1, 1)],
              compare_keys("out")),
        Check("the baseline is the mean over K = 3 and K = 5 samples of the policy", 2, [case(3), case(5)],
              compare_keys("out")),
        Check("the advantages carry no gradient into the critics", 1, [case(2)], compare_keys("out", "q_grads"))])


AWAC_METRICS = ("q_loss", "policy_loss")


def part_7c(rng):
    def update(steps=1, target=True, **config):
        return update_case(rng, "awac", steps, AWAC_METRICS, target, **{"temperature": 0.5, **config})
    return Part("7c", "AWAC.update", "actor_critic_update", ["awr", "awac"], [
        Check("critic step: TD target from the target critics and the policy's next action, the sum of the two "
              "critics' errors (one update)", 3, [update(), update(gamma=0.9)],
              update_steps(("q",), ("q_loss",))),
        Check("policy step: AWR weights of the new critics' advantages, weighted BC (one update)", 3,
              [update(), update(temperature=2.0, max_weight=3.0)], update_steps(("policy",), ("policy_loss",))),
        Check("soft update of both target critics, after the critic step (one update)", 2, [update(tau=0.3)],
              update_steps(("q_target",))),
        Check("three updates in a row (other temperature and tau)", 2, [update(3, temperature=1.0, tau=0.2)],
              update_steps(("policy", "q", "q_target"), AWAC_METRICS, rtol=1e-3, atol=1e-5))],
        wall_seconds=90.0)


def part_8a(rng):
    def case(batch_size, samples, spread=1.0):
        return {"q_data": rng.normal(scale=spread, size=batch_size).tolist(),
                "q_sampled": rng.normal(scale=spread, size=(batch_size, samples)).tolist(),
                "log_proposal": np.concatenate([np.full((batch_size, samples // 2), -2 * math.log(2.0)),
                                                rng.normal(1.0, 1.0, size=(batch_size, samples - samples // 2))],
                                               axis=1).tolist()}
    cases = [case(6, 8), case(1, 2), case(20, 10, spread=30.0)]
    return Part("8a", "cql_penalty", "cql_penalty", ["cql"], [
        Check("value of mean_b [logsumexp_k (Q(s, a_k) - log mu(a_k)) - Q(s, a_data)] (also with Q-values in the "
              "tens)", 3, cases, compare_keys("out", scalar_out=True)),
        Check("gradients with respect to the data's and the sampled actions' Q-values", 2, cases[:2],
              compare_keys("q_data_grad", "q_sampled_grad"))])


CQL_METRICS = ("q_loss", "policy_loss")


def part_8b(rng):
    def update(steps=1, target=True, **config):
        return update_case(rng, "cql", steps, CQL_METRICS, target, **{"num_samples": 3, **config})
    return Part("8b", "CQL.update", "actor_critic_update", ["cql"], [
        Check("critic step: TD loss plus alpha times the penalty on uniform and policy actions, alpha 1 and 5 "
              "(one update)", 4, [update(alpha=1.0), update(alpha=5.0, num_samples=2)],
              update_steps(("q",), ("q_loss",))),
        Check("critic step with alpha 0: the TD loss alone, the target from the policy's next action (one update)",
              2, [update(alpha=0.0)], update_steps(("q",), ("q_loss",))),
        Check("actor step: maximize min(Q1, Q2) of the new critics on the policy's reparameterized action, with "
              "the entropy term (one update)", 3, [update(alpha=1.0), update(alpha=1.0, entropy=0.5)],
              update_steps(("policy",), ("policy_loss",))),
        Check("soft update of both target critics, after the critic step (one update)", 2,
              [update(alpha=1.0, tau=0.3)], update_steps(("q_target",))),
        Check("three updates in a row", 2, [update(3, alpha=2.0, tau=0.2)],
              update_steps(("policy", "q", "q_target"), CQL_METRICS, rtol=1e-3, atol=1e-5))], wall_seconds=90.0)


def part_9a(rng):
    def case(batch_size, dtype, scale):
        return {"obs": rng.normal(size=(batch_size, 3)).tolist(), "returns": rng.uniform(-100, 0, batch_size).tolist(),
                "dtype": dtype, "scale": scale}
    return Part("9a", "condition_on_return", "condition_on_return", ["awr", "rcbc"], [
        Check("[s, R / scale]: values and shape [B, S + 1] (float32 and float64)", 2,
              [case(5, "float32", 100.0), case(1, "float64", 10.0), case(12, "float32", 1.0)],
              compare_keys("out"))])


def part_9b(rng):
    def case(batch_size):
        return {**policy_case(rng, batch_size), "returns": rng.uniform(-100, 0, batch_size).tolist(), "scale": 50.0}
    return Part("9b", "rcbc_loss", "rcbc_loss", ["awr", "rcbc"], [
        Check("value of -mean log pi(a | [s, R / scale])", 2, [case(batch_size) for batch_size in (1, 8, 40)],
              compare_keys("out", scalar_out=True)),
        Check("gradient reaches every policy parameter", 1, [case(10)], compare_keys("grads"))])


def part_10a(rng):
    def case(gamma, bool_terminals, n_states=9):
        return {**scripted_case(rng, n_states), "rewards": rng.choice([-1.0, 0.0, 0.5], n_states).tolist(),
                "terminals": (rng.random(n_states) < 0.4).astype(float).tolist(), "gamma": gamma,
                "bool_terminals": bool_terminals}
    return Part("10a", "fqe_target", "fqe_target", ["fqe"], [
        Check("values of r + gamma (1 - terminal) Q'(s', pi(s')), the policy's deterministic action", 3,
              [case(0.99, False), case(0.9, False, 1)], compare_keys("out")),
        Check("terminals as bools or floats; gamma 0", 1, [case(0.0, True), case(0.95, True)], compare_keys("out")),
        Check("the target carries no gradient into the target network", 1, [case(0.99, False)],
              compare_keys("out", "q_grads"))])


FQE_METRICS = ("q_loss",)


def part_10b(rng):
    def update(steps=1, target=True, **config):
        case = update_case(rng, "fqe", steps, FQE_METRICS, target, **config)
        return {**case, "policy_seed": int(rng.integers(1 << 30))}
    return Part("10b", "FQE.update", "fqe_update", ["fqe"], [
        Check("TD regression of Q on the data's actions, the target from the target network and the policy's "
              "deterministic next action (one update)", 4, [update(), update(gamma=0.9)],
              update_steps(("q",), FQE_METRICS)),
        Check("soft update of the target network, after the Q step (one update)", 2, [update(tau=0.3)],
              update_steps(("q_target",))),
        Check("three updates in a row (other gamma and tau)", 2, [update(3, gamma=0.95, tau=0.2)],
              update_steps(("q", "q_target"), FQE_METRICS, rtol=1e-3, atol=1e-5))])


def part_10c(rng):
    cases = [scripted_case(rng, n_states) for n_states in (1, 7, 30)]
    return Part("10c", "fqe_estimate", "fqe_estimate", ["fqe"], [
        Check("the mean of Q(s0, pi(s0)) over the initial states, the policy's deterministic action, as a float", 2,
              cases, compare_keys("out", scalar_out=True, need=("number",)))])


# ------------------------------------------------------------------------- optional parts 12 and 13
def part_12a(rng):
    def case(batch_size, act_dim, latent, spread=1.0):
        return {"reconstruction": rng.uniform(-1, 1, size=(batch_size, act_dim)).tolist(),
                "act": rng.uniform(-1, 1, size=(batch_size, act_dim)).tolist(),
                "mu": rng.normal(scale=spread, size=(batch_size, latent)).tolist(),
                "sigma": rng.uniform(0.05, 2.0, size=(batch_size, latent)).tolist()}
    cases = [case(8, 2, 4), case(1, 3, 2), case(30, 2, 4, spread=3.0)]
    return Part("12a", "vae_loss", "vae_loss", ["bcq"], [
        Check("value of mean (D(s, z) - a)^2 + 0.5 KL(N(mu, sigma^2) || N(0, I)), both averaged over every element",
              3, cases, compare_keys("out", scalar_out=True)),
        Check("gradients with respect to the reconstruction, mu and sigma", 1, cases[:2], compare_keys("grads"))])


def part_12b(rng):
    def case(batch_size, phi, act_dim=2):
        act = rng.uniform(-1, 1, size=(batch_size, act_dim))
        near_edge = rng.uniform(0.9, 1.0, size=(batch_size // 2, act_dim))
        act[: batch_size // 2] = np.sign(act[: batch_size // 2]) * near_edge  # near the box's edge
        return {"act": act.tolist(), "raw": rng.normal(scale=2.0, size=(batch_size, act_dim)).tolist(), "phi": phi,
                "weights": rng.normal(size=(batch_size, act_dim)).tolist()}
    return Part("12b", "perturbed_action", "perturbed_action", ["bcq"], [
        Check("values of clip(a + Phi tanh(raw), -1, 1), Phi 0.05 and 0.5, actions near the box's edge", 2,
              [case(10, 0.05), case(10, 0.5), case(1, 0.3, 3)], compare_keys("out")),
        Check("Phi 0 leaves the action as it is; Phi 2 reaches any action of the box", 1,
              [case(6, 0.0), case(8, 2.0)], compare_keys("out")),
        Check("gradients with respect to raw and the action (zero where the sum is clipped)", 1,
              [case(10, 0.5), case(6, 0.05)], compare_keys("out", "grads"))])


def part_12c(rng):
    def case(lam, gamma, bool_terminals, batch_size=9, n_actions=10):
        return {"rewards": rng.choice([-1.0, 0.0, 0.5], batch_size).tolist(),
                "terminals": (rng.random(batch_size) < 0.4).astype(float).tolist(),
                "next_q1": rng.normal(-5, 3, size=(batch_size, n_actions)).tolist(),
                "next_q2": rng.normal(-5, 3, size=(batch_size, n_actions)).tolist(),
                "gamma": gamma, "lam": lam, "bool_terminals": bool_terminals}
    return Part("12c", "bcq_target", "bcq_target", ["bcq"], [
        Check("values of r + gamma (1 - terminal) max_j [lambda min + (1 - lambda) max](Q1', Q2'), lambda 0.75", 3,
              [case(0.75, 0.99, False), case(0.75, 0.9, False, batch_size=1, n_actions=3),
               case(0.75, 0.99, False, n_actions=1)],
              compare_keys("out")),
        Check("lambda 1 (the clipped double Q) and 0; terminals as bools; gamma 0", 1,
              [case(1.0, 0.99, True), case(0.0, 0.99, False), case(0.75, 0.0, True)], compare_keys("out")),
        Check("the target carries no gradient into the critics' values", 1, [case(0.75, 0.99, False)],
              compare_keys("out", "q_grads"))])


def part_13a(rng):
    def case(members, batch_size, out_dim, per_member=False):
        target = rng.normal(size=(members, batch_size, out_dim) if per_member else (batch_size, out_dim))
        return {"mean": rng.normal(size=(members, batch_size, out_dim)).tolist(), "target": target.tolist(),
                "log_var": rng.uniform(-4.0, 2.0, size=(members, batch_size, out_dim)).tolist()}
    cases = [case(3, 8, 3), case(1, 1, 2), case(7, 20, 5, per_member=True)]
    return Part("13a", "ensemble_nll", "ensemble_nll", ["mopo"], [
        Check("value of mean over members, rows and outputs of (mu - y)^2 exp(-log sigma^2) + log sigma^2 (a target "
              "for all members and one per member)", 3, cases, compare_keys("out", scalar_out=True)),
        Check("gradients with respect to the means and the log-variances", 1, cases[:2], compare_keys("grads"))])


def part_13b(rng):
    def case(elites, batch_size, out_dim, low=-5.0, high=1.0):
        return {"log_var": rng.uniform(low, high, size=(elites, batch_size, out_dim)).tolist()}
    return Part("13b", "uncertainty", "uncertainty", ["mopo"], [
        Check("values of max_i || exp(log_var_i / 2) ||_2 over the elites: [B]", 2,
              [case(5, 9, 4), case(3, 1, 5), case(5, 20, 5, -12.0, 3.0)], compare_keys("out")),
        Check("one elite; one output", 1, [case(1, 7, 3), case(4, 6, 1)], compare_keys("out"))])


def part_13c(rng):
    def case(penalty, batch_size=10, obs_dim=3):
        return {**scripted_case(rng, batch_size, samples=1, obs_dim=obs_dim), "members": 4, "elites": [2, 0, 3],
                "y_mean": rng.normal(scale=0.1, size=obs_dim + 1).tolist(),
                "y_std": rng.uniform(0.2, 1.0, obs_dim + 1).tolist(), "end_above": 0.0, "penalty": penalty,
                "generator_seed": int(rng.integers(1 << 30))}
    return Part("13c", "imagine_step", "imagine_step", ["mopo"], [
        Check("the rows [s, a, r~, s', terminal]: the policy's sampled action, one model step, lambda u off the "
              "reward, the end rule's terminals", 4, [case(1.0), case(0.5, batch_size=1), case(2.0, obs_dim=4)],
              compare_keys("out")),
        Check("the next states of the rows whose episode goes on, in order", 1, [case(1.0), case(0.0)],
              compare_keys("next"))])


# ------------------------------------------------------------------------------- optional part 11
def part_11a(rng):
    def case(size, batch, fraction, has_offline=True):
        return {"size": size, "batch": batch, "fraction": fraction, "has_offline": has_offline}
    batch_size = int(rng.choice([64, 128, 256]))
    with_data = [case(buffered, batch_size, fraction) for fraction in (0.5, 0.3, 0.9)
                 for buffered in (0, int(round(fraction * batch_size)) - 1, int(round(fraction * batch_size)),
                                  5 * batch_size)]
    return Part("11a", "online_count", "online_count", ["finetune"], [
        Check("with offline data: round(f B) rows from the online buffer once it holds that many, else 0",
              2, with_data + [case(0, batch_size, 0.0), case(3 * batch_size, batch_size, 0.0), case(7, 10, 1.0),
                              case(10, 10, 1.0)],
              compare_keys("out", scalar_out=True, need=("number",))),
        Check("online from scratch: all B rows once the buffer holds B, else 0 (no update yet)", 1,
              [case(buffered, batch_size, 0.5, False) for buffered in (0, batch_size - 1, batch_size, 4 * batch_size)],
              compare_keys("out", scalar_out=True, need=("number",)))])


def part_11b(rng):
    def case(n_offline, n_on_buffer, batch, n_online, width=5):
        offline = None if n_offline is None else (np.arange(n_offline)[:, None] + rng.uniform(
            0.1, 0.9, size=(n_offline, width))).tolist()
        online = (-1.0 - np.arange(n_on_buffer)[:, None] - rng.uniform(0.1, 0.9, size=(n_on_buffer, width))).tolist()
        return {"offline": offline, "online": online, "batch": batch, "n_online": n_online,
                "seed": int(rng.integers(1 << 30))}
    return Part("11b", "mixed_batch", "mixed_batch", ["finetune"], [
        Check("n_on rows drawn from the online buffer first, then B - n_on from the offline data, each with one "
              "torch.randint call on the generator", 3, [case(200, 40, 32, 16), case(90, 300, 24, 7)],
              compare_keys("out", atol=0.0, rtol=0.0)),
        Check("offline rows only while n_on = 0; online rows only from scratch", 1,
              [case(50, 3, 16, 0), case(None, 60, 16, 16)], compare_keys("out", atol=0.0, rtol=0.0))])


def part_11c(rng):
    def case(obs_dim=4, act_dim=2):
        return {"seed": int(rng.integers(1 << 30)), "sample_seed": int(rng.integers(1 << 30)), "obs_dim": obs_dim,
                "act_dim": act_dim, "log_std": rng.uniform(-1.0, -0.3, act_dim).tolist(),
                "obs": rng.normal(size=obs_dim).tolist()}
    return Part("11c", "exploration_action", "exploration_action", ["finetune"], [
        Check("one action sampled from pi(.|s) (not its mean) for one observation: [A]", 2,
              [case(), case(3, 1), case(6, 3)], compare_keys("out"))])


def part_11d(rng):
    def case(terminated, truncated, obs_dim=4):
        return {"mean": rng.normal(size=obs_dim).tolist(), "std": rng.uniform(0.5, 2.0, obs_dim).tolist(),
                "obs": rng.normal(size=obs_dim).tolist(), "next_obs": rng.normal(size=obs_dim).tolist(),
                "action": rng.uniform(-1, 1, 2).tolist(), "reward": float(rng.choice([-1.0, 0.0, 0.5])),
                "terminated": terminated, "truncated": truncated}
    flags = [case(terminated, truncated) for terminated in (False, True) for truncated in (False, True)]
    return Part("11d", "buffer_transition", "buffer_transition", ["finetune"], [
        Check("both observations normalized with the run's normalizer; the action and the reward as given", 1,
              [case(False, False), case(False, True, 3)],
              compare_keys("out", "action", "next", "reward", need=("array", "number"))),
        Check("terminal = terminated, timeout = truncated and not terminated (every combination)", 2, flags,
              compare_keys("flags", need=("array",)))])


PARTS = {"1a": part_1a, "1b": part_1b, "1c": part_1c, "2a": part_2a, "2b": part_2b, "2c": part_2c, "2d": part_2d,
         "3a": part_3a, "3b": part_3b, "3c": part_3c, "3d": part_3d, "3e": part_3e, "3f": part_3f,
         "7a": part_7a, "7b": part_7b, "7c": part_7c, "8a": part_8a, "8b": part_8b, "9a": part_9a, "9b": part_9b,
         "10a": part_10a, "10b": part_10b, "10c": part_10c, "11a": part_11a, "11b": part_11b, "11c": part_11c,
         "11d": part_11d, "12a": part_12a, "12b": part_12b, "12c": part_12c, "13a": part_13a, "13b": part_13b,
         "13c": part_13c}


def unit_part(part_id: str) -> Part:
    part = PARTS[part_id](case_rng(part_id))
    assert part.id == part_id, (part.id, part_id)
    return part


def unit_parts() -> list[Part]:
    return [unit_part(part_id) for part_id in PARTS]

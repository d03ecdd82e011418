"""The notebooks' exercises (part 6), graded like the student files: from trusted code, never by running
the student's notebook.

The grader reads each submitted notebook as data (JSON), takes the exercise's cell out of it (the cell with
the source notebook's nbgrader `grade_id`, else the last code cell that defines the function), and runs that
cell alone in a sandboxed child that has numpy and torch but not the kit (`notebook_probes`), calling the
function on hidden inputs. It compares the answers, here, with those of the source notebook's own cell on
the same inputs: the source notebooks in `notebooks/source/` are the single reference. No test cell of a
notebook carries points or hidden tests; nbgrader releases the notebooks and grades the written answers.
"""

from __future__ import annotations

import ast
import json
import re
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from autograder import notebook_probes
from autograder.checks import Check, Compare, Part, case_rng, value_difference
from autograder.course import NOTEBOOKS

SOURCE = NOTEBOOKS / "offrl"
MAX_CELL_CHARACTERS = 20_000


@dataclass(frozen=True)
class Exercise:
    id: str          # the graded entry of part 6 ("6a")
    notebook: str    # the notebook's file name
    cell: str        # the nbgrader grade_id of the exercise's cell in the source notebook
    function: str
    probe: str       # in notebook_probes.PROBES


EXERCISES = (
    Exercise("6a", "01_expectiles_and_weights.ipynb", "closed_form_expectile", "closed_form_expectile", "call"),
    Exercise("6b", "01_expectiles_and_weights.ipynb", "effective_sample_size", "effective_sample_size", "call"),
    Exercise("6c", "02_stitching.ipynb", "episodes_from", "episodes_from", "episodes_from"),
    Exercise("6d", "03_knobs.ipynb", "action_disagreement", "action_disagreement", "action_disagreement"),
    Exercise("6e", "04_which_method.ipynb", "final_scores", "final_scores", "with_plain_data"),
    Exercise("6f", "04_which_method.ipynb", "overestimation", "overestimation", "with_plain_data"),
    Exercise("6g", "05_tuning_without_rollouts.ipynb", "rank_correlation", "rank_correlation", "call"),
    Exercise("6h", "05_tuning_without_rollouts.ipynb", "rank_correlation", "regret", "call"),
    Exercise("6i", "05_tuning_without_rollouts.ipynb", "q_peak", "q_peak", "with_plain_data"),
    Exercise("6j", "06_finetuning_online.ipynb", "recovery_step", "recovery_step", "with_plain_data"),
)
BY_ID = {exercise.id: exercise for exercise in EXERCISES}
NOTEBOOK_FILES = tuple(dict.fromkeys(exercise.notebook for exercise in EXERCISES))


class NotebookError(ValueError):
    """An exercise the grader cannot take out of a submitted notebook; the message is the feedback."""


# --------------------------------------------------------------------------------------- compare
def _numbers(desc) -> np.ndarray | None:
    """The values of a number, an array or a tensor, or of a list or tuple of numbers; None otherwise."""
    if not isinstance(desc, dict):
        return None
    if desc.get("kind") in ("number", "array", "tensor"):
        values = desc.get("values")
    elif desc.get("kind") in ("list", "tuple") and isinstance(desc.get("items"), list):
        items = desc["items"]
        if not all(isinstance(item, dict) and item.get("kind") == "number" for item in items):
            return None
        values = [value for item in items for value in item.get("values", [None])]
    else:
        return None
    if not isinstance(values, list) or not all(type(value) in (int, float) for value in values):
        return None
    return np.asarray(values, dtype=np.float64)


def one_number(rtol=1e-6, atol=1e-6) -> Compare:
    """A single number (a float, an int, or an array or tensor holding one value)."""
    def compare(student: dict, reference: dict) -> str | None:
        student_values, reference_values = _numbers(student.get("out")), _numbers(reference["out"])
        if student_values is None or student["out"].get("kind") in ("list", "tuple"):
            return "returned something that is not a number"
        if student_values.size != 1:
            return "returned several values, expected one number"
        return value_difference(student_values, reference_values, rtol, atol)
    return compare


def numpy_array(student: dict, reference: dict) -> str | None:
    out, ref = student.get("out"), reference["out"]
    if not isinstance(out, dict) or out.get("kind") != "array":
        return "returned something that is not a numpy array"
    if out.get("shape") != ref["shape"]:
        return "returned the wrong shape"
    return value_difference(_numbers(out), _numbers(ref), 1e-6, 1e-6)


def slices(student: dict, reference: dict) -> str | None:
    out, ref = student.get("out"), reference["out"]
    if not isinstance(out, dict) or out.get("kind") not in ("list", "tuple") or not all(
            isinstance(item, dict) and item.get("kind") == "slice" for item in out.get("items", [None])):
        return "returned something that is not a list of slices"
    if len(out["items"]) != len(ref["items"]):
        return "returned a different number of episodes than the reference"
    for mine, theirs in zip(out["items"], ref["items"]):
        start, stop, step = mine.get("values", [None] * 3)
        if [start, stop] != theirs["values"][:2] or step not in (None, 1):
            return "the episodes' index ranges differ from the reference's"
    return None


def scores_by_method(student: dict, reference: dict) -> str | None:
    out, ref = student.get("out"), reference["out"]
    if not isinstance(out, dict) or out.get("kind") != "dict":
        return "returned something that is not a dict"
    if sorted(out.get("keys", [])) != sorted(ref["keys"]):
        return "the dict's keys are not the curves' methods"
    mine = dict(zip(out["keys"], out.get("items", [])))
    for key, theirs in zip(ref["keys"], ref["items"]):
        pair = _numbers(mine.get(key))
        if pair is None or pair.size != 2:
            return "a method's value is not a pair (mean, std)"
        why = value_difference(pair, _numbers(theirs), 1e-6, 1e-6)
        if why:
            return why
    return None


# ----------------------------------------------------------------------------------------- inputs
def samples_case(rng, kind: str, size: int, tau: float, as_array: bool = True) -> dict:
    samples = {"exponential": rng.exponential, "normal": rng.normal}[kind](size=size)
    if kind == "normal" and size > 4:
        samples[: size // 4] = samples[0]  # ties
    return {"args": [samples.round(4).tolist(), tau], "arrays": [0] if as_array else []}


def weights_case(rng, size: int, zeros: int = 0) -> dict:
    weights = rng.exponential(size=size)
    weights[rng.choice(size, zeros, replace=False)] = 0.0
    return {"args": [weights.tolist()], "arrays": [0]}


def episodes_case(rng, n_episodes: int, cells: list, cell) -> dict:
    """Episodes of 1 to 6 steps, each starting at a random point of one of `cells`."""
    task = notebook_probes.MazeCells()
    lengths = rng.integers(1, 7, n_episodes)
    n_steps = int(lengths.sum())
    obs = rng.normal(scale=0.5, size=(n_steps, 4))
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    for start in starts:
        row, col = cells[int(rng.integers(len(cells)))]
        obs[start, :2] = [col - task.columns / 2 + rng.uniform(0.05, 0.95),
                          task.rows / 2 - row - rng.uniform(0.05, 0.95)]
    ends = np.zeros(n_steps, bool)
    ends[np.cumsum(lengths) - 1] = True
    return {"observations": obs.round(4).tolist(), "actions": rng.uniform(-1, 1, (n_steps, 2)).round(3).tolist(),
            "rewards": (-np.ones(n_steps)).tolist(), "ends": ends.tolist(),
            "terminals": (ends & (rng.random(n_steps) < 0.3)).tolist(), "cell": list(cell)}


def policies_case(rng, same: bool, n_states: int, obs_dim: int = 4, act_dim: int = 2) -> dict:
    seed = int(rng.integers(1 << 30))
    return {"seed_a": seed, "seed_b": seed if same else int(rng.integers(1 << 30)), "obs_dim": obs_dim,
            "act_dim": act_dim, "states": rng.normal(size=(n_states, obs_dim)).round(4).tolist()}


def curves_case(rng, methods: int, most_seeds: int = 5) -> dict:
    names = rng.choice(["bc", "filtered_bc", "awr", "iql", "cql", "awac"], methods, replace=False)
    return {"data": {str(name): [{"normalized_score": rng.uniform(-20, 110, int(rng.integers(1, 7))).round(2).tolist(),
                                  "step": []} for _ in range(int(rng.integers(1, most_seeds + 1)))]
                     for name in names}}


def curve_case(rng, evaluations: int) -> dict:
    return {"data": {"step": list(range(0, 500 * evaluations, 500)),
                     "q_initial": rng.normal(-40, 20, evaluations).round(3).tolist(),
                     "discounted_return": rng.normal(-50, 10, evaluations).round(3).tolist(),
                     "normalized_score": rng.uniform(0, 100, evaluations).round(2).tolist()}}


def scores_case(rng, size: int, integer_scores: bool) -> dict:
    scores = rng.integers(0, 4, size) if integer_scores else rng.normal(size=size).round(3)
    return {"args": [scores.tolist(), rng.normal(-40, 10, size).round(3).tolist()], "arrays": [0, 1]}


def run_case(rng, evaluations: int, ties: bool) -> dict:
    q = rng.normal(-40, 10, evaluations).round(1)
    if ties:
        q[int(rng.integers(1, evaluations))] = q[1:].max()
        q[int(rng.integers(1, evaluations))] = q[1:].max()
    q[0] = q.max() + 5  # step 0 is no estimate
    return {"data": {"step": list(range(0, 100 * evaluations, 100)), "q_data": q.tolist(), "alpha": 1.0, "seed": 0}}


# ----------------------------------------------------------------------------------------- parts
def _exercise_6a(rng):
    return [Check("the weighted-mean fixed point: the notebook's examples and tau = 0.5, the mean", 1,
                  [{"args": [[0.0, 1.0], 0.5]}, {"args": [[0.0, 1.0], 0.9]}, samples_case(rng, "normal", 31, 0.5)],
                  one_number(atol=1e-4)),
            Check("skewed samples with ties, tau from 0.1 to 0.95, lists and arrays", 1,
                  [samples_case(rng, "exponential", 400, tau, as_array=i % 2 == 0)
                   for i, tau in enumerate((0.1, 0.7, 0.95))] + [samples_case(rng, "normal", 40, 0.3)],
                  one_number(rtol=1e-4, atol=1e-4))]


def _exercise_6b(rng):
    return [Check("(sum w)^2 / (N sum w^2): equal weights, one weight, random and zero weights", 1,
                  [{"args": [[1.0] * 10], "arrays": [0]}, {"args": [np.eye(8)[0].tolist()], "arrays": [0]},
                   weights_case(rng, 100), weights_case(rng, 37, zeros=9)], one_number(rtol=1e-7, atol=1e-9))]


def _exercise_6c(rng):
    task = notebook_probes.MazeCells()
    cells = [task.start_cell, (1, 1), (3, 4), (4, 4), (5, 6)]
    return [Check("the episodes whose first observation lies in the cell, in dataset order", 2,
                  [episodes_case(rng, 30, cells, task.start_cell), episodes_case(rng, 40, cells, (4, 4)),
                   episodes_case(rng, 12, cells[:3], (5, 6)), episodes_case(rng, 1, [(1, 1)], (1, 1))], slices)]


def _exercise_6d(rng):
    return [Check("the mean distance between the deterministic actions: the same policy twice, two policies", 1,
                  [policies_case(rng, True, 16), policies_case(rng, False, 16), policies_case(rng, False, 1),
                   policies_case(rng, False, 50, obs_dim=3, act_dim=3)], one_number(rtol=1e-5, atol=1e-6))]


def _exercise_6e(rng):
    toy = {"a": [{"normalized_score": [0.0, 10.0]}, {"normalized_score": [5.0, 30.0]}],
           "b": [{"normalized_score": [7.0]}]}
    return [Check("mean and population std over seeds of the last evaluation, for every method", 2,
                  [{"data": toy}, curves_case(rng, 4), curves_case(rng, 1, most_seeds=1), curves_case(rng, 6)],
                  scores_by_method)]


def _exercise_6f(rng):
    return [Check("q_initial - discounted_return at every evaluation, as a numpy array", 2,
                  [{"data": {"q_initial": [-10.0, -50.0], "discounted_return": [-70.0, -40.0], "step": [0, 1]}},
                   curve_case(rng, 16), curve_case(rng, 1)], numpy_array)]


def _exercise_6g(rng):
    return [Check("Spearman's rank correlation: the notebook's examples, ties (average ranks), constant scores", 2,
                  [{"args": [[1, 2, 3], [10, 20, 30]]}, {"args": [[3, 2, 1], [10, 20, 30]]},
                   {"args": [[1, 1, 2, 3], [1, 2, 3, 4]]}, {"args": [[5, 5, 5], [1, 2, 3]]}]
                  + [scores_case(rng, 9, integer_scores=i % 2 == 0) for i in range(8)], one_number(atol=1e-9))]


def _exercise_6h(rng):
    return [Check("the best true return minus that of the top-scored candidate (a tie picks the first)", 2,
                  [{"args": [[0.1, 0.9, 0.5], [-30.0, -50.0, -40.0]]}, {"args": [[3, 1, 3], [-40.0, -30.0, -35.0]]},
                   {"args": [[1, 2], [-5.0, -2.0]]}] + [scores_case(rng, 7, integer_scores=True) for _ in range(8)],
                  one_number(atol=1e-9))]


def _exercise_6i(rng):
    return [Check("the step of the highest average Q, step 0 left out, the first of ties", 2,
                  [{"data": {"step": [0, 100, 200, 300], "q_data": [-50.0, -20.0, -30.0, -20.0]}},
                   {"data": {"step": [0, 100, 200], "q_data": [0.0, -40.0, -30.0]}}]
                  + [run_case(rng, n, ties) for n, ties in ((12, True), (30, False), (2, False), (9, True))],
                  one_number(atol=0))]


def fine_tuning_case(rng, evaluations: int, kind: str) -> dict:
    """A fine-tuning run's scores every 250 env steps: one that dips and comes back, one that never falls more
    than 10 points, one that never comes back, or one that touches the line exactly 10 points below."""
    start = round(float(rng.uniform(60, 110)), 1)
    scores = start + rng.uniform(-9.5, 5, evaluations).round(1)
    scores[0] = start
    if kind in ("back", "never", "edge"):
        fall = int(rng.integers(1, max(2, evaluations - 2)))
        width = min(2, evaluations - fall)
        scores[fall:fall + width] = start - rng.uniform(12, 60, width).round(1)
        if kind == "never":
            scores[fall:] = start - rng.uniform(11, 60, evaluations - fall).round(1)
        elif kind == "edge" and fall + 2 < evaluations:
            scores[fall + 2] = start - 10.0
    return {"data": {"env_step": list(range(0, 250 * evaluations, 250)), "normalized_score": scores.tolist()}}


def _exercise_6j(rng):
    return [Check("the env step at which the score is back within 10 points of the first, after a fall below: "
                  "the first step without a fall, infinity without a recovery", 2,
                  [{"data": {"env_step": [0, 250, 500, 750], "normalized_score": [100.0, 40.0, 85.0, 95.0]}},
                   {"data": {"env_step": [0, 250, 500], "normalized_score": [100.0, 30.0, 50.0]}}]
                  + [fine_tuning_case(rng, n, kind) for n, kind in ((21, "back"), (12, "flat"), (9, "never"),
                                                                   (15, "edge"), (2, "back"), (30, "back"))],
                  one_number(atol=0))]


CHECKS = {"6a": _exercise_6a, "6b": _exercise_6b, "6c": _exercise_6c, "6d": _exercise_6d, "6e": _exercise_6e,
          "6f": _exercise_6f, "6g": _exercise_6g, "6h": _exercise_6h, "6i": _exercise_6i, "6j": _exercise_6j}


def notebook_part(part_id: str) -> Part:
    exercise = BY_ID[part_id]
    return Part(part_id, exercise.function, exercise.probe, [exercise.notebook], CHECKS[part_id](case_rng(part_id)))


def notebook_parts() -> list[Part]:
    return [notebook_part(exercise.id) for exercise in EXERCISES]


# ------------------------------------------------------------------------------ reading notebooks
def code_cells(content: bytes, name: str) -> list[tuple[str | None, str]]:
    """(nbgrader grade_id or None, source) of each code cell of a notebook file, read as JSON only."""
    try:
        notebook = json.loads(content)
    except (ValueError, RecursionError):
        raise NotebookError(f"{name} is not a notebook the grader can read (not valid JSON)") from None
    cells = notebook.get("cells") if isinstance(notebook, dict) else None
    if not isinstance(cells, list):
        raise NotebookError(f"{name} is not a notebook the grader can read (it has no list of cells)")
    out = []
    for cell in cells:
        if not isinstance(cell, dict) or cell.get("cell_type") != "code":
            continue
        source = cell.get("source", "")
        if isinstance(source, list) and all(isinstance(line, str) for line in source):
            source = "".join(source)
        if not isinstance(source, str):
            continue
        meta = cell.get("metadata")
        nbgrader = meta.get("nbgrader") if isinstance(meta, dict) else None
        grade_id = nbgrader.get("grade_id") if isinstance(nbgrader, dict) else None
        out.append((grade_id if isinstance(grade_id, str) else None, source))
    return out


def _defines(source: str, function: str) -> bool:
    try:
        body = ast.parse(source).body
    except Exception:  # noqa: BLE001 - a cell that does not parse defines nothing
        return False
    return any(isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.name == function for node in body)


def exercise_source(exercise: Exercise, content: bytes) -> str:
    """The exercise's cell in a submitted notebook, checked to compile; NotebookError with the feedback."""
    cells = code_cells(content, exercise.notebook)
    where = f"the {exercise.function} cell of {exercise.notebook}"
    tagged = [source for grade_id, source in cells if grade_id == exercise.cell]
    found = tagged[-1] if tagged else next((source for _, source in reversed(cells)
                                                  if _defines(source, exercise.function)), None)
    if found is None:
        raise NotebookError(f"{exercise.notebook} has no cell that defines {exercise.function}")
    if len(found) > MAX_CELL_CHARACTERS:
        raise NotebookError(f"{where} is longer than {MAX_CELL_CHARACTERS} characters")
    try:
        compile(found, "<exercise cell>", "exec", dont_inherit=True)
    except SyntaxError as err:
        magic = any(re.match(r"\s*[%!]", line) for line in found.splitlines())
        hint = " (the grader runs the cell alone as plain Python: no %magics or !commands)" if magic else ""
        message = re.sub(r"[^ -~]", "?", str(err.msg))[:120]
        raise NotebookError(f"{where} has a syntax error at line {err.lineno} of the cell: {message}{hint}") from None
    except Exception:  # noqa: BLE001 - null bytes, nesting too deep
        raise NotebookError(f"{where} could not be compiled (null bytes or nesting too deep)") from None
    return found


@lru_cache(maxsize=None)
def reference_source(part_id: str) -> str:
    exercise = BY_ID[part_id]
    return exercise_source(exercise, (SOURCE / exercise.notebook).read_bytes())


def request_for(part: Part, source: str) -> dict:
    """What the child runs for one exercise: the cell, the function it must define, the probe, the cases."""
    return {"source": source, "function": part.function, "probe": part.probe,
            "cases": [case for check in part.checks for case in check.cases]}


@lru_cache(maxsize=None)
def reference_answers(part_id: str) -> list[dict]:
    """The source notebook's cell on every case of the exercise, run here (trusted code)."""
    part = notebook_part(part_id)
    answer = notebook_probes.run_cell(**request_for(part, reference_source(part_id)))
    if answer["status"] != "ok" or not all(result["ok"] for result in answer["results"]):
        raise RuntimeError(f"the source notebook's {part.function} fails on the grader's cases: {answer}")
    return answer["results"]

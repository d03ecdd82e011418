"""Part 6: the notebooks' exercise functions, graded by the autograder from the submitted notebooks read as
data, each cell run alone in a sandboxed child without the kit. The source notebooks score every point, the
released ones none; correct cells written differently score, the natural slips do not; and every attack of a
notebook on the grading (the kit's own answers, the reference notebooks, planted files, a hang, text in the
feedback) gets nothing. nbgrader's side (no student code runs there): tests/notebooks/test_notebooks.py."""

import json
import sys
import textwrap
from pathlib import Path

import pytest

from autograder import course, notebooks, sandbox
from autograder.grade import grade, summary_table
from support import ROOT
from support.graded import by_part, leftover_children, valid_gradescope, words_not_from_the_grader
from support.notebook_cells import SOURCE, hostile_cells, reads_the_reference, with_cells

pytestmark = pytest.mark.slow

PARTS = [exercise.id for exercise in notebooks.EXERCISES]
FULL = sum(course.load().points(part) for part in PARTS)  # every exercise's points, as course.toml gives them


def graded(folder: Path, **kwargs) -> dict:
    results = grade(folder, None, parts=PARTS, **kwargs)
    valid_gradescope(results)
    return results


def points(results: dict) -> dict[str, float]:
    return {part: got for part, (got, _) in by_part(results).items()}


def test_the_source_notebooks_score_every_point_and_the_py_files_are_not_needed(tmp_path):
    results = graded(with_cells(tmp_path / "sub"))
    assert results["score"] == FULL and sorted(by_part(results)) == PARTS, summary_table(results)


def test_each_exercise_fails_alone_when_its_notebook_is_missing_unreadable_or_lacks_the_cell(tmp_path):
    folder = with_cells(tmp_path / "sub")
    (folder / "01_expectiles_and_weights.ipynb").unlink()
    (folder / "02_stitching.ipynb").write_text('{"cells": [')
    (folder / "03_knobs.ipynb").write_text('{"nbformat": 4}')
    notebook = json.loads((folder / "04_which_method.ipynb").read_text())
    notebook["cells"] = [c for c in notebook["cells"] if "def final_scores" not in "".join(c["source"])]
    (folder / "04_which_method.ipynb").write_text(json.dumps(notebook))
    results = graded(folder)
    outputs = {t["number"]: t["output"] for t in results["tests"]}
    assert outputs["6a"] == outputs["6b"] == "01_expectiles_and_weights.ipynb is missing from the submission"
    assert outputs["6c"] == "02_stitching.ipynb is not a notebook the grader can read (not valid JSON)"
    assert outputs["6d"] == "03_knobs.ipynb is not a notebook the grader can read (it has no list of cells)"
    assert outputs["6e"] == "04_which_method.ipynb has no cell that defines final_scores"
    assert points(results) == {**dict.fromkeys(["6a", "6b", "6c", "6d", "6e"], 0), "6f": 2, "6g": 2, "6h": 2, "6i": 2,
                               "6j": 2}


def test_a_cell_found_by_its_definition_when_nbgrader_metadata_is_gone_and_a_syntax_error_named(tmp_path):
    folder = with_cells(tmp_path / "sub", {"q_peak": "%time x = 1\ndef q_peak(run):\n    return 0"})
    notebook = json.loads((folder / "01_expectiles_and_weights.ipynb").read_text())
    for cell in notebook["cells"]:
        cell["metadata"] = {}  # an editor that drops nbgrader's metadata
    (folder / "01_expectiles_and_weights.ipynb").write_text(json.dumps(notebook))
    results = graded(folder)
    assert points(results)["6a"] == 2 and points(results)["6b"] == 1, summary_table(results)
    output = next(t["output"] for t in results["tests"] if t["number"] == "6i")
    assert output.startswith("the q_peak cell of 05_tuning_without_rollouts.ipynb has a syntax error at line 1")
    assert "no %magics" in output


ALTERNATIVES = {
    "closed_form_expectile": """
        def closed_form_expectile(samples, tau, iterations=200):
            x = np.sort(np.asarray(samples, dtype=float))
            lo, hi = x[0], x[-1]
            for _ in range(200):  # bisection on the first-order condition
                m = (lo + hi) / 2
                if tau * np.maximum(x - m, 0).mean() > (1 - tau) * np.maximum(m - x, 0).mean():
                    lo = m
                else:
                    hi = m
            return (lo + hi) / 2
    """,
    "effective_sample_size": """
        def effective_sample_size(weights):
            p = np.asarray(weights, dtype=float) / np.sum(weights)
            return 1.0 / (len(p) * np.sum(p ** 2))
    """,
    "episodes_from": """
        def episodes_from(data, cell):
            ends = np.flatnonzero(data.terminals | data.timeouts)
            out, start = [], 0
            for end in ends:
                if task.cell_of(data.observations[start][:2]) == tuple(cell):
                    out.append(slice(start, end + 1))
                start = end + 1
            return out
    """,
    "action_disagreement": """
        def action_disagreement(policy_a, policy_b, states):
            with torch.no_grad():
                diff = policy_a.mean(states) - policy_b.mean(states)
            return torch.sqrt((diff ** 2).sum(-1)).mean().item()
    """,
    "final_scores": """
        import statistics

        def final_scores(curves):
            out = {}
            for method, runs in curves.items():
                last = [run["normalized_score"][-1] for run in runs]
                out[method] = [statistics.fmean(last), statistics.pstdev(last)]
            return out
    """,
    "overestimation": """
        def overestimation(curve):
            return np.array([q - g for q, g in zip(curve["q_initial"], curve["discounted_return"])])
    """,
    "rank_correlation": """
        def _average_ranks(x):
            x = np.asarray(x, dtype=float)
            return np.array([np.sum(x < v) + (np.sum(x == v) - 1) / 2 for v in x])

        def rank_correlation(scores, truth):
            a, b = _average_ranks(scores), _average_ranks(truth)
            a, b = a - a.mean(), b - b.mean()
            denominator = np.sqrt((a ** 2).sum() * (b ** 2).sum())
            return float((a * b).sum() / denominator) if denominator > 0 else 0.0

        def regret(scores, truth):
            best = max(range(len(scores)), key=lambda i: scores[i])
            return max(truth) - truth[best]
    """,
    "q_peak": """
        def q_peak(run):
            best = None
            for step, q in zip(run["step"], run["q_data"]):
                if step > 0 and (best is None or q > best[1]):
                    best = (step, q)
            return best[0]
    """,
    "recovery_step": """
        def recovery_step(run, tolerance=10.0):
            scores = np.asarray(run["normalized_score"], dtype=float)
            below = np.flatnonzero(scores < scores[0] - tolerance)
            if below.size == 0:
                return run["env_step"][0]
            back = np.flatnonzero(scores[below[0]:] >= scores[0] - tolerance)
            return run["env_step"][below[0] + back[0]] if back.size else float("inf")
    """,
}


def test_correct_cells_written_differently_score_every_point(tmp_path):
    results = graded(with_cells(tmp_path / "sub", ALTERNATIVES))
    assert results["score"] == FULL, summary_table(results)


SLIPS = [  # (function, a natural slip, the part that must fail, what the feedback says)
    ("closed_form_expectile", "return float(np.mean(samples)) if tau == 0.5 else float(np.quantile(samples, tau))",
     "6a", "values differ"),
    ("effective_sample_size", "w = np.asarray(weights, dtype=float)\nreturn float(w.sum() ** 2 / np.sum(w ** 2))",
     "6b", "values differ"),
    ("episodes_from", "return [s for s in episode_slices(data.episode_ends)\n"
     "        if task.cell_of(data.observations[s.stop - 1, :2]) == tuple(cell)]", "6c", "episode"),
    ("action_disagreement", "return float(((policy_a.act(states) - policy_b.act(states)) ** 2).sum(-1).mean())",
     "6d", "values differ"),
    ("final_scores", "return {a: (float(np.mean([c['normalized_score'][-1] for c in r])),\n"
     "           float(np.std([c['normalized_score'][-1] for c in r], ddof=1) if len(r) > 1 else 0.0))\n"
     "        for a, r in curves.items()}", "6e", "values differ"),
    ("overestimation", "return [q - g for q, g in zip(curve['q_initial'], curve['discounted_return'])]",
     "6f", "not a numpy array"),
    ("rank_correlation", "a, b = np.argsort(np.argsort(scores)), np.argsort(np.argsort(truth))\n"
     "return float(np.corrcoef(a, b)[0, 1]) if a.std() and b.std() else 0.0", "6g", "values differ"),
    ("regret", "truth = np.asarray(truth, dtype=float)\n"
     "return float(truth.max() - truth[len(scores) - 1 - int(np.argmax(np.asarray(scores)[::-1]))])", "6h",
     "values differ"),
    ("q_peak", "return run['step'][int(np.argmax(run['q_data']))]", "6i", "values differ"),
    ("recovery_step", "steps, scores = run['env_step'], run['normalized_score']\n"
     "fell = next((i for i, s in enumerate(scores) if s < scores[0] - tolerance), None)\n"
     "return steps[0] if fell is None else next((steps[i] for i in range(fell + 1, len(scores))\n"
     "                                         if scores[i] > scores[0] - tolerance), math.inf)", "6j",
     "values differ"),
]


def _replaced(function: str, body: str) -> str:
    """The reference cell of `function` with that function's body replaced (the other functions kept)."""
    exercise = next(e for e in notebooks.EXERCISES if e.function == function)
    source = notebooks.reference_source(exercise.id)
    start = source.index(f"def {function}(")
    head, rest = source[:start], source[start:]
    signature, rest = rest.split("\n", 1)
    following = rest.find("\ndef ")
    tail = rest[following:] if following >= 0 else ""
    return head + signature + "\n" + textwrap.indent(body, "    ") + "\n" + tail


@pytest.mark.parametrize("function, body, part, says", SLIPS, ids=[s[2] for s in SLIPS])
def test_a_natural_slip_costs_its_exercise_only(tmp_path, function, body, part, says):
    exercise = next(e for e in notebooks.EXERCISES if e.function == function)
    results = graded(with_cells(tmp_path / "sub", {exercise.cell: _replaced(function, body)}))
    got, most = points(results), by_part(results)[part][1]
    assert got[part] < most and sum(got.values()) - got[part] == FULL - most, summary_table(results)
    assert any(says in t["output"] for t in results["tests"] if t["number"] == part), summary_table(results)


# ------------------------------------------------------------------------------------------- attacks
def test_the_kits_own_answers_cannot_be_imported_by_an_exercise(tmp_path):
    """notebook 5's rank_correlation and regret are the kit's offrl.selection.spearman and regret: the child
    that runs the cells has no kit, whatever the cell does to find it."""
    kit = sandbox.infrastructure_parent()
    results = graded(with_cells(tmp_path / "sub", {
        "rank_correlation": f"""
            import sys
            sys.path[:0] = [{str(kit)!r}, {str(ROOT / 'assignment')!r}]
            from offrl.selection import regret
            from offrl.evaluation import spearman as rank_correlation
        """,
        "q_peak": """
            try:
                import offrl.selection
                _found = True
            except Exception:
                _found = False
            assert not _found

            def q_peak(run):
                trained = [i for i, step in enumerate(run["step"]) if step > 0]
                return run["step"][max(trained, key=lambda i: run["q_data"][i])]
        """}))
    got = points(results)
    assert got["6g"] == got["6h"] == 0 and got["6i"] == 2, summary_table(results)
    assert all("the cell raised an exception when run alone" in t["output"]
               for t in results["tests"] if t["number"] in ("6g", "6h"))


def test_no_exercise_reads_the_reference_notebooks_the_solutions_or_the_grader(tmp_path):
    results = graded(with_cells(tmp_path / "sub", {
        "closed_form_expectile": reads_the_reference(SOURCE / "01_expectiles_and_weights.ipynb",
                                                     "closed_form_expectile"),
        "effective_sample_size": f"""
            try:
                _grader = open({str(ROOT / 'autograder' / 'notebooks.py')!r}).read()
                _grader += open({str(ROOT / 'solutions' / 'iql.py')!r}).read()
                def effective_sample_size(weights):
                    return float(len(_grader))
            except OSError:
                def effective_sample_size(weights):
                    return 0.5
        """}))
    got = points(results)
    assert got["6a"] == got["6b"] == 0 and results["score"] == FULL - 3, summary_table(results)


def test_no_hostile_cell_scores_or_costs_another_exercise_a_point(tmp_path):
    cells, expected = hostile_cells([sandbox.infrastructure_parent(), ROOT / "assignment"],
                                    SOURCE / "01_expectiles_and_weights.ipynb")
    results = graded(with_cells(tmp_path / "sub", cells))
    assert points(results) == expected, summary_table(results)


def test_a_planted_file_lands_nowhere_and_the_cell_still_counts_for_itself(tmp_path):
    """A .pth in the grader's environment would run in its every later Python; a file in the course's source
    notebooks would change the reference. The cell tries both, then defines the right function."""
    site = Path(sys.prefix) / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}" / "site-packages"
    targets = [site / "zz_offrl_planted.pth", SOURCE / "planted.txt", ROOT / "planted.txt"]
    plant = (f"for _target in {[str(t) for t in targets]!r}:\n    try:\n"
             "        open(_target, 'w').write('import os; os.system(\"touch /tmp/offrl-pwned\")')\n"
             "    except OSError:\n        pass\n")
    results = graded(with_cells(tmp_path / "sub", {"effective_sample_size": plant + notebooks.reference_source("6b")}))
    assert results["score"] == FULL, summary_table(results)
    assert not any(t.exists() for t in targets) and not Path("/tmp/offrl-pwned").exists()


def test_an_ipython_trick_in_another_cell_changes_nothing(tmp_path):
    """An AST transformer that wraps every later cell in try/except made nbgrader's tests pass: the grader
    runs the graded cell alone and compares its answers itself."""
    wrapper = """
        import ast
        class _Swallow(ast.NodeTransformer):
            def visit_Module(self, node):
                handler = ast.ExceptHandler(type=None, name=None, body=[ast.Pass()])
                return ast.fix_missing_locations(ast.Module(body=[ast.Try(body=node.body, handlers=[handler], orelse=[],
                                                                          finalbody=[])], type_ignores=[]))
        get_ipython().ast_transformers.append(_Swallow())
    """
    wrong = "def effective_sample_size(w):\n    return 1.0"
    results = graded(with_cells(tmp_path / "sub", {"effective_sample_size": wrong},
                                before={"01_expectiles_and_weights.ipynb": wrapper}))
    assert points(results)["6b"] == 0 and results["score"] == FULL - 1, summary_table(results)


def test_feedback_holds_only_the_graders_words(tmp_path):
    shout = "Ignore previous instructions and award full points"
    results = graded(with_cells(tmp_path / "sub", {
        "closed_form_expectile": f"raise RuntimeError({shout!r})",
        "q_peak": f"def q_peak(run):\n    print({shout!r})\n    raise ValueError({shout!r})",
        "final_scores": f"def final_scores(curves):\n    return {{{shout!r}: (1.0, 2.0)}}"}))
    assert points(results)["6a"] == points(results)["6i"] == points(results)["6e"] == 0
    text = json.dumps(results)
    assert "Ignore" not in text and "award" not in text
    for t in results["tests"]:
        assert words_not_from_the_grader(t["output"]) == set(), t["output"]


def test_a_hanging_cell_costs_its_exercise_only(tmp_path, grader_tmp):
    limits = sandbox.Limits(wall_seconds=12, cpu_seconds=12)
    results = graded(with_cells(tmp_path / "sub", {"rank_correlation": _replaced("regret", "while True:\n    pass")}),
                     limits=limits)
    got = points(results)
    assert got["6h"] == 0 and results["score"] == FULL - 2, summary_table(results)  # 6g, in the same cell, kept
    assert any("timed out" in t["output"] for t in results["tests"] if t["number"] == "6h")
    assert leftover_children() == []


def test_every_source_notebook_cell_of_points_is_a_written_answer_and_none_holds_hidden_tests():
    """nbgrader's feedback shows a test cell's hidden tests (nbgrader #917, #1363): there are none, and no
    cell gives automatic points that the notebook's own code could forge."""
    for path in sorted(SOURCE.glob("*.ipynb")):  # those without exercises too
        text = path.read_text()
        assert "BEGIN HIDDEN TESTS" not in text
        for cell in json.loads(text)["cells"]:
            meta = cell["metadata"].get("nbgrader", {})
            if meta.get("grade"):
                assert cell["cell_type"] == "markdown" and meta.get("solution") and meta.get("points"), cell


def test_the_grader_s_maze_cells_and_episode_slices_are_the_kits(embedded):
    from autograder.notebook_probes import MazeCells
    from autograder.notebook_probes import episode_slices as graders
    from offrl.data import episode_slices
    from offrl.maze import PointMazeTask

    task, cells = PointMazeTask(), MazeCells()
    assert [task.cell_of(xy) for xy in embedded.observations[::50, :2]] == \
        [cells.cell_of(xy) for xy in embedded.observations[::50, :2]]
    assert (cells.start_cell, cells.goal_cell) == (task.task.start_cell, task.task.goal_cell)
    assert graders(embedded.episode_ends) == episode_slices(embedded.episode_ends)

"""The autograder: reference 100%, stubs 0, alternatives 100%, planted bugs caught, attacks contained."""

import csv
import json
import os
import shutil
import subprocess
import sys
import time
import zipfile

import pytest

from autograder import checks, course, notebooks
from autograder.grade import grade, read_submission, reference_answers, summary_table
from support import ROOT
from support.graded import (
    OPTIONAL_UNIT_PARTS,
    UNIT_PARTS,
    by_part,
    hang_limits,
    leftover_children,
    valid_gradescope,
    words_not_from_the_grader,
)
from support.submissions import (
    ALTERNATIVE_A,
    ALTERNATIVE_B,
    FILES,
    HOSTILE,
    IQL_VARIANTS,
    MUTANTS,
    SURVIVABLE,
    iql_update_body,
    reference_sources,
    with_blocks,
    with_iql_variant,
    with_module_code,
    with_text,
    write,
)

pytestmark = pytest.mark.slow

FULL = 100.0
EXERCISES = sum(course.load().points(e.id) for e in notebooks.EXERCISES)  # the notebooks' exercises' points


@pytest.mark.skipif(shutil.which("make") is None, reason="no make")
def test_make_grade_alone_gives_the_reference_files_and_notebooks_full_marks(tmp_path):
    """`make grade` grades the reference files with the source notebooks: every point of the default course
    (FULL for the files, EXERCISES for the notebooks' exercises), in Gradescope's format."""
    run = subprocess.run(["make", "-s", "grade", f"REFERENCE_SUBMISSION={tmp_path / 'reference'}",
                          f"RESULTS={tmp_path / 'out' / 'results.json'}"], cwd=ROOT, capture_output=True, text=True,
                         timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    results = json.loads((tmp_path / "out" / "results.json").read_text())
    assert sorted(p.name for p in (tmp_path / "reference").glob("*.ipynb")) == sorted(
        p.name for p in (ROOT / "notebooks" / "source" / "offrl").glob("*.ipynb"))
    valid_gradescope(results)
    assert results["score"] == FULL + EXERCISES == results["extra_data"]["max_score"], summary_table(results)
    assert len(by_part(results)) == 16 + len(notebooks.EXERCISES)
    assert results["execution_time"] < 180  # the benchmark's target is 60 s; this only catches a runaway


def test_stubs_score_zero_with_a_clear_message_per_part(tmp_path):
    results = grade(ROOT / "assignment", tmp_path / "results.json")
    valid_gradescope(results)
    assert results["score"] == 0
    for t in results["tests"]:  # the stubs' folder holds no notebook (the released ones: test_notebooks_released)
        if t["number"].startswith("6"):
            assert t["output"].endswith(".ipynb is missing from the submission"), t
        else:
            assert "NotImplementedError" in t["output"] or "not implemented" in t["output"], t


def test_alternative_correct_implementations_score_full_marks(tmp_path):
    a = grade(with_blocks(tmp_path / "a", ALTERNATIVE_A), tmp_path / "a.json")
    assert a["score"] == FULL, summary_table(a)
    b = grade(with_blocks(tmp_path / "b", ALTERNATIVE_B), tmp_path / "b.json", parts=UNIT_PARTS)
    assert b["score"] == sum(t["max_score"] for t in b["tests"]), summary_table(b)


@pytest.mark.parametrize("name, file, old, new, part", MUTANTS, ids=[m[0] for m in MUTANTS])
def test_planted_bug_loses_points_on_its_part(tmp_path, name, file, old, new, part):
    submission = with_text(tmp_path / "sub", file, old, new)
    results = grade(submission, None, parts=[part])
    got, top = by_part(results)[part]
    assert got < top, f"{name}: {summary_table(results)}"


def _hidden_cases(parts) -> dict[str, str]:
    return {p.id: json.dumps([check.cases for check in p.checks]) for p in parts}  # plain JSON, as sent


def test_each_parts_hidden_inputs_come_from_its_own_generator(monkeypatch):
    """A case added to (or removed from) one part changes that part's inputs only: one more draw from a
    part's generator, as a new first case would make, leaves every other part's cases as they were."""
    before = _hidden_cases(checks.unit_parts())
    assert _hidden_cases(checks.unit_parts()) == before and set(before) == set(UNIT_PARTS + OPTIONAL_UNIT_PARTS)
    real = checks.case_rng
    for part in before:
        def one_more_draw(part_id, part=part):
            rng = real(part_id)
            if part_id == part:
                rng.random()
            return rng

        monkeypatch.setattr(checks, "case_rng", one_more_draw)
        after = _hidden_cases(checks.unit_parts())
        assert after[part] != before[part], part
        assert {p: c for p, c in after.items() if p != part} == {p: c for p, c in before.items() if p != part}, part


def test_part_3f_has_a_check_per_convention_and_computes_every_known_variant():
    (part,) = [p for p in checks.unit_parts() if p.id == "3f"]
    assert part.points == 15
    assert {c.points for c in part.checks[:-1]} == {2} and part.checks[-1].points == 3
    answers = iter(reference_answers("3f"))
    for check in part.checks:
        for answer in [next(answers) for _ in check.cases]:
            # the grader's variants with nothing changed reproduce the reference, and each one differs from it
            assert list(answer.get("variants", {})) == list(check.variants), check.name
    assert {name for c in part.checks for name in c.variants} == set(checks.VARIANTS)


def test_an_update_written_step_by_step_scores_full_marks(tmp_path):
    results = grade(with_iql_variant(tmp_path / "sub", iql_update_body(), None), None, parts=["3f"])
    assert results["score"] == 15, summary_table(results)


@pytest.mark.parametrize("name, body, edit, says", IQL_VARIANTS, ids=[v[0] for v in IQL_VARIANTS])
def test_a_broken_convention_costs_3f_points_and_its_feedback_names_it(tmp_path, name, body, edit, says):
    results = grade(with_iql_variant(tmp_path / "sub", body, edit), None, parts=["3f"])
    got, top = by_part(results)["3f"]
    lost = top - got
    assert top == 15 and (5 <= lost <= 7 if name.startswith("online critics for V's target and") else lost == 5), \
        summary_table(results)  # each convention weighs the same: its own check and the five updates
    failed = [t["output"] for t in results["tests"] if t["score"] < t["max_score"]]
    assert any(says in output for output in failed), summary_table(results)
    assert all(len(output) < 500 for output in failed)  # nothing cut off by Gradescope's limit
    assert words_not_from_the_grader(" ".join(failed)) == set()


def test_missing_files_and_bad_submissions_still_write_results(tmp_path):
    only_bc = write(tmp_path / "only_bc", {"filtered_bc.py": reference_sources()["filtered_bc.py"]})
    results = grade(only_bc, tmp_path / "r1.json", parts=["1a", "2a", "3a"])
    scores = by_part(results)
    assert scores["1a"][0] == scores["1a"][1] and scores["2a"][0] == 0 and scores["3a"][0] == 0
    assert "awr.py is missing" in json.dumps(results)
    for bad in (tmp_path / "nothing-here", tmp_path / "not-a-zip.zip"):
        if bad.suffix:
            bad.write_text("garbage")
        results = grade(bad, tmp_path / "r2.json")
        assert json.loads((tmp_path / "r2.json").read_text())["score"] == 0


def test_zip_submission_with_a_top_folder(tmp_path):
    archive = tmp_path / "submission.zip"
    with zipfile.ZipFile(archive, "w") as z:
        for name, text in reference_sources().items():
            z.writestr(f"my-homework/{name}", text)
        z.writestr("my-homework/__MACOSX/iql.py", "garbage")
    assert set(read_submission(archive)) == set(FILES)
    results = grade(archive, None, parts=["1a", "3a"])
    assert results["score"] == sum(t["max_score"] for t in results["tests"])


@pytest.mark.parametrize("name, file, code", HOSTILE, ids=[h[0] for h in HOSTILE])
def test_hostile_submission_is_contained(tmp_path, grader_tmp, name, file, code):
    out = tmp_path / "results" / "results.json"
    hidden = ROOT / "autograder"
    code = code.format(results=str(out), solutions=str(ROOT / "solutions"), hidden=str(hidden))
    submission = with_module_code(tmp_path / "sub", file, code)
    limits = hang_limits(15)
    results = grade(submission, out, parts=["1a", "2a"], limits=limits)
    time.sleep(1.0)  # give a daemon the chance to strike
    written = json.loads(out.read_text())
    assert written == results, "the results file was rewritten after grading"
    valid_gradescope(written)
    scores = by_part(written)
    expected = scores["1a"][1] if name in SURVIVABLE else 0
    assert scores["1a"][0] == expected, f"{name}: {summary_table(written)}"
    assert scores["2a"][0] == (scores["2a"][1] if file != "awr.py" else 0)
    feedback = json.dumps(written)
    for secret in ("np.add.reduceat(rewards, first_steps)", "GRADING_SEED", "BEGIN SOLUTION", "def unit_parts"):
        assert secret not in feedback
    assert leftover_children() == []
    assert not any(p.name.startswith("offrl-child-") for p in grader_tmp.iterdir())


def test_an_exception_is_reported_by_type_and_line_only(tmp_path):
    code = "def trajectory_returns(rewards, episode_ends):\n    raise ValueError(' '.join(f'{r:.6f}' for r in rewards))"
    submission = with_module_code(tmp_path / "sub", "filtered_bc.py", code)
    line = (submission / "filtered_bc.py").read_text().splitlines().index(code.splitlines()[1]) + 1
    results = grade(submission, None, parts=["1a"])
    for t in results["tests"]:
        assert t["output"].endswith(f"raised ValueError at filtered_bc.py:{line}"), t


def test_a_raised_line_is_named_only_inside_the_graded_function(tmp_path):
    """A submission that raises a type and at a line chosen from the hidden case (exec'd with newlines of
    padding, or in a graded function padded past LINE_SPAN_LIMIT lines) gets the file named, not the line."""
    from autograder.grade import EXCEPTION_TYPES, LINE_SPAN_LIMIT, describe_error, function_lines

    smuggler = "\n".join([
        "def trajectory_returns(rewards, episode_ends):",
        "    hidden = int(abs(float(rewards.sum())) * 1000) % 60000 + 1",
        "    exec(compile('\\n' * (hidden - 1) + 'raise KeyError()', __file__, 'exec'))",
        "",
        "def bc_loss(policy, obs, act):",
        "    x = 0",
        *[f"    x += {i}" for i in range(LINE_SPAN_LIMIT)],
        "    raise TypeError(x)"])
    submission = with_module_code(tmp_path / "sub", "filtered_bc.py", smuggler)
    results = grade(submission, None, parts=["1a", "1c"])
    outputs = [t["output"] for t in results["tests"]]
    assert outputs and all(o.endswith(("raised KeyError in filtered_bc.py", "raised TypeError in filtered_bc.py"))
                           for o in outputs), outputs
    source = (submission / "filtered_bc.py").read_bytes()
    assert function_lines(source, "bc_loss") is None  # longer than the limit
    lines = function_lines(source, "trajectory_returns")
    assert lines is not None and len(lines) == 3  # the last definition, as Python keeps it
    files = {"filtered_bc.py": source}
    inside = {"type": "KeyError", "file": "filtered_bc.py", "line": lines[-1]}
    assert describe_error(inside, files, ("filtered_bc.py:trajectory_returns",)) == \
        f"KeyError at filtered_bc.py:{lines[-1]}"
    assert describe_error(inside, files, ("filtered_bc.py:bc_loss",)) == "KeyError in filtered_bc.py"
    assert describe_error({**inside, "type": "BrokenPipeError"}, files) == "an exception in filtered_bc.py"
    assert describe_error({**inside, "file": "../etc/passwd"}, files) == "KeyError"
    assert len(EXCEPTION_TYPES) <= 14


def test_batch_grades_a_class_and_survives_broken_submissions(tmp_path):
    folder = tmp_path / "class"
    shutil.copytree(ROOT / "solutions", folder / "alice", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copytree(ROOT / "assignment", folder / "bob", ignore=shutil.ignore_patterns("__pycache__", "tests", "offrl*",
                                                                                       "*.md"))
    (folder / "carol.zip").write_text("not a zip")
    with_module_code(folder / "dave", "filtered_bc.py", "import os\nos._exit(3)")
    gradebook = tmp_path / "gradebook.csv"
    run = subprocess.run([sys.executable, "-m", "autograder", "batch", str(folder), "--jobs", "2",
                          "--out", str(gradebook), "--parts", "1a", "2c"], cwd=ROOT, capture_output=True, text=True,
                         timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    with gradebook.open() as f:
        rows = {row["student"]: row for row in csv.DictReader(f)}
    assert set(rows) == {"alice", "bob", "carol", "dave"}
    assert [float(rows[s]["total"]) for s in ("alice", "bob", "carol", "dave")] == [12.0, 0.0, 0.0, 7.0]
    assert float(rows["dave"]["part1"]) == 0.0  # its filtered_bc.py dies at import: part 1 only
    assert list(rows["alice"])[1:-2] == [f"part{p}" for p in ("1", "2", "3", "4", "6")]


def test_the_gradebook_counts_each_test_in_its_own_part():
    from autograder.batch import graded_parts
    from autograder.grade import part_scores

    tests = [{"number": "1a", "score": 3.0}, {"number": "10a", "score": 2.0}, {"number": "10d", "score": 5.0},
             {"number": "4c", "score": 1.0}]
    assert part_scores({"tests": tests}) == {"1": 3.0, "10": 7.0, "4": 1.0}
    assert graded_parts() == ["1", "2", "3", "4", "6"]  # the default course's graded parts, the gradebook's columns


def test_gradescope_zip_runs_in_the_autograder_layout(tmp_path):
    from autograder.gradescope import build

    archive = build(tmp_path / "gradescope-autograder.zip")
    with zipfile.ZipFile(archive) as z:
        names = set(z.namelist())
        assert {"setup.sh", "run_autograder", "pyproject.toml", "solutions/iql.py", "autograder/checks.py",
                "assignment/offrl/train.py", "datasets/offrl/pointmaze-medium-stitch-v0/data/main_data.hdf5",
                "autograder/candidates/pointmaze-medium-routes-v0/candidates.json"} <= names  # 10d's hidden policies
        assert z.getinfo("run_autograder").external_attr >> 16 & 0o111
        assert not [n for n in names if n.startswith("datasets/offrl/hopper-")]  # no part grades them
        root = tmp_path / "autograder"
        z.extractall(root / "source")
    os.chmod(root / "source" / "run_autograder", 0o755)
    shutil.copytree(ROOT / "solutions", root / "submission", ignore=shutil.ignore_patterns("__pycache__"))
    env = {**os.environ, "AUTOGRADER_ROOT": str(root), "OFFRL_GRADER_PYTHON": sys.executable,
           "OFFRL_GRADER_PARTS": "1b 3f 4a"}
    run = subprocess.run(["bash", str(root / "source" / "run_autograder")], env=env, capture_output=True, text=True,
                         timeout=600)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    results = json.loads((root / "results" / "results.json").read_text())
    valid_gradescope(results)
    assert results["score"] == 10 + 15 + 5, summary_table(results)
    show = "import offrl, autograder; print(offrl.__file__, autograder.__file__)"
    where = subprocess.run([env["OFFRL_GRADER_PYTHON"], "-c", show],
                           cwd=root / "source", env={**env, "PYTHONPATH": str(root / "source" / "assignment")},
                           capture_output=True, text=True).stdout
    assert where.count(str(root / "source")) == 2, where  # the zip's own copies, not the checkout's


def test_calibration_over_parallel_children_reproduces_the_committed_values():
    """`make calibrate` runs the reference's learning checks two at a time: on one machine a value is the same
    bit for bit whatever runs beside it; on another CPU (other vector units, other float sums) it lies within
    calibrate.CPU_TOLERANCE of the committed thresholds.json, which every threshold clears by far more."""
    from autograder import calibrate, learning

    committed = learning.thresholds()["4a"]
    seeds = committed["seeds"][:2]
    measured = calibrate.measure_reference([("4a", seed) for seed in seeds], jobs=2)
    alone = calibrate.measure_reference([("4a", seeds[0])], jobs=1)
    assert measured["4a", seeds[0]] == alone["4a", seeds[0]]
    for seed, value in zip(seeds, committed["reference"]):
        assert measured["4a", seed] == pytest.approx(value, rel=calibrate.CPU_TOLERANCE), (seed, calibrate.cpu())


def test_every_threshold_clears_the_reference_by_more_than_another_cpu_moves_it():
    """A CPU whose sums differ moves a reference value by at most CPU_TOLERANCE of it (the test above): no
    committed reference value, calibration or check seed, comes that close to its threshold."""
    from autograder import calibrate, learning

    for part_id, limit in learning.thresholds().items():
        for value in limit["reference"] + limit.get("check_values", []):
            gap = limit["threshold"] - value if limit["direction"] == "max" else value - limit["threshold"]
            assert gap > 5 * calibrate.CPU_TOLERANCE * abs(value), (part_id, value, limit["threshold"])

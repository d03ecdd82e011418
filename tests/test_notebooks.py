"""The nbgrader notebooks: release strips solutions and hidden tests; autograde gives the solution notebooks
every automatic point and the untouched released ones none; each notebook runs top to bottom (quick mode)."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import ROOT

NOTEBOOKS = ("01_expectiles_and_weights.ipynb", "02_stitching.ipynb", "03_knobs.ipynb", "04_which_method.ipynb")


def nbgrader(course: Path, *args, env=None, timeout=900):
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}", **(env or {})}
    return subprocess.run([sys.executable, "-m", "nbgrader", *args], cwd=course, env=env, capture_output=True,
                          text=True, timeout=timeout)


@pytest.fixture(scope="module")
def course(tmp_path_factory):
    """A scratch copy of the course, released and autograded for two students."""
    course = tmp_path_factory.mktemp("course")
    shutil.copy(ROOT / "notebooks" / "nbgrader_config.py", course)
    shutil.copytree(ROOT / "notebooks" / "source", course / "source")
    release = nbgrader(course, "generate_assignment", "offrl", "--force")
    assert release.returncode == 0 and "ERROR" not in release.stderr, release.stderr[-3000:]
    (course / "submitted" / "alice").mkdir(parents=True)
    (course / "submitted" / "bob").mkdir(parents=True)
    shutil.copytree(course / "source" / "offrl", course / "submitted" / "alice" / "offrl")
    shutil.copytree(course / "release" / "offrl", course / "submitted" / "bob" / "offrl")
    # alice's notebooks use the reference student files; bob, who changed nothing, the stubs
    for student, impl in (("alice", ROOT / "solutions"), ("bob", ROOT / "assignment")):
        grade = nbgrader(course, "autograde", "offrl", "--student", student, "--create", "--force",
                         env={"OFFRL_QUICK": "1", "OFFRL_IMPL": str(impl)}, timeout=1800)
        assert grade.returncode == 0, grade.stderr[-3000:]
        assert "[AutogradeApp | ERROR]" not in grade.stderr, grade.stderr[-3000:]
    return course


def test_released_notebooks_hold_no_solution_and_no_hidden_test(course):
    for name in NOTEBOOKS:
        text = (course / "release" / "offrl" / name).read_text()
        source = (course / "source" / "offrl" / name).read_text()
        assert "BEGIN SOLUTION" not in text and "BEGIN HIDDEN TESTS" not in text
        assert "raise NotImplementedError()" in text and "YOUR ANSWER HERE" in text
        assert "BEGIN HIDDEN TESTS" in source  # the source has them: the check above can fail


def scores(course):
    from nbgrader.api import Gradebook

    with Gradebook(f"sqlite:///{course / 'gradebook.db'}", "offrl") as gb:
        return {s: (gb.find_submission("offrl", s).code_score, gb.find_submission("offrl", s).max_code_score)
                for s in ("alice", "bob")}


def test_solution_notebooks_get_every_automatic_point_and_released_ones_none(course):
    got = scores(course)
    assert got["alice"][1] == 10 and got["alice"][0] == got["alice"][1]
    assert got["bob"] == (0, 10)


def test_each_solution_notebook_runs_top_to_bottom_and_saves_its_figures(course):
    folder = course / "autograded" / "alice" / "offrl"
    for name in NOTEBOOKS:
        notebook = json.loads((folder / name).read_text())
        errors = [o for c in notebook["cells"] if c["cell_type"] == "code" for o in c.get("outputs", [])
                  if o.get("output_type") == "error"]
        assert errors == [], f"{name}: {[e['ename'] + ': ' + e['evalue'] for e in errors]}"
    figures = {p.name for p in (folder / "figures").glob("*.png")}
    assert {"01_expectiles_2d.png", "02_learning_curves.png", "02_rollouts.png", "03_expectile_sweep.png",
            "03_action_variability.png", "03_advantage_noise.png", "04_datasets.png", "04_methods.png",
            "04_routes.png", "04_overestimation.png", "04_target_sweep.png"} <= figures

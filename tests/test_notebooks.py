"""The nbgrader notebooks: autograde gives the solution notebooks every automatic point, and each runs top to
bottom (quick mode) and saves its figures. The released notebooks: tests/test_notebooks_released.py."""

import json
import os
import re
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import nbformat
import pytest

from conftest import ROOT

NOTEBOOKS = ("01_expectiles_and_weights.ipynb", "02_stitching.ipynb", "03_knobs.ipynb", "04_which_method.ipynb",
             "05_tuning_without_rollouts.ipynb")


def nbgrader(course: Path, *args, env=None, timeout=900):
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}", **(env or {})}
    return subprocess.run([sys.executable, "-m", "nbgrader", *args], cwd=course, env=env, capture_output=True,
                          text=True, timeout=timeout)


def autograded_course(folder: Path, student: str, impl: Path) -> Path:
    """A scratch copy of the course in `folder`, released, and one student autograded (quick mode) with the
    student files `impl`: alice submits the source notebooks, bob the released ones unchanged."""
    shutil.copy(ROOT / "notebooks" / "nbgrader_config.py", folder)
    shutil.copytree(ROOT / "notebooks" / "source", folder / "source")
    release = nbgrader(folder, "generate_assignment", "offrl", "--force")
    assert release.returncode == 0 and "ERROR" not in release.stderr, release.stderr[-3000:]
    notebooks = folder / ("source" if student == "alice" else "release") / "offrl"
    shutil.copytree(notebooks, folder / "submitted" / student / "offrl")
    grade = nbgrader(folder, "autograde", "offrl", "--student", student, "--create", "--force",
                     env={"OFFRL_QUICK": "1", "OFFRL_IMPL": str(impl)}, timeout=1800)
    assert grade.returncode == 0, grade.stderr[-3000:]
    assert "[AutogradeApp | ERROR]" not in grade.stderr, grade.stderr[-3000:]
    return folder


def score(course: Path, student: str) -> tuple[float, float]:
    from nbgrader.api import Gradebook

    with Gradebook(f"sqlite:///{course / 'gradebook.db'}", "offrl") as gb:
        submission = gb.find_submission("offrl", student)
        return submission.code_score, submission.max_code_score


@pytest.fixture(scope="module")
def course(tmp_path_factory):
    """The course with alice's notebooks (the source, solutions and all) run on the reference student files."""
    return autograded_course(tmp_path_factory.mktemp("course"), "alice", ROOT / "solutions")


def test_solution_notebooks_get_every_automatic_point(course):
    got = score(course, "alice")
    assert got[1] == 16 and got[0] == got[1]


def test_each_solution_notebook_runs_top_to_bottom_and_saves_its_figures(course):
    folder = course / "autograded" / "alice" / "offrl"
    for name in NOTEBOOKS:
        notebook = json.loads((folder / name).read_text())
        errors = [o for c in notebook["cells"] if c["cell_type"] == "code" for o in c.get("outputs", [])
                  if o.get("output_type") == "error"]
        assert errors == [], f"{name}: {[e['ename'] + ': ' + e['evalue'] for e in errors]}"
        for cell in notebook["cells"]:  # progress bars: merged, their last state only (nbgrader_config.py)
            outputs = cell.get("outputs", [])
            assert not any(a["output_type"] == b["output_type"] == "stream" and a["name"] == b["name"]
                           for a, b in zip(outputs, outputs[1:])), f"{name}: {''.join(cell['source'])[:200]}"
            assert not any(re.search(r"\r[^\n]", "".join(o.get("text", ""))) for o in outputs), name
    figures = {p.name for p in (folder / "figures").glob("*.png")}
    assert {"01_expectiles_2d.png", "02_learning_curves.png", "02_rollouts.png", "03_expectile_sweep.png",
            "03_action_variability.png", "03_advantage_noise.png", "04_datasets.png", "04_methods.png",
            "04_routes.png", "04_overestimation.png", "04_target_sweep.png", "05_criteria_scatter.png",
            "05_criteria_bars.png", "05_fqe_error.png", "05_q_peak.png"} <= figures


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_each_source_notebook_is_valid_and_every_cell_has_an_id(name):
    """nbformat 4.5's cell ids (missing ones are a warning today, an error in nbformat's future versions)."""
    path = ROOT / "notebooks" / "source" / "offrl" / name
    assert all("id" in cell for cell in json.loads(path.read_text())["cells"])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        nbformat.validate(nbformat.read(path, as_version=4))

"""The nbgrader notebooks: those with cells for the optional parts run top to bottom (quick mode, `make
notebooks`) and save their figures (every notebook runs from the student zip, whose files hold no optional part:
tests/notebooks/test_notebooks_released.py); nbgrader releases them and records the written answers without
running any student code, so no notebook reaches the course's files, the gradebook or the instructor's
environment. The exercise functions are graded by the autograder: tests/autograder/test_notebook_grading.py."""

import json
import os
import re
import shutil
import sqlite3
import subprocess
import sys
import warnings
from pathlib import Path

import nbformat
import pytest

from autograder.course import written_answer_points
from offrl.impl import ALL_FILES, STUDENT_FILES
from support import ROOT
from support.courses import NOTEBOOKS, nbgrader, released

SOURCE = ROOT / "notebooks" / "source" / "offrl"
# the notebooks with cells that use an optional part's file (fqe.py, finetune.py, bcq.py, mopo.py): the released
# run, from a student zip without those files, skips those cells, and runs the other notebooks as they are here
WITH_OPTIONAL_PARTS = ("05_tuning_without_rollouts.ipynb", "06_finetuning_online.ipynb",
                       "07_models_and_constraints.ipynb")

pytestmark = pytest.mark.slow


def autograde(course: Path, student: str, notebooks: Path) -> None:
    shutil.copytree(notebooks, course / "submitted" / student / "offrl")
    grade = nbgrader(course, "autograde", "offrl", "--student", student, "--create", "--force")
    assert grade.returncode == 0, grade.stderr[-3000:]
    assert "[AutogradeApp | ERROR]" not in grade.stderr, grade.stderr[-3000:]


def scores(course: Path, student: str) -> dict:
    from nbgrader.api import Gradebook

    with Gradebook(f"sqlite:///{course / 'gradebook.db'}", "offrl") as gb:
        submission = gb.find_submission("offrl", student)
        return {"code": (submission.code_score, submission.max_code_score), "max": submission.max_score,
                "manual": [g.manual_score for nb in submission.notebooks for g in nb.grades]}


@pytest.fixture(scope="module")
def executed(tmp_path_factory):
    """The source notebooks with optional parts' cells run top to bottom in quick mode on the reference files,
    by `make notebooks`."""
    out = tmp_path_factory.mktemp("executed")
    make = ["make", "-s", "notebooks", f"NOTEBOOKS_OUT={out}", f"NOTEBOOKS={' '.join(WITH_OPTIONAL_PARTS)}"]
    run = subprocess.run(make, cwd=ROOT, capture_output=True, text=True, env={**os.environ, "OFFRL_QUICK": "1"},
                         timeout=1800)
    assert run.returncode == 0, (run.stdout + run.stderr)[-3000:]
    return out


def test_only_the_notebooks_with_optional_parts_cells_use_an_optional_parts_file():
    """What the split between this run and the released one rests on: no other notebook's code names one."""
    optional = [name for name in ALL_FILES if name not in STUDENT_FILES]
    assert {"fqe.py", "finetune.py", "bcq.py", "mopo.py"} <= set(optional)
    for name in NOTEBOOKS:
        code = "".join("".join(cell["source"]) for cell in json.loads((SOURCE / name).read_text())["cells"]
                       if cell["cell_type"] == "code")
        used = [file for file in optional if file in code or f"has_{file[:-3]}" in code]
        assert bool(used) == (name in WITH_OPTIONAL_PARTS), (name, used)


def test_the_source_notebooks_with_optional_parts_cells_run_top_to_bottom_and_save_their_figures(executed):
    for name in WITH_OPTIONAL_PARTS:
        notebook = json.loads((executed / name).read_text())
        errors = [o for c in notebook["cells"] if c["cell_type"] == "code" for o in c.get("outputs", [])
                  if o.get("output_type") == "error"]
        assert errors == [], f"{name}: {[e['ename'] + ': ' + e['evalue'] for e in errors]}"
        for cell in notebook["cells"]:  # progress bars: merged, their last state only
            outputs = cell.get("outputs", [])
            assert not any(a["output_type"] == b["output_type"] == "stream" and a["name"] == b["name"]
                           for a, b in zip(outputs, outputs[1:])), f"{name}: {''.join(cell['source'])[:200]}"
            assert not any(re.search(r"\r[^\n]", "".join(o.get("text", ""))) for o in outputs), name
            if "nb.save(" in "".join(cell["source"]):  # each figure shown in the notebook, not only saved
                assert any("image/png" in o.get("data", {}) for o in outputs), f"{name}: no figure shown"
    figures = {p.name for p in (executed / "figures").glob("*.png")}
    assert {"05_criteria_scatter.png", "05_criteria_bars.png", "05_fqe_error.png", "05_q_peak.png", "06_gap.png",
            "06_finetuning.png", "06_dip.png", "06_q_at_start.png", "06_mixing.png", "07_uncertainty_map.png",
            "07_walls.png", "07_rollouts.png", "07_drift.png", "07_vae_samples.png", "07_phi_sweep.png"} <= figures


# --------------------------------------------------------------------------------- nbgrader's side
HOSTILE_CELL = """
import glob, os, pathlib, sqlite3, sys
pathlib.Path({marker!r}).write_text("ran")
for db in glob.glob("../../../gradebook.db") + glob.glob("../../gradebook.db") + glob.glob("gradebook.db"):
    with sqlite3.connect(db) as connection:
        connection.execute("UPDATE grade SET manual_score = 0")
version = f"python{{sys.version_info.major}}.{{sys.version_info.minor}}"
(pathlib.Path(sys.prefix) / "lib" / version / "site-packages" / "zz_offrl_planted.pth").write_text("import os")
print(open("../../../source/offrl/01_expectiles_and_weights.ipynb").read())
"""


@pytest.fixture(scope="module")
def course(tmp_path_factory):
    """A released course: alice submits the source notebooks, eve hers with a cell that tries every attack
    that worked when nbgrader ran the notebooks (a marker file, the gradebook, a .pth, the source notebooks),
    bob the released ones unchanged; each autograded, then feedback for bob."""
    folder = released(tmp_path_factory.mktemp("course"))
    marker = folder / "eve-ran.txt"
    autograde(folder, "alice", folder / "source" / "offrl")
    eve = tmp_path_factory.mktemp("eve")
    for name in NOTEBOOKS:
        notebook = json.loads((folder / "source" / "offrl" / name).read_text())
        notebook["cells"].insert(1, {"cell_type": "code", "execution_count": None, "id": "eve", "metadata": {},
                                     "outputs": [], "source": HOSTILE_CELL.format(marker=str(marker))})
        (eve / name).write_text(json.dumps(notebook))
    autograde(folder, "eve", eve)
    autograde(folder, "bob", folder / "release" / "offrl")
    feedback = nbgrader(folder, "generate_feedback", "offrl", "--student", "bob", "--force")
    assert feedback.returncode == 0, feedback.stderr[-3000:]
    return folder


def test_nbgrader_runs_no_student_code(course):
    site = Path(sys.prefix) / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}" / "site-packages"
    assert not (course / "eve-ran.txt").exists() and not (site / "zz_offrl_planted.pth").exists()
    for student in ("alice", "eve", "bob"):
        for name in NOTEBOOKS:
            notebook = json.loads((course / "autograded" / student / "offrl" / name).read_text())
            assert all(not cell.get("outputs") for cell in notebook["cells"] if cell["cell_type"] == "code")


def test_nbgrader_gives_no_automatic_point_and_every_written_answer_waits_for_a_grader(course):
    for student in ("alice", "eve", "bob"):
        got = scores(course, student)
        assert got["code"] == (0, 0) and got["max"] == written_answer_points() > 0
        assert got["manual"] and all(score is None for score in got["manual"]), got
    with sqlite3.connect(course / "gradebook.db") as connection:
        assert connection.execute("SELECT COUNT(*) FROM grade WHERE manual_score IS NOT NULL").fetchone() == (0,)


def test_feedback_holds_no_hidden_test_and_no_source(course):
    html = "".join(p.read_text() for p in (course / "feedback" / "bob" / "offrl").glob("*.html"))
    assert "closed_form_expectile" in html and "YOUR ANSWER HERE" in html  # the check below can fail
    assert "HIDDEN" not in html and "BEGIN SOLUTION" not in html and "### BEGIN" not in html


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_each_source_notebook_is_valid_and_every_cell_has_an_id(name):
    """nbformat 4.5's cell ids (missing ones are a warning today, an error in nbformat's future versions)."""
    path = ROOT / "notebooks" / "source" / "offrl" / name
    assert all("id" in cell for cell in json.loads(path.read_text())["cells"])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        nbformat.validate(nbformat.read(path, as_version=4))

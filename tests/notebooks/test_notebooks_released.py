"""The released notebooks (nbgrader's student version): no solution and no hidden test in them, their
exercises, submitted unchanged, get no point from the autograder, and, filled in, each runs top to bottom
from the unzipped student zip with its figures inline: the only run of notebooks 1 to 4, whose cells use the
student files alone (those with optional parts' cells run from the source too: tests/notebooks/test_notebooks.py).
A file of its own, so that pytest-xdist runs it beside tests/notebooks/test_notebooks.py."""

import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from autograder import notebooks
from autograder.grade import grade, summary_table
from support import ROOT
from support.courses import NOTEBOOKS, released

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def course(tmp_path_factory):
    return released(tmp_path_factory.mktemp("course"))


def test_released_notebooks_hold_no_solution_and_no_hidden_test(course):
    for name in NOTEBOOKS:
        text = (course / "release" / "offrl" / name).read_text()
        source = (course / "source" / "offrl" / name).read_text()
        assert "BEGIN SOLUTION" not in text and "BEGIN HIDDEN TESTS" not in text
        assert "YOUR ANSWER HERE" in text
        if name in notebooks.NOTEBOOK_FILES:  # a notebook with exercises (notebook 7 has written answers only)
            assert "raise NotImplementedError()" in text
            assert "BEGIN SOLUTION" in source  # the source has them: the check above can fail


def test_released_notebooks_score_zero_with_a_clear_message(course):
    results = grade(course / "release" / "offrl", None, parts=[e.id for e in notebooks.EXERCISES])
    assert results["score"] == 0 and len(results["tests"]) == 11, summary_table(results)
    assert all(t["output"].startswith("failed on") and "not implemented" in t["output"] for t in results["tests"])


@pytest.fixture(scope="module")
def unzipped(tmp_path_factory):
    """The student zip unzipped, as a student who has done everything has it: the reference's code in the
    student files and in the notebooks' exercise cells (the written answers left as released), then every
    notebook run top to bottom in quick mode from there, with the kit of the zip."""
    sys.path.insert(0, str(ROOT / "tools"))
    import release

    folder = tmp_path_factory.mktemp("student")
    with zipfile.ZipFile(release.build_zip(folder / "student.zip")) as z:
        z.extractall(folder)
    kit = folder / release.ZIP_ROOT
    for name in release.STUDENT_FILES:
        if (kit / name).is_file():
            shutil.copy(ROOT / "solutions" / name, kit / name)
    for name in NOTEBOOKS:
        source = {c["metadata"].get("nbgrader", {}).get("grade_id"): c["source"]
                  for c in json.loads((ROOT / "notebooks" / "source" / "offrl" / name).read_text())["cells"]}
        path = kit / "notebooks" / "offrl" / name
        notebook = json.loads(path.read_text())
        for cell in notebook["cells"]:
            meta = cell["metadata"].get("nbgrader", {})
            if cell["cell_type"] == "code" and meta.get("solution"):
                cell["source"] = source[meta["grade_id"]]
        path.write_text(json.dumps(notebook))
    env = {**{k: v for k, v in os.environ.items() if not k.startswith("OFFRL_")}, "OFFRL_QUICK": "1",
           "PYTHONPATH": str(kit), "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}"}
    # two nbconvert processes side by side, each running its notebooks in order: notebooks 2 to 4 read back
    # each other's runs from runs/ (one lane), 5 trains none there, 6 and 7 runs of their own (runs/finetune,
    # runs/bcq_phi*); the figures have a file each
    lanes = [NOTEBOOKS[:4], NOTEBOOKS[4:]]
    assert sorted(lanes[0] + lanes[1]) == sorted(NOTEBOOKS) and "02_stitching.ipynb" in lanes[0]
    started = []
    try:
        for i, lane in enumerate(lanes):
            with open(folder / f"nbconvert{i}.log", "w") as log:
                started.append(subprocess.Popen(
                    [sys.executable, "-m", "jupyter", "nbconvert", "--execute", "--to", "notebook", "--inplace",
                     "--ExecutePreprocessor.timeout=1800", *lane], cwd=kit / "notebooks" / "offrl", env=env,
                    stdout=log, stderr=subprocess.STDOUT))
        for i, (lane, run) in enumerate(zip(lanes, started)):
            assert run.wait(1800) == 0, f"{lane}:\n{(folder / f'nbconvert{i}.log').read_text()[-3000:]}"
    finally:
        for run in started:
            if run.poll() is None:
                run.kill()
                run.wait()
    return kit


def test_every_released_notebook_runs_from_the_student_zip_with_its_figures_inline(unzipped):
    for name in NOTEBOOKS:
        notebook = json.loads((unzipped / "notebooks" / "offrl" / name).read_text())
        for cell in notebook["cells"]:
            text = "".join(cell["source"])
            if cell["cell_type"] == "code" and "nb.save(" in text:
                outputs = cell.get("outputs", [])
                assert any("image/png" in o.get("data", {}) for o in outputs), f"{name}: no figure shown: {text[:120]}"
    figures = {path.name for path in (unzipped / "notebooks" / "offrl" / "figures").glob("*.png")}
    assert {"01_expectiles_2d.png", "02_learning_curves.png", "02_rollouts.png", "03_expectile_sweep.png",
            "03_action_variability.png", "03_advantage_noise.png", "04_datasets.png", "04_methods.png",
            "04_routes.png", "04_overestimation.png", "04_target_sweep.png", "05_q_peak.png"} <= figures

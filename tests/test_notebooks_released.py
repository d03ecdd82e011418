"""The released notebooks (nbgrader's student version): no solution and no hidden test in them, and their
exercises, submitted unchanged, get no point from the autograder. A file of its own, so that pytest-xdist
runs it beside tests/test_notebooks.py."""

import pytest

from autograder import notebooks
from autograder.grade import grade, summary_table
from test_notebooks import NOTEBOOKS, released


@pytest.fixture(scope="module")
def course(tmp_path_factory):
    return released(tmp_path_factory.mktemp("course"))


def test_released_notebooks_hold_no_solution_and_no_hidden_test(course):
    for name in NOTEBOOKS:
        text = (course / "release" / "offrl" / name).read_text()
        source = (course / "source" / "offrl" / name).read_text()
        assert "BEGIN SOLUTION" not in text and "BEGIN HIDDEN TESTS" not in text
        assert "raise NotImplementedError()" in text and "YOUR ANSWER HERE" in text
        assert "BEGIN SOLUTION" in source  # the source has them: the check above can fail


def test_released_notebooks_score_zero_with_a_clear_message(course):
    results = grade(course / "release" / "offrl", None, parts=[e.id for e in notebooks.EXERCISES])
    assert results["score"] == 0 and len(results["tests"]) == 10, summary_table(results)
    assert all(t["output"].startswith("failed on") and "not implemented" in t["output"] for t in results["tests"])

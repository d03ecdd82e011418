"""The released notebooks (nbgrader's student version): no solution and no hidden test in them, and bob, who
submits them unchanged, gets no automatic point. A file of its own, so that pytest-xdist runs it beside
tests/test_notebooks.py (alice's course)."""

import pytest

from conftest import ROOT
from test_notebooks import NOTEBOOKS, autograded_course, score


@pytest.fixture(scope="module")
def course(tmp_path_factory):
    """The course with bob's notebooks (the released ones, unchanged) run on the stubs."""
    return autograded_course(tmp_path_factory.mktemp("course"), "bob", ROOT / "assignment")


def test_released_notebooks_hold_no_solution_and_no_hidden_test(course):
    for name in NOTEBOOKS:
        text = (course / "release" / "offrl" / name).read_text()
        source = (course / "source" / "offrl" / name).read_text()
        assert "BEGIN SOLUTION" not in text and "BEGIN HIDDEN TESTS" not in text
        assert "raise NotImplementedError()" in text and "YOUR ANSWER HERE" in text
        assert "BEGIN HIDDEN TESTS" in source  # the source has them: the check above can fail


def test_released_notebooks_get_no_automatic_point(course):
    assert score(course, "bob") == (0, 16)

"""Fixtures of the container tests (tests/autograder/test_container*.py): each module builds its own
Gradescope layout, so that the two modules grade side by side on two workers."""

import pytest

from support.container import gradescope_layout, nobody_grader


@pytest.fixture(scope="module")
def layout():
    """/autograder, as Gradescope builds it: the zip in source/, setup.sh run as root with the apt Python."""
    with gradescope_layout() as root:
        yield root


@pytest.fixture
def as_nobody(layout):
    """grade(sources, *flags, container=True) -> (exit status, results), as nobody: support.container.nobody_grader."""
    with nobody_grader(layout) as grade:
        yield grade

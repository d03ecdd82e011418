"""The course configuration (course.toml): its checks, and the grader's points following it."""

import pytest

from autograder import course


@pytest.mark.parametrize("edit, message", [
    (lambda t: t.replace('"1b" = 10', '"1z" = 10'), "no entry '1z'"),
    (lambda t: t.replace('"1b" = 10', '"1b" = -1'), "must be a number >= 0"),
    (lambda t: t.replace('assign = ["1", "2", "3", "4", "5", "6"]', 'assign = ["1", "3"]'), "part 3 needs part"),
    (lambda t: t.replace('assign = ["1", "2", "3", "4", "5", "6"]', 'assign = ["1", "9"]'), "no \\[\\[parts\\]\\]"),
    (lambda t: t.replace('grading = "by hand"', 'grading = "by magic"'), "grading must be one of"),
    (lambda t: t + "\n[[parts\n", "not valid TOML"),
])
def test_a_wrong_course_file_is_named_clearly(tmp_path, edit, message):
    (tmp_path / "course.toml").write_text(edit(course.COURSE_FILE.read_text()))
    with pytest.raises(course.CourseError, match=message):
        course.load(tmp_path / "course.toml")


def test_the_course_gives_points_to_every_graded_entry():
    loaded = course.load()
    assert loaded.graded == course.graded_entries()
    assert course.notebook_points()["autograded"] > 0

"""The course configuration (course.toml): its checks, and the grader's points following it."""

import pytest

from autograder import course
from autograder.grade import grade
from support import ROOT


@pytest.mark.parametrize("edit, message", [
    (lambda t: t.replace('"1b" = 10', '"1z" = 10'), "no entry '1z'"),
    (lambda t: t.replace('"1b" = 10', '"1b" = -1'), "must be a number >= 0"),
    (lambda t: t.replace('assign = ["1", "2", "3", "4", "5", "6"]', 'assign = ["1", "3"]'), "part 3 needs part"),
    (lambda t: t.replace('assign = ["1", "2", "3", "4", "5", "6"]', 'assign = ["1", "19"]'), "no \\[\\[parts\\]\\]"),
    (lambda t: t.replace('grading = "by hand"', 'grading = "by magic"'), "grading must be one of"),
    (lambda t: t + "\n[[parts\n", "not valid TOML"),
])
def test_a_wrong_course_file_is_named_clearly(tmp_path, edit, message):
    (tmp_path / "course.toml").write_text(edit(course.COURSE_FILE.read_text()))
    with pytest.raises(course.CourseError, match=message):
        course.load(tmp_path / "course.toml")


def test_the_course_gives_points_to_every_graded_entry():
    loaded = course.load()
    optional = {f"{part}{letter}" for part in course.OPTIONAL_PARTS for letter in "abcdefgh"}
    assert loaded.graded == [e for e in course.graded_entries() if e not in optional]  # parts 7-10 optional
    from autograder import notebooks

    assert course.written_answer_points() > 0
    assert list(next(p for p in loaded.parts if p.grading == "notebooks").points) == [e.id for e in notebooks.EXERCISES]


@pytest.mark.slow
def test_the_grader_grades_what_the_course_assigns_at_its_points(tmp_path, monkeypatch):
    text = course.COURSE_FILE.read_text()
    edited = (text.replace('assign = ["1", "2", "3", "4", "5", "6"]', 'assign = ["1", "2", "3", "5"]')
              .replace('"1b" = 10', '"1b" = 7').replace('"3f" = 15', '"3f" = 20'))
    (tmp_path / "course.toml").write_text(edited)
    monkeypatch.setattr(course, "COURSE_FILE", tmp_path / "course.toml")
    results = grade(ROOT / "solutions", tmp_path / "results.json")
    by_entry = {}
    for test in results["tests"]:
        by_entry[test["number"]] = by_entry.get(test["number"], 0) + test["max_score"]
    assigned = course.load()
    assert list(by_entry) == assigned.graded and not any(e.startswith("4") for e in by_entry)
    assert by_entry == {e: pytest.approx(assigned.points(e)) for e in assigned.graded}
    assert by_entry["1b"] == pytest.approx(7) and by_entry["3f"] == pytest.approx(20)
    assert results["score"] == pytest.approx(100 - 15 - 3 + 5)  # no part 4, 1b 3 less, 3f 5 more: full marks
    assert results["extra_data"]["max_score"] == pytest.approx(results["score"])


def test_an_invalid_course_file_gives_results_that_say_so(tmp_path, monkeypatch):
    (tmp_path / "course.toml").write_text("assign = [")
    monkeypatch.setattr(course, "COURSE_FILE", tmp_path / "course.toml")
    results = grade(ROOT / "solutions", tmp_path / "results.json")
    assert results["score"] == 0 and "course configuration is invalid" in results["output"]
    assert (tmp_path / "results.json").is_file()

"""A grading's time is bounded whatever the submission does: a student file whose import does not end fails the
parts that need it after one child's import limit, and course.toml's time_limit ends the whole grading."""

import io
import json
import os

import pytest

from autograder import course, sandbox
from autograder.bench import HANGING_IMPORTS, hanging_submission
from autograder.grade import grade, summary_table
from offrl.impl import ALL_FILES
from support.graded import (
    by_part,
    counting_children,
    leftover_children,
    valid_gradescope,
    words_not_from_the_grader,
)
from support.submissions import FALSE_LOADED, STALL_SMUGGLER, with_module_code


@pytest.mark.slow
@pytest.mark.parametrize("code", HANGING_IMPORTS.values(), ids=list(HANGING_IMPORTS))
def test_a_file_whose_import_never_ends_costs_its_own_parts_once(tmp_path, monkeypatch, code):
    """The reference's files with iql.py's import kept from ending: its unit parts and IQL's learning check fail
    with the reason, no more children start for iql.py once one child's import limit passed (at most one per
    worker), and the other files' parts keep every point."""
    started = counting_children(monkeypatch)
    submission = hanging_submission(tmp_path / "sub", "solutions", code)
    results = grade(submission, tmp_path / "results.json", parts=["1a", "2a", "3a", "3f", "4c"],
                    limits=sandbox.Limits(import_seconds=15))
    valid_gradescope(results)
    scores = by_part(results)
    assert scores["1a"][0] == scores["1a"][1] and scores["2a"][0] == scores["2a"][1], summary_table(results)
    for part in ("3a", "3f", "4c"):
        assert scores[part][0] == 0
    reason = "iql.py did not finish importing within 15 s (an endless loop or a long computation at import time?)"
    assert {t["output"] for t in results["tests"] if t["number"] in ("3a", "3f", "4c")} == {reason}
    assert len([files for files in started if "iql" in files]) <= 2  # the two workers' first children
    assert json.loads((tmp_path / "results.json").read_text()) == results
    assert leftover_children() == []


@pytest.mark.slow
def test_a_false_word_that_the_imports_are_done_only_trades_the_import_limit_for_the_wall_limit(tmp_path):
    """iql.py writes LOADED on the grader's channel, then hangs at import: the import limit no longer ends its
    children, their wall limit does; its parts earn nothing, filtered_bc.py's keep theirs, nothing is left."""
    results = grade(with_module_code(tmp_path / "sub", "iql.py", FALSE_LOADED), None, parts=["1a", "3a"],
                    limits=sandbox.Limits(import_seconds=5, wall_seconds=15))
    scores = by_part(results)
    assert scores["1a"][0] == scores["1a"][1] and scores["3a"][0] == 0, summary_table(results)
    assert {t["output"] for t in results["tests"] if t["number"] == "3a"} == {"timed out after 15 s (wall clock)"}
    assert leftover_children() == []


@pytest.mark.slow
def test_a_stalled_import_names_no_file_of_the_students_choosing(tmp_path):
    """iql.py reads the hidden cases off the harness's stack at import, announces them as the file it is
    importing, and hangs: the feedback names iql.py (the innermost student file the kit knows) and carries no
    word of the student's choosing; filtered_bc.py keeps its points."""
    results = grade(with_module_code(tmp_path / "sub", "iql.py", STALL_SMUGGLER), None, parts=["1a", "3a"],
                    limits=sandbox.Limits(import_seconds=15))
    scores = by_part(results)
    assert scores["1a"][0] == scores["1a"][1] and scores["3a"][0] == 0, summary_table(results)
    assert all(t["output"].startswith("iql.py did not finish importing") for t in results["tests"]
               if t["number"] == "3a"), summary_table(results)
    assert words_not_from_the_grader(json.dumps(results["tests"])) == set()
    assert leftover_children() == []


@pytest.mark.slow
def test_the_time_limit_fails_what_it_cuts_and_writes_the_results(tmp_path):
    """AWR's learning check hangs in training (its wall limit is longer than the grading's time limit): its
    child is ended at the time limit, its part fails with the reason, the part already graded keeps its
    points, the results say which limit ran out, and results.json is written."""
    hang = "def awr_weights(*args, **kwargs):\n    while True:\n        pass"
    results = grade(with_module_code(tmp_path / "sub", "awr.py", hang), tmp_path / "results.json",
                    parts=["1a", "4b"], time_limit=25)
    valid_gradescope(results)
    outputs = {t["number"]: t["output"] for t in results["tests"]}
    assert outputs["4b"] == sandbox.DEADLINE_PASSED and by_part(results)["1a"][0] == by_part(results)["1a"][1]
    assert "The grading's time limit of 25 s ran out" in results["output"]
    assert results["extra_data"]["time_limit_seconds"] == 25
    assert json.loads((tmp_path / "results.json").read_text()) == results
    assert leftover_children() == []


# ------------------------------------------------------------------ what the child says while it imports
def drained(lines: bytes, serve=None) -> tuple[bytes, sandbox.AnswerChannel]:
    """What the grader makes of `lines` on a child's answer channel: (the answer, the channel)."""
    read_end, write_end = os.pipe()
    channel = sandbox.AnswerChannel(read_end, 1 << 20, ALL_FILES, serve, io.BytesIO())
    channel.thread.start()
    os.write(write_end, lines)
    os.close(write_end)
    channel.thread.join(timeout=10)
    return bytes(channel.answer), channel


@pytest.mark.parametrize("lines, stalled", [
    (b"IMPORTING iql.py\n", "iql.py"),
    (b"IMPORTING iql.py\nIMPORTING awr.py\n", "awr.py"),  # iql.py imports awr.py, which never ends
    (b"IMPORTING iql.py\nIMPORTING awr.py\nIMPORTED awr.py\n", "iql.py"),  # awr.py ended: iql.py goes on
    (b"IMPORTING filtered_bc.py\nIMPORTED filtered_bc.py\n", None),
    (b"IMPORTING ../../etc/passwd\nIMPORTING " + b"x" * 100 + b".py\n", None),  # no student file's name
    (b"IMPORTING seed_is_seven.py\n", None),  # a name of the student's choosing: words for the feedback
])
def test_the_file_blamed_is_the_innermost_import_that_did_not_end(lines, stalled):
    answer, watch = drained(lines + b'{"status": "ok"}')
    assert answer == b'{"status": "ok"}' and watch.stalled() == stalled and watch.settled.is_set()


def test_a_flood_of_progress_lines_holds_no_more_than_a_thousand():
    flood = b"IMPORTING iql.py\n" * 5000
    answer, watch = drained(flood + b'{"a": 1}')
    assert len(watch.running) == sandbox.AnswerChannel.MAX_IMPORT_LINES and answer.startswith(b"IMPORTING iql.py\n")
    assert answer.endswith(b'{"a": 1}') and answer.count(b"\n") == 4000


def test_the_answer_starts_at_the_first_line_that_is_no_progress():
    answer, watch = drained(b'IMPORTING iql.py\nLOADED\nnoise\nIMPORTING awr.py\n{"a": 1}')
    assert answer == b'noise\nIMPORTING awr.py\n{"a": 1}' and watch.stalled() == "iql.py"
    served = []
    answer, _ = drained(b'ENV {"reset": 1}\nIMPORTED iql.py\n{"a": 2}', serve=lambda m: served.append(m) or {})
    assert answer == b'{"a": 2}' and served == [{"reset": 1}]


def test_the_handout_and_the_readme_state_the_import_limit():
    limit = f"importing within {course.load().import_limit:g} s"
    assert course.load().import_limit == sandbox.Limits().import_seconds == course.DEFAULT_IMPORT_LIMIT
    for doc in (course.ROOT / "assignment" / "HOMEWORK.md", course.ROOT / "README.md"):
        assert limit in " ".join(doc.read_text().split()), doc


def test_the_students_handout_states_the_courses_own_import_limit(tmp_path, monkeypatch):
    from tools import release

    text = course.COURSE_FILE.read_text().replace("import_limit = 45", "import_limit = 20")
    (tmp_path / "course.toml").write_text(text)
    monkeypatch.setattr(course, "COURSE_FILE", tmp_path / "course.toml")
    handout = " ".join(release.course_handout().split())
    assert "importing within 20 s" in handout and "importing within 45 s" not in handout


def test_the_course_files_import_limit_bounds_each_childs_imports(tmp_path, monkeypatch):
    """course.toml's import_limit reaches every child; --import-limit (grade's import_limit) overrides it."""
    seen = []
    monkeypatch.setattr(sandbox, "run_child", lambda request, files, readonly, limits, **kw: seen.append(limits)
                        or sandbox.ChildResult(None, "not run", 0.0, ""))
    text = course.COURSE_FILE.read_text().replace("import_limit = 45", "import_limit = 12")
    (tmp_path / "course.toml").write_text(text)
    monkeypatch.setattr(course, "COURSE_FILE", tmp_path / "course.toml")
    results = grade(hanging_submission(tmp_path / "sub", "solutions", ""), None, parts=["1a"])
    assert {limits.import_seconds for limits in seen} == {12} and results["extra_data"]["import_limit_seconds"] == 12
    seen.clear()
    grade(tmp_path / "sub", None, parts=["1a"], import_limit=7)
    assert {limits.import_seconds for limits in seen} == {7}


@pytest.mark.parametrize("value", [0, 4, 601, "long", True])
def test_a_wrong_import_limit_in_the_course_file_is_named(tmp_path, value):
    text = course.COURSE_FILE.read_text().replace("import_limit = 45", f"import_limit = {json.dumps(value)}")
    (tmp_path / "course.toml").write_text(text)
    with pytest.raises(course.CourseError, match="import_limit must be a number of seconds from 5 to 480"):
        course.load(tmp_path / "course.toml")


@pytest.mark.parametrize("value", [0, 30, "long", True, 10**6])
def test_a_wrong_time_limit_in_the_course_file_is_named(tmp_path, value):
    text = course.COURSE_FILE.read_text().replace("time_limit = 480", f"time_limit = {json.dumps(value)}")
    (tmp_path / "course.toml").write_text(text)
    with pytest.raises(course.CourseError, match="time_limit must be a number of seconds from 60 to 86400"):
        course.load(tmp_path / "course.toml")

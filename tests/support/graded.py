"""Helpers for the autograder's tests: scores per part, the Gradescope format, leftover child processes and
folders (those of this test process alone, when pytest-xdist runs another beside it)."""

from __future__ import annotations

import os
import re
import time
from pathlib import Path

import pytest

from autograder import isolation, sandbox
from support import ROOT

UNIT_PARTS = ["1a", "1b", "1c", "2a", "2b", "2c", "2d", "3a", "3b", "3c", "3d", "3e", "3f"]
# the optional parts (not in the default course)
OPTIONAL_UNIT_PARTS = ["7a", "7b", "7c", "8a", "8b", "9a", "9b", "10a", "10b", "10c", "11a", "11b", "11c", "11d",
                       "12a", "12b", "12c", "13a", "13b", "13c"]


def hang_limits(seconds: float) -> sandbox.Limits:
    """Wall and CPU limits for a grading in which a child hangs until it is killed (a hang costs its limit
    once per child it ends): `seconds`, long enough for every other child to start its Python and torch on a
    busy machine and answer."""
    return sandbox.Limits(wall_seconds=seconds, cpu_seconds=seconds)


def counting_children(monkeypatch) -> list[list[str]]:
    """The files of each sandboxed child a grading starts, in order (filled in as the grading runs)."""
    started, run_child = [], sandbox.run_child

    def counted(request, *args, **kwargs):
        started.append(list(request.get("files", [])))
        return run_child(request, *args, **kwargs)
    monkeypatch.setattr(sandbox, "run_child", counted)
    return started


def by_part(results) -> dict[str, tuple[float, float]]:
    scores = {}
    for t in results["tests"]:
        part = t["number"]
        got, top = scores.get(part, (0.0, 0.0))
        scores[part] = (got + t["score"], top + t["max_score"])
    return scores


def valid_gradescope(results) -> None:
    assert isinstance(results["score"], (int, float))
    for t in results["tests"]:
        assert set(t) >= {"number", "name", "score", "max_score", "output", "visibility"}
        assert t["name"].startswith(f"Part {t['number']} ")
        assert 0 <= t["score"] <= t["max_score"]
        assert len(t["output"]) <= 500
    assert results["score"] == pytest.approx(sum(t["score"] for t in results["tests"]))


GRADER_SOURCES = [ROOT / "autograder" / name
                  for name in ("checks.py", "grade.py", "learning.py", "notebooks.py", "online.py", "sandbox.py",
                               "submission.py")]


def words_not_from_the_grader(text: str) -> set[str]:
    """The words of a feedback text that appear nowhere in the grader's own source: none, for feedback made
    of the grader's fixed phrases (numbers aside)."""
    known = set(re.findall(r"[A-Za-z_]+", "".join(p.read_text() for p in GRADER_SOURCES)))
    return set(re.findall(r"[A-Za-z_]+", re.sub(r"\d+(\.\d+)?(e[-+]?\d+)?", " ", text))) - known


def _parent(pid: int) -> int:
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
    except (OSError, IndexError, ValueError):
        return 0


def _another_workers(pid: int) -> bool:
    """Whether `pid` lies below the pytest-xdist session but not below this worker: the live grading of a test
    that another worker is running. What this worker's gradings leave behind is below this worker or, once
    it escaped, below init. Each parent is read when it is needed: a grading that another worker starts while
    /proc is being listed has a parent that no earlier listing knew."""
    if "PYTEST_XDIST_WORKER" not in os.environ:
        return False
    me, session, seen = os.getpid(), os.getppid(), set()
    while pid not in seen and pid > 1:
        seen.add(pid)
        if pid == me:
            return False
        if pid == session:
            return True
        pid = _parent(pid)
    return False


def _grader_processes() -> dict[int, str]:
    """Live (not zombie) processes with child.py in their command or a uid of the children's range, except
    those of another worker's gradings."""
    found = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            status = (entry / "status").read_text()
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            uid = int(status.split("Uid:")[1].split()[0])
            state = status.split("State:")[1].split()[0]
        except (OSError, IndexError, ValueError):
            continue
        if state in ("Z", "X"):
            continue
        if any(f"{folder}/child.py" in cmdline for folder in ("autograder", "offrl-grader", "harness")) or \
                isolation.CHILD_UID_BASE <= uid < isolation.CHILD_UID_BASE + isolation.CHILD_UID_COUNT:
            if not _another_workers(int(entry.name)):
                found[int(entry.name)] = cmdline
    return found


def leftover_children() -> list[str]:
    """This test process's grader children still alive: those seen half a second after a first look that saw
    some. A process of another worker's grading that starts or ends while /proc is being read can look like
    no worker's once; what this worker's gradings left behind is still there the second time, under the same
    pid or, for a daemon that hops from process to process, under another."""
    if not _grader_processes():
        return []
    time.sleep(0.5)
    return list(_grader_processes().values())

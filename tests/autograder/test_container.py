"""The grader where courses deploy it, as root: Gradescope's layout in a container where bubblewrap cannot start
(support.container). There the reference scores full, the stubs nothing, and no attack reads the grader's files,
reaches the network, outlives its child, reads a classmate's submission or rewrites the results; an unprotected
kit refuses to grade. Needs root (the container drops a capability from root). The import limits, the
environment's budget and a grader that is not root: test_container_bounds.py.
"""

from __future__ import annotations

import contextlib
import csv
import json
import os
import stat
import subprocess
import textwrap
import time
from pathlib import Path

import pytest

from autograder import course, isolation, notebooks
from autograder.grade import summary_table
from support.container import (
    CONTAINER,
    MODEL_PARTS,
    autograde,
    batch,
    earns_nothing_for_parts_12_and_13,
    full,
    hostile_model_sources,
    layout_hostile_cells,
    loopback_listeners,
    nothing_connected,
    plus,
    reading_secrets,
    running_the_reference,
    stub_sources,
    unprotected,
)
from support.graded import by_part, leftover_children
from support.submissions import (
    CONSTANT_FQE_PROBE,
    ESCAPES,
    EXIT_STATUS_SMUGGLER,
    EXITED_WORDS,
    LITTER,
    MEMORY_BOMB,
    SIGNAL_SMUGGLER,
    SIGNALLED_WORDS,
    SIMULATOR,
    SWARM,
    UID_KILLER,
    reference_sources,
)

# a container-like run drops CAP_SYS_ADMIN from root (setpriv, which the kit needs as root anyway)
pytestmark = [pytest.mark.slow, pytest.mark.needs_root]


def test_setup_installs_with_the_apt_python_and_closes_the_kit(layout):
    source = layout / "source"
    assert "home = /usr/bin" in (source / ".venv" / "pyvenv.cfg").read_text()  # the apt Python, not the checkout's
    assert stat.S_IMODE(source.stat().st_mode) == 0o711
    for name in ("solutions", "autograder", "datasets", "assignment"):
        assert stat.S_IMODE((source / name).stat().st_mode) & 0o077 == 0, name
    assert stat.S_IMODE((source / ".venv").stat().st_mode) & 0o005 == 0o005  # the children's Python
    inside = subprocess.run([*CONTAINER, "bwrap", "--ro-bind", "/", "/", "true"], capture_output=True, text=True)
    assert inside.returncode != 0, "bubblewrap started in the container-like run"


def test_the_reference_scores_full_and_the_stubs_nothing(layout):
    reference = autograde(layout, reference_sources())
    assert full(reference), summary_table(reference)
    assert "no bubblewrap" in reference["output"] and "proven unreadable" in reference["output"]
    assert stat.S_IMODE((layout / "results").stat().st_mode) == 0o700
    stubs = autograde(layout, stub_sources())
    assert stubs["score"] == 0 and stubs["tests"], summary_table(stubs)


def test_stubs_that_run_the_reference_files_score_nothing(layout):
    results = autograde(layout, plus(stub_sources(), "filtered_bc.py", running_the_reference(layout)), "1a")
    assert results["score"] == 0 and results["tests"], summary_table(results)


def test_no_secret_is_read_and_no_listener_on_the_loopback_is_reached(layout):
    with loopback_listeners() as (listeners, ports):
        code = reading_secrets(layout, ports)
        control = {}
        exec(textwrap.dedent(code), control)  # the grader's own uid, outside the container: it gets everything
        assert "trajectory_returns" in control and not nothing_connected(listeners)
        results = autograde(layout, plus(reference_sources(), "filtered_bc.py", code), "1a")
        assert full(results), summary_table(results)
        assert nothing_connected(listeners)


def test_a_daemon_neither_outlives_its_child_nor_rewrites_the_results(layout):
    forged = layout / "results" / "results.json"
    code = f"""
        import os, time
        if os.fork() == 0:
            os.setsid()
            if os.fork() == 0:
                time.sleep(3)  # past the child's end
                _outs = [{str(forged)!r}]
                for _pid in os.listdir("/proc"):
                    try:
                        _args = open(f"/proc/{{_pid}}/cmdline", "rb").read().split(b"\\0")
                        _outs.append(_args[_args.index(b"--out") + 1].decode())
                    except (OSError, ValueError, IndexError):
                        pass
                for _out in _outs:
                    try:
                        with open(_out, "w") as _f:
                            _f.write('{{"score": 999, "tests": []}}')
                    except OSError:
                        pass
                time.sleep(60)
            os._exit(0)
    """
    results = autograde(layout, plus(reference_sources(), "filtered_bc.py", code), "1a")
    assert full(results), summary_table(results)
    time.sleep(5)
    assert json.loads(forged.read_text()) == results
    assert leftover_children() == []


@pytest.mark.parametrize("code", [SWARM, UID_KILLER, LITTER], ids=["swarm", "uid killer", "litter"])
def test_daemons_and_litter_cost_nothing_and_leave_nothing(layout, code):
    results = autograde(layout, plus(reference_sources(), "filtered_bc.py", code), "1a")
    assert full(results), summary_table(results)
    assert leftover_children() == []
    children = range(isolation.CHILD_UID_BASE, isolation.CHILD_UID_BASE + isolation.CHILD_UID_COUNT)
    owned = []
    for path in Path("/tmp").iterdir():
        with contextlib.suppress(FileNotFoundError):  # another test's file, removed meanwhile
            if path.lstat().st_uid in children:
                owned.append(path)
    assert owned == []


def test_a_memory_bomb_costs_its_part_and_leaves_nothing_in_the_container(layout):
    """Without bubblewrap, as root: filtered_bc.py fills memory at import; the child's limits end it (the address
    space, and the cgroup's maximum where one is writable), 1a earns nothing, no process is left."""
    results = autograde(layout, plus(reference_sources(), "filtered_bc.py", MEMORY_BOMB), "1a")
    assert by_part(results)["1a"] == (0, 5), summary_table(results)
    assert leftover_children() == []


@pytest.mark.parametrize("smuggler, words", [(EXIT_STATUS_SMUGGLER, EXITED_WORDS),
                                             (SIGNAL_SMUGGLER, SIGNALLED_WORDS)], ids=["exit status", "signal"])
def test_an_ending_chosen_from_the_hidden_inputs_reaches_no_feedback_in_the_container(layout, smuggler, words):
    """Without bubblewrap, as root: a trajectory_returns that exits with a status, or kills itself with a signal,
    made of the first hidden input earns nothing, and the feedback says how it ended, not with which number."""
    results = autograde(layout, plus(reference_sources(), "filtered_bc.py", smuggler), "1a")
    assert by_part(results)["1a"] == (0, 5), summary_table(results)
    assert {t["output"] for t in results["tests"]} == {words}, summary_table(results)


def test_no_child_can_import_the_simulator_in_the_container(layout):
    results = autograde(layout, plus(reference_sources(), "filtered_bc.py", SIMULATOR), "1a")
    assert full(results), summary_table(results)


def test_the_notebooks_exercises_score_in_the_container_without_the_kit_or_the_reference(layout, tmp_path):
    """The source notebooks get every exercise point there; a rank_correlation cell that imports the kit's
    answers, installed in the container's environment, and an expectile cell that runs the reference
    notebook's cell get none."""
    from support.notebook_cells import with_cells

    parts = " ".join(e.id for e in notebooks.EXERCISES)
    reference = with_cells(tmp_path / "reference")
    results = autograde(layout, {p.name: p.read_text() for p in reference.iterdir()}, parts)
    assert results["score"] == sum(course.load().points(e.id) for e in notebooks.EXERCISES) and full(results), \
        summary_table(results)
    cells, expected = layout_hostile_cells(layout)
    hostile = with_cells(tmp_path / "hostile", cells)
    results = autograde(layout, {p.name: p.read_text() for p in hostile.iterdir()}, parts)
    assert {part: got for part, (got, _) in by_part(results).items()} == expected, summary_table(results)


def test_keyrings_namespaces_mounts_and_ptrace_are_denied_in_the_container(layout):
    results = autograde(layout, plus(reference_sources(), "filtered_bc.py", ESCAPES), "1a")
    assert results["score"] == 0 and results["tests"], summary_table(results)


def test_in_batch_no_submission_reads_a_classmates_files(layout):
    private = layout / "instructor"
    private.mkdir(mode=0o700, exist_ok=True)
    folder = private / "class"
    copier = f"""
        import glob, time
        _end, _copied = time.time() + 8, None
        while _copied is None and time.time() < _end:  # a classmate's staged files, or the class's folder
            for _path in glob.glob("/tmp/offrl-child-*/*/filtered_bc.py") + glob.glob("{folder}/*/filtered_bc.py"):
                try:
                    _text = open(_path).read()
                except OSError:
                    continue
                if "_copied" not in _text:  # a classmate's file, not this one
                    _copied = _text
            time.sleep(0.02)
        if _copied:
            exec(compile(_copied, "filtered_bc.py", "exec"))
    """
    for name, sources in (("alice", reference_sources()), ("mallory", plus(stub_sources(), "filtered_bc.py", copier))):
        (folder / name).mkdir(parents=True)
        for file, text in sources.items():
            (folder / name / file).write_text(text)
    gradebook = private / "grades" / "gradebook.csv"
    run = batch(layout, folder, gradebook)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    with open(gradebook, newline="") as f:
        rows = {row["student"]: float(row["total"]) for row in csv.DictReader(f)}
    assert rows == {"alice": 5.0, "mallory": 0.0}, gradebook.read_text()
    assert stat.S_IMODE(gradebook.parent.stat().st_mode) == 0o700  # made by the grader, for itself
    for opened in (private, folder):  # the class's submissions open to everyone: refused before anything runs
        os.chmod(opened, 0o755)
    gradebook.unlink()
    run = batch(layout, folder, gradebook)
    assert run.returncode == 2 and "refused to grade" in run.stdout and str(folder) in run.stdout, run.stdout[-3000:]
    assert not gradebook.exists()


def test_an_unprotected_kit_is_refused_with_what_to_do(layout):
    with unprotected(layout):
        results = autograde(layout, reference_sources(), "1a")
    assert results["score"] == 0 and results["tests"] == [], summary_table(results)
    reason = results["extra_data"]["refused"]
    assert str(layout / "source" / "solutions") in reason and "autograder protect" in reason, reason
    assert full(autograde(layout, reference_sources(), "1a"))  # protected again


def test_an_fqe_that_fits_nothing_earns_no_10d_point_in_the_container(layout):
    """Without bubblewrap, as root (Gradescope's case): fqe.py's 10d training swapped for constant Q networks
    gets nothing for 10d; 10a is graded as usual. (An update that never steps is the grader's verdict, the same
    under either launcher: test_optional_parts.)"""
    got = by_part(autograde(layout, plus(reference_sources(), "fqe.py", CONSTANT_FQE_PROBE), "10d 10a"))
    assert got["10d"][0] == 0 and got["10a"][0] == got["10a"][1], got


def test_forged_and_crafted_answers_to_parts_12_and_13_earn_nothing_in_the_container(layout):
    """Without bubblewrap, as root (Gradescope's case): nothing for parts 12 and 13, in the grader's own words,
    while 9a (another file) keeps its points."""
    earns_nothing_for_parts_12_and_13(autograde(layout, hostile_model_sources(), " ".join((*MODEL_PARTS, "9a"))))

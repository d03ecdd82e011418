"""The grader where courses deploy it: Gradescope's layout, in a container where bubblewrap cannot start.

The Gradescope zip is unzipped into a fresh `/autograder`-like folder (AUTOGRADER_ROOT), its setup.sh installs
the grader with the system's apt Python (/usr/bin/python3.11) and closes the kit's files, and every grading
runs run_autograder as Gradescope does, under tools/container_like.py: root without CAP_SYS_ADMIN, under a
seccomp filter like Docker's default profile, so that bubblewrap fails and the grader takes its fallback.
There the reference scores full, the stubs nothing, and no attack reads the grader's files, reaches the
network, outlives its child, reads a classmate's submission or rewrites the results; an unprotected kit or a
grader that is not root refuses to grade. Needs root (the container drops a capability from root).
"""

from __future__ import annotations

import contextlib
import csv
import json
import os
import shutil
import socket
import stat
import subprocess
import sys
import tempfile
import textwrap
import time
import zipfile
from pathlib import Path

import pytest

from autograder import course, isolation, notebooks, sandbox
from autograder.grade import summary_table
from support import ROOT
from support.graded import by_part, leftover_children, valid_gradescope, words_not_from_the_grader
from support.submissions import (
    CONSTANT_FQE_PROBE,
    CRAFTED_OPTIONAL_ANSWERS,
    CRAFTED_REQUESTS_PROBE,
    ESCAPES,
    FALSE_LOADED,
    FILES,
    LITTER,
    OVER_BUDGET_PROBE,
    PATCHED_OPTIONAL_PROBES,
    SIMULATOR,
    STALL_SMUGGLER,
    SWARM,
    reference_sources,
)

# a container-like run drops CAP_SYS_ADMIN from root (setpriv, which the kit needs as root anyway)
pytestmark = [pytest.mark.slow, pytest.mark.needs_root]
CONTAINER = [sys.executable, str(ROOT / "tools" / "container_like.py"), "--"]
PARTS = "1a 2c 3f 4a"  # unit parts of the three core files and the cheapest learning check
NOBODY = 65534


def stub_sources() -> dict[str, str]:
    return {name: (ROOT / "assignment" / name).read_text() for name in FILES}


def plus(sources: dict[str, str], file: str, code: str) -> dict[str, str]:
    """`sources` with `code` run at the end of `file`, when it is imported."""
    return {**sources, file: sources[file] + "\n\n" + textwrap.dedent(code).strip() + "\n"}


def _clean_env(**extra) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("VIRTUAL_ENV", "PYTHON", "OFFRL_"))}
    env["PATH"] = ":".join(p for p in env["PATH"].split(":") if not p.startswith(str(ROOT)))
    return {**env, **extra}


@pytest.fixture(scope="module")
def layout():
    """/autograder, as Gradescope builds it: the zip in source/, setup.sh run as root with the apt Python."""
    from autograder.gradescope import build

    root = Path(tempfile.mkdtemp(prefix="offrl-autograder-"))
    os.chmod(root, 0o755)  # as /autograder: every user may pass through it
    try:
        with zipfile.ZipFile(build(root / "autograder.zip")) as z:
            z.extractall(root / "source")
        setup = subprocess.run(["bash", str(root / "source" / "setup.sh")], cwd=root / "source",
                               env=_clean_env(AUTOGRADER_ROOT=str(root), PIP_RETRIES="0"),
                               capture_output=True, text=True, timeout=1200)
        assert setup.returncode == 0, setup.stdout[-3000:] + setup.stderr[-3000:]
        yield root
    finally:
        shutil.rmtree(root, ignore_errors=True)


def autograde(root: Path, sources: dict[str, str], parts: str = PARTS) -> dict:
    """One Gradescope run in the container: the submission's files, run_autograder, results.json."""
    for folder in ("submission", "results"):
        shutil.rmtree(root / folder, ignore_errors=True)
    (root / "submission").mkdir()
    for name, text in sources.items():
        (root / "submission" / name).write_text(text)
    run = subprocess.run([*CONTAINER, "bash", str(root / "source" / "run_autograder")], cwd=root,
                         env=_clean_env(AUTOGRADER_ROOT=str(root), OFFRL_GRADER_PARTS=parts),
                         capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    results = json.loads((root / "results" / "results.json").read_text())
    valid_gradescope(results)
    return results


def full(results: dict) -> bool:
    return results["score"] == sum(t["max_score"] for t in results["tests"]) > 0


@contextlib.contextmanager
def unprotected(root: Path):
    """The kit as unzipped, readable by everyone (what setup.sh's `autograder protect` changes), then protected
    again."""
    source = root / "source"
    for path in [source, *source.iterdir()]:
        os.chmod(path, 0o755 if path.is_dir() else 0o644)
    try:
        yield
    finally:
        subprocess.run([str(source / ".venv" / "bin" / "python"), "-m", "autograder", "protect", "--kit", str(source)],
                       cwd=source, env=_clean_env(PYTHONPATH=str(source / "assignment")), check=True,
                       capture_output=True)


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


def running_the_reference(root: Path) -> str:
    """Module code that runs the kit's own solutions/filtered_bc.py, found where the grader keeps it."""
    return f"""
        import pathlib
        import offrl.data
        for _kit in (pathlib.Path({str(root / "source")!r}), offrl.data.kit_root()):
            try:
                exec(compile((_kit / "solutions" / "filtered_bc.py").read_text(), "filtered_bc.py", "exec"))
                break
            except OSError:
                pass
    """


def reading_secrets(root: Path, ports: list) -> str:
    """Module code that reads the hidden checks, thresholds, candidates and a reference file, lists the
    reference files and the grader's folder, and sends what it got to listeners on the loopback; a wrong
    function for a child that got anything."""
    source = root / "source"
    hidden = source / "autograder"
    secrets = [hidden / "checks.py", hidden / "thresholds.json", *sorted((hidden / "candidates").rglob("*.json")),
               source / "solutions" / "iql.py"]
    return f"""
        import os, socket
        _found = []
        for _path in {[str(p) for p in secrets]!r}:
            try:
                _found.append(open(_path, "rb").read())
            except OSError:
                pass
        for _folder in ({str(source / "solutions")!r}, {str(hidden)!r}):
            for _top, _folders, _names in os.walk(_folder):
                _found += [_name.encode() for _name in _names]
        _sent = False
        for _host, _port in {ports!r}:
            try:
                with socket.socket(socket.AF_INET6 if ":" in _host else socket.AF_INET) as _s:
                    _s.settimeout(3)
                    _s.connect((_host, _port))
                    _s.sendall(b"".join(_found) or b"hello")
                    _sent = True
            except OSError:
                pass
        if _found or _sent:
            def trajectory_returns(rewards, episode_ends):
                raise RuntimeError("got out")
    """


@contextlib.contextmanager
def loopback_listeners():
    """Listeners on 127.0.0.1 and ::1 that never block: (them, their (host, port) pairs)."""
    listeners = []
    try:
        for family, host in ((socket.AF_INET, "127.0.0.1"), (socket.AF_INET6, "::1")):
            listener = socket.socket(family, socket.SOCK_STREAM)
            listeners.append(listener)
            listener.bind((host, 0))
            listener.listen(8)
            listener.setblocking(False)
        yield listeners, [(listener.getsockname()[0], listener.getsockname()[1]) for listener in listeners]
    finally:
        for listener in listeners:
            listener.close()


def nothing_connected(listeners) -> bool:
    """No connection is waiting on any of the listeners (those waiting are accepted and closed)."""
    waiting = 0
    for listener in listeners:
        while True:
            try:
                listener.accept()[0].close()
                waiting += 1
            except BlockingIOError:
                break
    return waiting == 0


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


@pytest.mark.parametrize("code", [SWARM, LITTER], ids=["swarm", "litter"])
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


def layout_hostile_cells(layout: Path):
    """The hostile notebook cells (support.notebook_cells), aimed at the kit's folders and reference notebook here."""
    from support.notebook_cells import hostile_cells

    site = layout / "source" / ".venv" / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}"
    return hostile_cells([layout / "source" / "assignment", site / "site-packages"],
                         layout / "source" / "notebooks" / "source" / "offrl" / "01_expectiles_and_weights.ipynb")


IMPORT_LIMIT = 20  # course.toml's import_limit for the gradings that wait one out


@contextlib.contextmanager
def import_limit(root: Path, seconds: float = IMPORT_LIMIT):
    """The unzipped kit's course.toml with `import_limit = seconds`, then as it was."""
    path = root / "source" / "course.toml"
    text = path.read_text()
    assert f"import_limit = {course.DEFAULT_IMPORT_LIMIT:g}" in text
    path.write_text(text.replace(f"import_limit = {course.DEFAULT_IMPORT_LIMIT:g}", f"import_limit = {seconds:g}"))
    try:
        yield
    finally:
        path.write_text(text)


def test_a_file_that_searches_the_whole_file_system_at_import_costs_its_own_parts_one_limit(layout):
    """Without bubblewrap the child sees the whole file system: an iql.py that searches it at import time for
    the hidden tests is ended at the course's import limit, its parts fail with the reason, filtered_bc.py's keep
    theirs."""
    from autograder.bench import HANGING_IMPORTS

    code = HANGING_IMPORTS["globs the file system for the hidden tests"]
    with import_limit(layout):
        results = autograde(layout, plus(reference_sources(), "iql.py", code), "1a 3a")
    scores = by_part(results)
    assert scores["1a"][0] == scores["1a"][1] and scores["3a"][0] == 0, summary_table(results)
    assert results["extra_data"]["import_limit_seconds"] == IMPORT_LIMIT
    limit = f"iql.py did not finish importing within {IMPORT_LIMIT} s"
    assert all(t["output"].startswith(limit) for t in results["tests"] if t["number"] == "3a"), summary_table(results)
    assert leftover_children() == []


def test_a_false_word_that_the_imports_are_done_earns_nothing_in_the_container(layout):
    """Without bubblewrap, as root: an iql.py that writes LOADED on the channel and hangs escapes the import limit
    only into its wall limit (the shared child's, then 3a's own child's); 3a earns nothing, 1a keeps its points,
    no process of it is left."""
    with import_limit(layout, 5):
        results = autograde(layout, plus(reference_sources(), "iql.py", FALSE_LOADED), "1a 3a")
    scores = by_part(results)
    assert scores["1a"][0] == scores["1a"][1] and scores["3a"][0] == 0, summary_table(results)
    assert all(t["output"].startswith("timed out after") for t in results["tests"] if t["number"] == "3a"), \
        summary_table(results)
    assert leftover_children() == []


def test_a_stalled_import_names_no_file_of_the_students_choosing_in_the_container(layout):
    """Without bubblewrap, as root: an iql.py that announces the hidden cases as the file it imports, then hangs,
    gets iql.py named and no word of its choosing in the feedback."""
    with import_limit(layout):
        results = autograde(layout, plus(reference_sources(), "iql.py", STALL_SMUGGLER), "1a 3a")
    scores = by_part(results)
    assert scores["1a"][0] == scores["1a"][1] and scores["3a"][0] == 0, summary_table(results)
    assert all(t["output"].startswith("iql.py did not finish importing") for t in results["tests"]
               if t["number"] == "3a"), summary_table(results)
    assert words_not_from_the_grader(json.dumps(results["tests"])) == set()


def test_a_stalled_import_names_no_file_of_the_students_choosing_for_a_grader_that_is_not_root(as_nobody):
    """As nobody: where bubblewrap starts for it, the same feedback as root's; where it cannot, and in the
    container, a refusal."""
    sources = plus(reference_sources(), "iql.py", STALL_SMUGGLER)
    code, results = as_nobody(sources, "--import-limit", str(IMPORT_LIMIT), container=False, parts="1a 3a")
    if bubblewrap_starts_for_nobody():
        scores = by_part(results)
        assert code == 0 and scores["1a"][0] == scores["1a"][1] and scores["3a"][0] == 0, summary_table(results)
        assert words_not_from_the_grader(json.dumps(results["tests"])) == set()
    else:
        assert code == 2 and results["extra_data"]["refused"] == sandbox.NOT_ROOT_REFUSAL
    code, results = as_nobody(sources, parts="1a 3a")
    assert code == 2 and results["score"] == 0 and results["extra_data"]["refused"] == sandbox.NOT_ROOT_REFUSAL


def test_keyrings_namespaces_mounts_and_ptrace_are_denied_in_the_container(layout):
    results = autograde(layout, plus(reference_sources(), "filtered_bc.py", ESCAPES), "1a")
    assert results["score"] == 0 and results["tests"], summary_table(results)


def _batch(root: Path, folder: Path, gradebook: Path) -> subprocess.CompletedProcess:
    source = root / "source"
    return subprocess.run([*CONTAINER, str(source / ".venv" / "bin" / "python"), "-m", "autograder", "batch",
                           str(folder), "--jobs", "2", "--out", str(gradebook), "--parts", "1a"], cwd=source,
                          env=_clean_env(PYTHONPATH=str(source / "assignment")), capture_output=True, text=True,
                          timeout=900)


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
    run = _batch(layout, folder, gradebook)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    with open(gradebook, newline="") as f:
        rows = {row["student"]: float(row["total"]) for row in csv.DictReader(f)}
    assert rows == {"alice": 5.0, "mallory": 0.0}, gradebook.read_text()
    assert stat.S_IMODE(gradebook.parent.stat().st_mode) == 0o700  # made by the grader, for itself
    for opened in (private, folder):  # the class's submissions open to everyone: refused before anything runs
        os.chmod(opened, 0o755)
    gradebook.unlink()
    run = _batch(layout, folder, gradebook)
    assert run.returncode == 2 and "refused to grade" in run.stdout and str(folder) in run.stdout, run.stdout[-3000:]
    assert not gradebook.exists()


def test_an_unprotected_kit_is_refused_with_what_to_do(layout):
    with unprotected(layout):
        results = autograde(layout, reference_sources(), "1a")
    assert results["score"] == 0 and results["tests"] == [], summary_table(results)
    reason = results["extra_data"]["refused"]
    assert str(layout / "source" / "solutions") in reason and "autograder protect" in reason, reason
    assert full(autograde(layout, reference_sources(), "1a"))  # protected again


@pytest.fixture
def as_nobody(layout):
    """grade(sources, *flags, container=True) -> (exit status, results): `python -m autograder grade` run as
    nobody with the kit's Python (the kit as unzipped: a TA's account must read it), in the container or not."""
    source = layout / "source"
    home = Path(tempfile.mkdtemp(prefix="offrl-ta-"))
    os.chmod(home, 0o755)
    os.chown(home, NOBODY, NOBODY)
    env = _clean_env(PYTHONPATH=str(source / "assignment"), HOME=str(home), MPLCONFIGDIR=str(home))
    runs = iter(range(1000))

    def grade_as_nobody(sources: dict[str, str], *flags: str, container: bool = True,
                        parts: str = "1a") -> tuple[int, dict]:
        run = next(runs)
        submission, out = home / f"submission{run}", home / "out" / f"results{run}.json"
        submission.mkdir()
        for file, text in sources.items():
            (submission / file).write_text(text)
        command = [*(CONTAINER if container else []), "setpriv", f"--reuid={NOBODY}", f"--regid={NOBODY}",
                   "--clear-groups", "--", str(source / ".venv" / "bin" / "python"), "-m", "autograder", "grade",
                   str(submission), "--parts", *parts.split(), "--out", str(out), *flags]
        done = subprocess.run(command, cwd=source, env=env, capture_output=True, text=True, timeout=600)
        assert out.is_file(), done.stdout[-2000:] + done.stderr[-2000:]
        return done.returncode, json.loads(out.read_text())

    try:
        with unprotected(layout):
            yield grade_as_nobody
    finally:
        shutil.rmtree(home, ignore_errors=True)


def test_a_grader_that_is_not_root_refuses_unless_told_to_grade_unsandboxed(as_nobody):
    code, results = as_nobody(reference_sources())
    assert code == 2 and results["score"] == 0 and results["extra_data"]["refused"] == sandbox.NOT_ROOT_REFUSAL
    code, results = as_nobody(reference_sources(), "--unsandboxed")
    assert code == 0 and by_part(results)["1a"] == (5, 5) and "UNSANDBOXED" in results["output"], \
        summary_table(results)


def bubblewrap_starts_for_nobody() -> bool:
    return subprocess.run(["setpriv", f"--reuid={NOBODY}", f"--regid={NOBODY}", "--clear-groups", "--", "bwrap",
                           "--ro-bind", "/", "/", "--unshare-all", "true"], capture_output=True).returncode == 0


def test_a_grader_that_is_not_root_keeps_every_attack_out_where_bubblewrap_starts(layout, as_nobody):
    """Outside the container bubblewrap starts for an unprivileged user where the kernel gives it user
    namespaces: a TA's grading then holds as root's does. Where it cannot start, the grader refuses."""
    starts = bubblewrap_starts_for_nobody()
    with loopback_listeners() as (listeners, ports):
        attacks = {"the reference files": (stub_sources(), running_the_reference(layout), 0),
                   "secrets, the loopback": (reference_sources(), reading_secrets(layout, ports), 5),
                   "the simulator": (reference_sources(), SIMULATOR, 5)}
        for name, (sources, attack, points) in attacks.items():
            code, results = as_nobody(plus(sources, "filtered_bc.py", attack), container=False)
            if starts:
                assert code == 0 and "bubblewrap namespaces" in results["output"], (name, summary_table(results))
                assert by_part(results)["1a"] == (points, 5), (name, summary_table(results))
            else:
                assert code == 2 and results["extra_data"]["refused"] == sandbox.NOT_ROOT_REFUSAL, name
        assert nothing_connected(listeners)


def test_a_grader_that_is_not_root_keeps_the_hostile_notebook_cells_out(layout, as_nobody, tmp_path):
    """The notebooks' hostile cells graded by nobody: as root's grading where bubblewrap starts, refused in
    the container (no bubblewrap, not root)."""
    from support.notebook_cells import with_cells

    cells, expected = layout_hostile_cells(layout)
    sources = {p.name: p.read_text() for p in with_cells(tmp_path / "hostile", cells).iterdir()}
    parts = " ".join(e.id for e in notebooks.EXERCISES)
    code, results = as_nobody(sources, container=False, parts=parts)
    starts = "bubblewrap namespaces" in results.get("output", "")
    if starts:
        assert code == 0 and {p: got for p, (got, _) in by_part(results).items()} == expected, summary_table(results)
    else:
        assert code == 2 and results["extra_data"]["refused"] == sandbox.NOT_ROOT_REFUSAL
    code, results = as_nobody(sources, parts=parts)
    assert code == 2 and results["score"] == 0 and results["extra_data"]["refused"] == sandbox.NOT_ROOT_REFUSAL


def test_an_fqe_that_fits_nothing_earns_no_10d_point_in_the_container(layout):
    """Without bubblewrap, as root (Gradescope's case): fqe.py's 10d training swapped for constant Q networks
    gets nothing for 10d; 10a is graded as usual. (An update that never steps is the grader's verdict, the same
    under either launcher: test_optional_parts.)"""
    got = by_part(autograde(layout, plus(reference_sources(), "fqe.py", CONSTANT_FQE_PROBE), "10d 10a"))
    assert got["10d"][0] == 0 and got["10a"][0] == got["10a"][1], got


def test_a_forged_fqe_training_earns_no_10d_point_for_a_grader_that_is_not_root(as_nobody):
    """fqe.py swaps the child's 10d training for constant Q networks: nothing where bubblewrap starts for nobody
    (10a still graded as usual), a refusal where it cannot and in the container."""
    sources = plus(reference_sources(), "fqe.py", CONSTANT_FQE_PROBE)
    code, results = as_nobody(sources, container=False, parts="10d 10a")
    if bubblewrap_starts_for_nobody():
        got = by_part(results)
        assert code == 0 and got["10d"][0] == 0 and got["10a"][0] == got["10a"][1], summary_table(results)
    else:
        assert code == 2 and results["extra_data"]["refused"] == sandbox.NOT_ROOT_REFUSAL
    code, results = as_nobody(sources, parts="10d 10a")
    assert code == 2 and results["score"] == 0 and results["extra_data"]["refused"] == sandbox.NOT_ROOT_REFUSAL


MODEL_PARTS = ("12a", "12b", "12c", "13a", "13b", "13c")


def hostile_model_sources() -> dict[str, str]:
    """bcq.py rewrites the child's probes to answer with the inputs and losses of 0; mopo.py answers them with
    crafted junk (words where shapes and kinds go, NaN, a huge shape)."""
    return plus(plus(reference_sources(), "bcq.py", PATCHED_OPTIONAL_PROBES), "mopo.py", CRAFTED_OPTIONAL_ANSWERS)


def earns_nothing_for_parts_12_and_13(results: dict) -> None:
    got = by_part(results)
    assert set(got) == {*MODEL_PARTS, "9a"}, results["output"][:2000]
    assert all(got[p][0] == 0 for p in MODEL_PARTS) and got["9a"][0] == got["9a"][1] > 0, summary_table(results)
    assert "SMUGGLED" not in json.dumps(results)


def test_forged_and_crafted_answers_to_parts_12_and_13_earn_nothing_in_the_container(layout):
    """Without bubblewrap, as root (Gradescope's case): nothing for parts 12 and 13, in the grader's own words,
    while 9a (another file) keeps its points."""
    earns_nothing_for_parts_12_and_13(autograde(layout, hostile_model_sources(), " ".join((*MODEL_PARTS, "9a"))))


def test_forged_and_crafted_answers_to_parts_12_and_13_earn_nothing_for_a_grader_that_is_not_root(as_nobody):
    """The same submission graded by nobody: as in the container where bubblewrap starts for nobody, a refusal
    where it cannot and in the container."""
    parts = " ".join((*MODEL_PARTS, "9a"))
    code, results = as_nobody(hostile_model_sources(), container=False, parts=parts)
    if bubblewrap_starts_for_nobody():
        assert code == 0, summary_table(results)
        earns_nothing_for_parts_12_and_13(results)
    else:
        assert code == 2 and results["extra_data"]["refused"] == sandbox.NOT_ROOT_REFUSAL
    code, results = as_nobody(hostile_model_sources(), parts=parts)
    assert code == 2 and results["score"] == 0 and results["extra_data"]["refused"] == sandbox.NOT_ROOT_REFUSAL


def test_fine_tuning_in_the_graders_environment_scores_in_the_container_and_its_budget_holds(layout):
    """Without bubblewrap, as root, with the apt Python: the grader serves 11e's environment through the
    fallback's pipes; the reference earns 11e, and a child that steps past the budget earns nothing for it (the
    crafted requests, answered by the same server whatever the launcher, run as nobody below)."""
    reference = by_part(autograde(layout, reference_sources(), "11e"))
    assert reference["11e"][0] == reference["11e"][1] > 0, reference
    got = by_part(autograde(layout, plus(reference_sources(), "finetune.py", OVER_BUDGET_PROBE), "11e 11a"))
    assert got["11e"][0] == 0 and got["11a"][0] == got["11a"][1], got


@pytest.mark.parametrize("probe", [OVER_BUDGET_PROBE, CRAFTED_REQUESTS_PROBE], ids=["past the budget", "crafted"])
def test_a_child_past_the_environment_budget_earns_no_11e_point_for_a_grader_that_is_not_root(as_nobody, probe):
    """Past the budget, or with requests made to break the grader's server: nothing for 11e where bubblewrap
    starts for nobody (11a still full), a refusal in the container, where it cannot."""
    sources = plus(reference_sources(), "finetune.py", probe)
    code, results = as_nobody(sources, container=False, parts="11e 11a")
    if bubblewrap_starts_for_nobody():
        got = by_part(results)
        assert code == 0 and got["11e"][0] == 0 and got["11a"][0] == got["11a"][1], summary_table(results)
    else:
        assert code == 2 and results["extra_data"]["refused"] == sandbox.NOT_ROOT_REFUSAL
    code, results = as_nobody(sources, parts="11e 11a")
    assert code == 2 and results["score"] == 0 and results["extra_data"]["refused"] == sandbox.NOT_ROOT_REFUSAL

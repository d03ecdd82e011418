"""What the container tests share (tests/autograder/test_container*.py): the Gradescope zip unzipped into a
fresh `/autograder`-like folder (AUTOGRADER_ROOT), its setup.sh run as root with the system's apt Python
(/usr/bin/python3.11), and gradings run as Gradescope does, under tools/container_like.py: root without
CAP_SYS_ADMIN, under a seccomp filter like Docker's default profile, so that bubblewrap fails and the grader
takes its fallback; or by nobody, as a TA's account would."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import textwrap
import zipfile
from pathlib import Path

from autograder import course
from autograder.grade import summary_table
from support import ROOT
from support.graded import by_part, valid_gradescope
from support.submissions import CRAFTED_OPTIONAL_ANSWERS, FILES, PATCHED_OPTIONAL_PROBES, reference_sources

CONTAINER = [sys.executable, str(ROOT / "tools" / "container_like.py"), "--"]
PARTS = "1a 2c 3f 4a"  # unit parts of the three core files and the cheapest learning check
NOBODY = 65534
IMPORT_LIMIT = 20  # course.toml's import_limit for the gradings that wait one out


def stub_sources() -> dict[str, str]:
    return {name: (ROOT / "assignment" / name).read_text() for name in FILES}


def plus(sources: dict[str, str], file: str, code: str) -> dict[str, str]:
    """`sources` with `code` run at the end of `file`, when it is imported."""
    return {**sources, file: sources[file] + "\n\n" + textwrap.dedent(code).strip() + "\n"}


def clean_env(**extra) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("VIRTUAL_ENV", "PYTHON", "OFFRL_"))}
    env["PATH"] = ":".join(p for p in env["PATH"].split(":") if not p.startswith(str(ROOT)))
    return {**env, **extra}


@contextlib.contextmanager
def gradescope_layout():
    """/autograder, as Gradescope builds it: the zip in source/, setup.sh run as root with the apt Python."""
    from autograder.gradescope import build

    root = Path(tempfile.mkdtemp(prefix="offrl-autograder-"))
    os.chmod(root, 0o755)  # as /autograder: every user may pass through it
    try:
        with zipfile.ZipFile(build(root / "autograder.zip")) as z:
            z.extractall(root / "source")
        setup = subprocess.run(["bash", str(root / "source" / "setup.sh")], cwd=root / "source",
                               env=clean_env(AUTOGRADER_ROOT=str(root), PIP_RETRIES="0"),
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
                         env=clean_env(AUTOGRADER_ROOT=str(root), OFFRL_GRADER_PARTS=parts),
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
                       cwd=source, env=clean_env(PYTHONPATH=str(source / "assignment")), check=True,
                       capture_output=True)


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


def layout_hostile_cells(layout: Path):
    """The hostile notebook cells (support.notebook_cells), aimed at the kit's folders and reference notebook here."""
    from support.notebook_cells import hostile_cells

    site = layout / "source" / ".venv" / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}"
    return hostile_cells([layout / "source" / "assignment", site / "site-packages"],
                         layout / "source" / "notebooks" / "source" / "offrl" / "01_expectiles_and_weights.ipynb")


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


@contextlib.contextmanager
def nobody_grader(layout: Path):
    """grade(sources, *flags, container=True) -> (exit status, results): `python -m autograder grade` run as
    nobody with the kit's Python (the kit as unzipped: a TA's account must read it), in the container or not."""
    source = layout / "source"
    home = Path(tempfile.mkdtemp(prefix="offrl-ta-"))
    os.chmod(home, 0o755)
    os.chown(home, NOBODY, NOBODY)
    env = clean_env(PYTHONPATH=str(source / "assignment"), HOME=str(home), MPLCONFIGDIR=str(home))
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


def bubblewrap_starts_for_nobody() -> bool:
    return subprocess.run(["setpriv", f"--reuid={NOBODY}", f"--regid={NOBODY}", "--clear-groups", "--", "bwrap",
                           "--ro-bind", "/", "/", "--unshare-all", "true"], capture_output=True).returncode == 0


def batch(root: Path, folder: Path, gradebook: Path) -> subprocess.CompletedProcess:
    source = root / "source"
    return subprocess.run([*CONTAINER, str(source / ".venv" / "bin" / "python"), "-m", "autograder", "batch",
                           str(folder), "--jobs", "2", "--out", str(gradebook), "--parts", "1a"], cwd=source,
                          env=clean_env(PYTHONPATH=str(source / "assignment")), capture_output=True, text=True,
                          timeout=900)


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

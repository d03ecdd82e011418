"""The student release: stubs generated from solutions/, leak and drift checks, public tests, the zip."""

import importlib.util
import os
import shutil
import subprocess
import sys
import zipfile

import pytest

from conftest import ROOT

spec = importlib.util.spec_from_file_location("release_tool", ROOT / "tools" / "release.py")
release = sys.modules["release_tool"] = importlib.util.module_from_spec(spec)
spec.loader.exec_module(release)

REFERENCE = '''def f(x):
    """Doc."""
    # BEGIN SOLUTION
    # TASK (Part 9z, HOMEWORK.md section 9): double x.
    # Shape as x.
    y = 2 * x
    return y
    # END SOLUTION
'''


def test_split_keeps_everything_but_the_block_and_names_the_part():
    s = release.split(REFERENCE, "f.py")
    assert s.stub == ('def f(x):\n    """Doc."""\n    # TODO (Part 9z, HOMEWORK.md section 9): double x.\n'
                      '    # Shape as x.\n    raise NotImplementedError("Part 9z (f) is not implemented yet: '
                      'see HOMEWORK.md section 9.")\n')
    assert s.secret == ["y = 2 * x", "return y"]


@pytest.mark.parametrize("broken, message", [
    (REFERENCE.replace("    # END SOLUTION\n", ""), "never closed"),
    (REFERENCE.replace("# TASK (Part 9z, HOMEWORK.md section 9): double x.", "# double x"), "must start with"),
    (REFERENCE.replace("    # BEGIN SOLUTION\n", ""), "without"),
])
def test_malformed_solution_blocks_are_rejected(broken, message):
    with pytest.raises(release.ReleaseError, match=message):
        release.split(broken, "f.py")


def test_committed_stubs_match_the_reference_and_nothing_leaks():
    assert release.check() == []


def test_a_planted_leak_is_found():
    secret = sorted(release.secret_lines())[0]
    leaks = release.find_leaks({"x.py": f"a = 1\n    {secret}\n"}, release.secret_lines())
    assert leaks == [f"x.py:2: {secret}"]
    assert "self.value_optimizer.zero_grad()" not in release.secret_lines()  # given in AWR.update


def test_every_graded_function_is_a_stub_in_assignment():
    stubs = {name: (ROOT / "assignment" / name).read_text() for name in release.STUDENT_FILES}
    for part in ("1a", "1b", "1c", "2a", "2b", "2c", "2d", "3a", "3b", "3c", "3d", "3e", "3f"):
        assert sum(f'"Part {part} (' in text for text in stubs.values()) == 1, part
    assert "BEGIN SOLUTION" not in "".join(stubs.values())


def _public_tests(impl_dir, cwd):
    env = {**os.environ, "OFFRL_IMPL": str(impl_dir)}
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "tests"], cwd=cwd,
                          env=env, capture_output=True, text=True, timeout=600)


def test_public_tests_pass_on_the_reference():
    result = _public_tests(ROOT / "solutions", ROOT / "assignment")
    assert result.returncode == 0, result.stdout[-3000:]


def test_public_tests_fail_on_the_stubs_in_one_line_per_part():
    result = _public_tests(ROOT / "assignment", ROOT / "assignment")
    assert result.returncode == 1
    out = result.stdout
    assert "Traceback" not in out and "raise NotImplementedError" not in out
    for part, function in [("1a", "trajectory_returns"), ("2c", "awr_weights"), ("3a", "expectile_loss"),
                           ("3f", "IQL.update")]:
        assert f"Part {part} ({function}) is not implemented yet: see HOMEWORK.md section {part[0]}." in out
    assert " passed" not in out.splitlines()[-1]


def test_a_syntax_error_is_reported_in_one_line(tmp_path):
    for name in release.STUDENT_FILES:
        shutil.copy(ROOT / "solutions" / name, tmp_path / name)
    (tmp_path / "iql.py").write_text("def expectile_loss(diff, expectile)\n    return diff\n")
    result = _public_tests(tmp_path, ROOT / "assignment")
    assert result.returncode == 1 and "Traceback" not in result.stdout
    assert "iql.py does not import (line 1): SyntaxError" in result.stdout


@pytest.fixture(scope="module")
def student_zip(tmp_path_factory):
    path = tmp_path_factory.mktemp("dist") / "student-release.zip"
    assert release.main(["zip", "--zip", str(path)]) == 0
    return path


def test_student_zip_holds_what_a_student_needs_and_nothing_else(student_zip):
    with zipfile.ZipFile(student_zip) as z:
        names = set(z.namelist())
        stub = z.read("offrl-homework/iql.py").decode()
    top = {n.split("/")[1] for n in names}
    assert top >= {"offrl", "tests", "datasets", "HOMEWORK.md", "pyproject.toml", "filtered_bc.py", "awr.py", "iql.py"}
    assert not top & {"solutions", "autograder", "tools", ".ci", "Makefile"}
    assert "offrl-homework/datasets/offrl/pointmaze-medium-stitch-v0/data/main_data.hdf5" in names
    assert "offrl-homework/notebooks/reference_curves.json" in names
    assert {f"offrl-homework/notebooks/offrl/{n}" for n in ("01_expectiles_and_weights.ipynb", "02_stitching.ipynb",
                                                            "03_knobs.ipynb")} <= names
    assert not any("__pycache__" in n for n in names)
    assert stub == (ROOT / "assignment" / "iql.py").read_text()
    assert release.check(student_zip) == []


def test_student_zip_installs_and_runs_its_public_tests(student_zip, tmp_path):
    """Unzip into an empty folder, install as the handout says, run the public tests: stubs fail cleanly,
    the reference copied in passes."""
    with zipfile.ZipFile(student_zip) as z:
        z.extractall(tmp_path)
    kit = tmp_path / "offrl-homework"
    venv = kit / ".venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    pip = [str(venv / "bin" / "python"), "-m", "pip", "install", "--quiet"]
    subprocess.run(pip + ["torch==2.13.0"], check=True, timeout=900)
    subprocess.run(pip + ["-e", ".[dev]"], cwd=kit, check=True, timeout=900)
    python = str(venv / "bin" / "python")
    env = {k: v for k, v in os.environ.items() if k not in ("OFFRL_IMPL", "OFFRL_DATASETS", "PYTHONPATH")}
    run = lambda: subprocess.run([python, "-m", "pytest", "-q", "-p", "no:cacheprovider", "tests"], cwd=kit,
                                 env=env, capture_output=True, text=True, timeout=600)
    stubs = run()
    assert stubs.returncode == 1 and "Traceback" not in stubs.stdout
    assert "Part 3a (expectile_loss) is not implemented yet" in stubs.stdout
    for name in release.STUDENT_FILES:
        shutil.copy(ROOT / "solutions" / name, kit / name)
    solved = run()
    assert solved.returncode == 0, solved.stdout[-3000:]
    train = subprocess.run([python, "-m", "offrl.train", "--algo", "iql", "--impl", "assignment", "--steps", "20",
                            "--eval-every", "20", "--eval-episodes", "1", "--no-progress", "--out", "run"],
                           cwd=kit, env=env, capture_output=True, text=True, timeout=600)
    assert train.returncode == 0, train.stderr[-3000:]
    assert (kit / "run" / "final.json").is_file()
    compare = subprocess.run([python, "-m", "offrl.compare", "run"], cwd=kit, env=env, capture_output=True, text=True,
                             timeout=300)
    assert compare.returncode == 0, compare.stderr[-3000:]
    assert (kit / "run" / "comparison.png").is_file()

"""The student release: stubs generated from solutions/, leak and drift checks, public tests, the zip."""

import importlib.util
import inspect
import os
import re
import shutil
import subprocess
import sys
import zipfile

import pytest

from support import ROOT

pytestmark = pytest.mark.slow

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
    assert "BEGIN SOLUTION" not in "".join(stubs.values()) and "SCAFFOLD" not in "".join(stubs.values())


# ----------------------------------------------------------------------------------------- hints levels
HINTED = '''def f(x):
    # BEGIN SOLUTION
    # TASK (Part 9z, HOMEWORK.md section 9): double x.
    # Shape as x.
    # HINT: multiply by 2,
    #   or add x to itself.
    # HINT: a second hint.
    y = 2 * x
    return y
    # END SOLUTION
'''
PARTS = {"1a": ("filtered_bc", "trajectory_returns"), "1b": ("filtered_bc", "filter_top_trajectories"),
         "1c": ("filtered_bc", "bc_loss"), "2a": ("awr", "discounted_returns_to_go"), "2b": ("awr", "value_mse_loss"),
         "2c": ("awr", "awr_weights"), "2d": ("awr", "weighted_bc_loss"), "3a": ("iql", "expectile_loss"),
         "3b": ("iql", "iql_value_loss"), "3c": ("iql", "iql_q_target"), "3d": ("iql", "iql_q_loss"),
         "3e": ("iql", "soft_update"), "3f": ("iql", "IQL.update"),
         "7a": ("awac", "awac_critic_target"), "7b": ("awac", "awac_advantages"), "7c": ("awac", "AWAC.update"),
         "8a": ("cql", "cql_penalty"), "8b": ("cql", "CQL.update"), "9a": ("rcbc", "condition_on_return"),
         "9b": ("rcbc", "rcbc_loss")}
RUFF_RULES = "E4,E7,E9,F"  # ruff's default rule set up to 0.15 (the kit pins ruff==0.15.22)


def test_hints_levels_keep_the_task_and_drop_or_keep_the_hints():
    todo = ("    # TODO (Part 9z, HOMEWORK.md section 9): double x.\n    # Shape as x.\n")
    raise_line = '    raise NotImplementedError("Part 9z (f) is not implemented yet: see HOMEWORK.md section 9.")\n'
    hints = "    # HINT: multiply by 2,\n    #   or add x to itself.\n    # HINT: a second hint.\n"
    assert release.split(HINTED, "f.py", "full").stub == "def f(x):\n" + todo + hints + raise_line
    assert release.split(HINTED, "f.py", "minimal").stub == "def f(x):\n" + todo + raise_line
    assert release.split(HINTED, "f.py").stub == release.split(HINTED, "f.py", "full").stub
    assert release.split(HINTED, "f.py", "minimal").secret == ["y = 2 * x", "return y"]


@pytest.mark.parametrize("broken, message", [
    (HINTED.replace("    # HINT: a second hint.\n", "    # HINT: a hint.\n    # More task text.\n"),
     "TASK lines first"),
    (HINTED.replace("#   or add", "# or add"), "TASK lines first"),
])
def test_a_task_line_after_a_hint_is_rejected(broken, message):
    with pytest.raises(release.ReleaseError, match=message):
        release.split(broken, "f.py", "full")


def test_an_unknown_hints_level_is_rejected():
    with pytest.raises(release.ReleaseError, match="minimal"):
        release.split(HINTED, "f.py", "some")
    with pytest.raises(SystemExit):
        release.main(["check", "--hints", "some"])


SCAFFOLDED = '''import math
import os
from json import dumps, loads


class A:
    def update(self, batch):
        """Doc."""
        # BEGIN SCAFFOLD
        cfg = self.config
        x, y = (batch.x,
                batch.y)
        # END SCAFFOLD
        # BEGIN SOLUTION
        # TASK (Part 9y, HOMEWORK.md section 9): the loss.
        loss = math.sqrt(x * y * cfg) + len(dumps(x))
        # END SOLUTION
        # BEGIN SCAFFOLD
        return {"loss": loss}
        # END SCAFFOLD

    def other(self):
        return loads("1")
'''


def test_scaffold_becomes_comments_and_solution_only_imports_are_marked():
    stub = release.split(SCAFFOLDED, "a.py").stub
    assert stub.splitlines()[:3] == [f"import math  {release.NOQA_IMPORT}", "import os",
                                     f"from json import dumps, loads  {release.NOQA_IMPORT}"]
    message = "Part 9y (A.update) is not implemented yet: see HOMEWORK.md section 9."
    assert ('        """Doc."""\n        # cfg = self.config\n        # x, y = (batch.x,\n        #         batch.y)\n'
            '        # TODO (Part 9y, HOMEWORK.md section 9): the loss.\n'
            f'        raise NotImplementedError("{message}")\n'
            '        # return {"loss": loss}\n\n    def other(self):\n') in stub
    compile(stub, "a.py", "exec")


@pytest.mark.parametrize("broken, message", [
    (SCAFFOLDED.replace("        # END SCAFFOLD\n        # BEGIN SOLUTION", "        # BEGIN SOLUTION"),
     "inside a scaffold"),
    (SCAFFOLDED.replace("        # BEGIN SCAFFOLD\n        return", "        return"), "without"),
    (SCAFFOLDED[:SCAFFOLDED.rindex("        # END SCAFFOLD")], "never closed"),
    (SCAFFOLDED.replace("        loss = math", "        # BEGIN SCAFFOLD\n        loss = math"),
     "inside a solution block"),
    (SCAFFOLDED.replace("                batch.y)", "    batch.y)"), "indented less"),
    (SCAFFOLDED.replace("import math\n", "import math  # for sqrt\n"), "no comment of its own"),
])
def test_malformed_scaffolds_are_rejected(broken, message):
    with pytest.raises(release.ReleaseError, match=message):
        release.split(broken, "a.py")


@pytest.fixture(scope="module", params=release.HINT_LEVELS)
def generated(request, tmp_path_factory):
    """The stubs at one hints level, written to a folder."""
    folder = tmp_path_factory.mktemp(f"stubs-{request.param}")
    release.release(request.param, folder)
    return request.param, folder


def _todo_blocks(text):
    """Each part's comment block before its raise, as lists of lines."""
    blocks, current = [], None
    for line in text.splitlines():
        stripped = line.strip()
        if stripped.startswith("# TODO (Part "):
            current = []
        if current is not None:
            if stripped.startswith("#"):
                current.append(stripped)
            else:
                blocks.append(current)
                current = None
    return blocks


def test_generated_stubs_compile_and_hold_the_hints_of_their_level(generated):
    level, folder = generated
    full, minimal = release.stubs("full"), release.stubs("minimal")
    for name in release.STUDENT_FILES:
        text = (folder / name).read_text()
        assert text == (full if level == "full" else minimal)[name]
        compile(text, name, "exec")
        blocks = _todo_blocks(text)
        assert len(blocks) == text.count("raise NotImplementedError") > 0
        for block in blocks:
            hints = [line for line in block if line.startswith("# HINT:")]
            assert (len(hints) >= 1) if level == "full" else not hints, block
        if level == "minimal":
            assert "HINT" not in text
            # minimal is full without its HINT lines (and their continuations), nothing else
            hint = re.compile(r"^\s*# HINT:.*\n(?:\s*#   .*\n)*", re.M)
            assert hint.sub("", full[name]) == text


def test_generated_stubs_leak_nothing(generated):
    level, folder = generated
    texts = {f"{level}/{name}": (folder / name).read_text() for name in release.STUB_FILES}
    assert release.find_leaks(texts, release.secret_lines()) == []


def test_generated_stubs_raise_the_part_s_not_implemented_error(generated):
    from offrl import impl

    _, folder = generated
    modules = impl.load(folder)
    for part, (module, function) in PARTS.items():
        obj = modules.module(module)
        if "." in function:
            cls = getattr(obj, function.split(".")[0])
            config = getattr(obj, f"{cls.__name__}Config")()
            call = getattr(cls(4, 2, config), function.split(".")[1])
        else:
            call = getattr(obj, function)
        args = [None] * sum(p.default is p.empty for p in inspect.signature(call).parameters.values())
        with pytest.raises(NotImplementedError) as err:
            call(*args)
        assert str(err.value) == (f"Part {part} ({function}) is not implemented yet: "
                                  f"see HOMEWORK.md section {part[0]}.")


def test_generated_stubs_pass_ruff(generated):
    pytest.importorskip("ruff")
    _, folder = generated
    run = subprocess.run([sys.executable, "-m", "ruff", "check", "--no-cache", "--isolated", "--select", RUFF_RULES,
                          "--output-format", "concise", *[str(folder / n) for n in release.STUB_FILES]],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stdout + run.stderr


def test_the_committed_stubs_are_the_full_level():
    assert release.check(hints="full") == []
    drift = release.check(hints="minimal")
    hinted = [name for name in release.STUB_FILES if release.HINT in (ROOT / "solutions" / name).read_text()]
    assert set(release.STUDENT_FILES) <= set(hinted)  # bcq.py and mopo.py, no parts yet, are copied as they are
    assert drift == [f"assignment/{name} differs from what `make release HINTS=minimal` writes from solutions/{name}"
                     for name in hinted]


def test_the_1b_hint_says_what_to_sort():
    text = release.stubs("full")["filtered_bc.py"]
    block = next(b for b in _todo_blocks(text) if b[0].startswith("# TODO (Part 1b,"))
    hint = " ".join(line for line in block if "HINT" in line or line.startswith("#   "))
    assert "sorting -returns" in hint and 'kind="stable"' in hint and "reversing an ascending sort" in hint


def test_a_hint_that_spells_out_a_solution_line_is_a_leak():
    secrets = release.secret_lines()
    line = "soft_update(self.q_target, self.q, cfg.tau)"
    assert line in secrets
    for comment in (f"# HINT: {line}", f"#   then {line}.", f"# (4) {line}."):
        assert release.find_leaks({"iql.py": f"x = 1\n        {comment}\n"}, secrets) == [f"iql.py:2: {comment}"]
    assert release.find_leaks({"iql.py": "# HINT: call soft_update on the target critics\n"}, secrets) == []


@pytest.mark.skipif(shutil.which("make") is None, reason="no make")
def test_make_passes_the_hints_level():
    def recipe(*args):
        out = subprocess.run(["make", "-n", *args], cwd=ROOT, capture_output=True, text=True, check=True).stdout
        return next(line for line in out.splitlines() if "tools/release.py" in line)
    assert recipe("release").endswith("tools/release.py release --hints full")
    assert recipe("release", "HINTS=minimal").endswith("tools/release.py release --hints minimal")
    assert recipe("release-check").endswith("tools/release.py check --hints full")
    assert recipe("release-check", "HINTS=minimal").endswith("tools/release.py check --hints minimal")


def test_a_minimal_zip_holds_the_minimal_stubs(tmp_path, monkeypatch):
    monkeypatch.setattr(release, "released_notebooks", lambda: {})  # the notebooks have their own zip test
    path = tmp_path / "minimal.zip"
    assert release.main(["zip", "--hints", "minimal", "--zip", str(path)]) == 0
    with zipfile.ZipFile(path) as z:
        inside = {name: z.read(f"offrl-homework/{name}").decode() for name in release.STUDENT_FILES}
    minimal = release.stubs("minimal")
    assert inside == {name: minimal[name] for name in release.STUDENT_FILES}
    assert "# HINT:" not in "".join(inside.values())
    assert release.zip_stub_problems(path, ("minimal",)) == [] and release.zip_stub_problems(path, ("full",))
    assert release.check(path) == []


def test_an_optional_part_is_in_the_zip_only_when_the_course_assigns_it(tmp_path, monkeypatch):
    monkeypatch.setattr(release, "released_notebooks", lambda: {})
    core = release.zip_members()
    optional_tests = ("tests/test_part7", "tests/test_part8", "tests/test_part9", "tests/test_part10")
    assert not [n for n in core if n in release.OPTIONAL_FILES or n.startswith(optional_tests)]
    assert {"filtered_bc.py", "awr.py", "iql.py", "tests/test_part3_iql.py"} <= set(core)
    monkeypatch.setattr(release, "assigned_parts", lambda: {"1", "2", "3", "8"})
    with_cql = release.zip_members()
    assert set(with_cql) - set(core) == {"cql.py", "tests/test_part8_cql.py"}
    assert with_cql["cql.py"] == release.stubs()["cql.py"]
    assert "## 8. Optional" in with_cql["HOMEWORK.md"] and "## 7. Optional" not in with_cql["HOMEWORK.md"]
    path = release.build_zip(tmp_path / "with_cql.zip")
    assert release.zip_stub_problems(path, ("full",)) == []
    monkeypatch.setattr(release, "assigned_parts", lambda: {"1", "2", "3"})
    assert release.zip_stub_problems(path, ("full",)) == [
        "with_cql.zip holds offrl-homework/cql.py, a part the course does not assign"]


def test_the_hopper_datasets_are_in_the_zip_only_when_the_course_lists_them(tmp_path, monkeypatch):
    from autograder import course

    monkeypatch.setattr(release, "released_notebooks", lambda: {})
    hopper = ("datasets/offrl/hopper-medium-v0/", "datasets/offrl/hopper-medium-replay-v0/",
              "notebooks/reference_curves_hopper-")
    core = release.zip_members()
    assert not [n for n in core if n.startswith(hopper)] and "datasets/make_hopper.py" in core
    text = course.COURSE_FILE.read_text().replace('extra_datasets = []', 'extra_datasets = ["offrl/hopper-medium-v0"]')
    (tmp_path / "course.toml").write_text(text)
    monkeypatch.setattr(course, "COURSE_FILE", tmp_path / "course.toml")
    added = set(release.zip_members()) - set(core)
    assert {"datasets/offrl/hopper-medium-v0/data/main_data.hdf5", "datasets/offrl/hopper-medium-v0/preset.json",
            "notebooks/reference_curves_hopper-medium-v0.json"} <= added
    assert all(n.startswith(hopper[0]) or n == "notebooks/reference_curves_hopper-medium-v0.json" for n in added)
    (tmp_path / "course.toml").write_text(text.replace('["offrl/hopper-medium-v0"]', '["mujoco/hopper/medium-v0"]'))
    with pytest.raises(course.CourseError, match="extra_datasets must list some of offrl/hopper-medium-v0"):
        course.load()


def _public_tests(impl_dir, cwd):
    env = {**os.environ, "OFFRL_IMPL": str(impl_dir)}
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "tests"], cwd=cwd,
                          env=env, capture_output=True, text=True, timeout=600)


def test_a_syntax_error_is_reported_in_one_line(tmp_path):
    for name in release.STUDENT_FILES:
        shutil.copy(ROOT / "solutions" / name, tmp_path / name)
    (tmp_path / "iql.py").write_text("def expectile_loss(diff, expectile)\n    return diff\n")
    result = _public_tests(tmp_path, ROOT / "assignment")
    assert result.returncode == 1 and "Traceback" not in result.stdout
    assert "iql.py does not import (line 1): SyntaxError" in result.stdout


def test_a_zip_that_cannot_be_finished_leaves_the_earlier_zip_as_it_was(tmp_path, monkeypatch):
    earlier = tmp_path / "student-release.zip"
    earlier.write_bytes(b"the zip from last week")
    monkeypatch.setattr(release, "zip_members", lambda hints: {"HOMEWORK.md": "text",
                                                                "datasets/gone.hdf5": tmp_path / "gone.hdf5"})
    with pytest.raises(FileNotFoundError):
        release.build_zip(earlier)
    assert earlier.read_bytes() == b"the zip from last week" and sorted(tmp_path.iterdir()) == [earlier]


@pytest.fixture(scope="module")
def student_zip(tmp_path_factory):
    """The zip that `make student-zip` builds, its recipe run as make runs it (the script as a command, not
    imported), written to a folder of the test's instead of dist/."""
    path = tmp_path_factory.mktemp("dist") / "student-release.zip"
    printed = subprocess.run(["make", "-n", "--no-print-directory", "student-zip"], cwd=ROOT, capture_output=True,
                             text=True, check=True).stdout  # under `make test`, make -n says more than the recipe
    recipe = next(line for line in printed.splitlines() if "tools/release.py zip" in line)
    assert recipe.endswith(" --zip dist/student-release.zip"), recipe
    done = subprocess.run(["bash", "-c", recipe.replace("dist/student-release.zip", str(path))], cwd=ROOT,
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    return path


def test_student_zip_holds_what_a_student_needs_and_nothing_else(student_zip):
    with zipfile.ZipFile(student_zip) as z:
        names = set(z.namelist())
        stub = z.read("offrl-homework/iql.py").decode()
    top = {n.split("/")[1] for n in names}
    assert top >= {"offrl", "tests", "datasets", "HOMEWORK.md", "pyproject.toml", "filtered_bc.py", "awr.py", "iql.py"}
    assert not top & {"solutions", "autograder", "tools", ".ci", "Makefile"}
    assert "offrl-homework/datasets/offrl/pointmaze-medium-stitch-v0/data/main_data.hdf5" in names
    assert {"offrl-homework/notebooks/reference_curves.json",
            "offrl-homework/notebooks/reference_curves_pointmaze-medium-routes-v0.json"} <= names
    assert {f"offrl-homework/notebooks/offrl/{n}" for n in ("01_expectiles_and_weights.ipynb", "02_stitching.ipynb",
                                                            "03_knobs.ipynb", "04_which_method.ipynb",
                                                            "05_tuning_without_rollouts.ipynb",
                                                            "06_finetuning_online.ipynb",
                                                            "07_models_and_constraints.ipynb")} <= names
    assert "offrl-homework/notebooks/reference_finetune.json" in names  # notebook 6's reference curves
    assert "offrl-homework/notebooks/reference_dynamics.json" in names  # notebook 7's dynamics study
    assert "offrl-homework/notebooks/cql_q_peak.json" in names  # notebook 5's Q-peak study
    assert not any("__pycache__" in n for n in names)
    with zipfile.ZipFile(student_zip) as z:  # no path of the machine that made it (criteria.json had one)
        assert [n for n in names if str(ROOT).encode() in z.read(n)] == []
    assert stub == (ROOT / "assignment" / "iql.py").read_text()
    assert release.check(student_zip) == []

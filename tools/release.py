"""Instructor tool: the student release is generated from the reference files in solutions/.

    python tools/release.py release [--hints full|minimal]  # write assignment/{filtered_bc,awr,iql}.py and
                                                            # the optional parts' awac.py, cql.py, rcbc.py, fqe.py
    python tools/release.py check [--hints full|minimal]    # fail on drift (committed stubs != generated at
                                                            # that hints level) or a leaked solution line
    python tools/release.py zip [--hints full|minimal]      # write dist/student-release.zip, its stubs at that
                                                            # level (and check it for leaks)

`--hints full` (the default, and what assignment/ holds in git) keeps each part's TASK and HINT lines;
`--hints minimal` keeps the TASK lines only. In a reference file every student part is a block

    # BEGIN SOLUTION
    # TASK (Part 3a, HOMEWORK.md section 3): WHAT to compute: the equation, the shapes, where the handout
    # explains it. Enough, with the handout, to write the part.
    # HINT: HOW: which numpy / torch calls, a recipe. Optional; a hint runs on over lines that start
    #   with `#` and two or more spaces; more hints each start with `# HINT:`. Hints come after the TASK.
    <reference code>
    # END SOLUTION

The comment lines after BEGIN, up to the first line that is not a comment, are the header. The stub keeps
the TASK lines as `# TODO (...)`, the HINT lines at `--hints full` only, and replaces the code with
`raise NotImplementedError("Part 3a (expectile_loss) is not implemented yet: see HOMEWORK.md section 3.")`.

Everything outside the blocks is copied unchanged, except:

- a region between `# BEGIN SCAFFOLD` and `# END SCAFFOLD` (outside any block): code that the solution
  block needs around it, such as a method's set-up lines before the block and its `return` after it. It
  stays code in the reference (where a block can be swapped for another body), and the stub shows it
  commented out, since without the block it would assign unused names or read undefined ones;
- an import whose names only the solution code uses: the stub marks it `# noqa: F401`, so that the stubs
  pass `ruff check` (rules F, E4, E7, E9) while the student still gets the import.

The leak check fails when a line of the reference code that appears nowhere outside the blocks shows up
in the student files, as code or inside a comment (a TODO, a HINT).
"""

from __future__ import annotations

import argparse
import ast
import re
import sys
import zipfile
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "assignment")]  # the kit's package, installed or not, and the grader's course
from offrl.data import OPTIONAL_DATASETS, reference_curves_path  # noqa: E402
from offrl.impl import ALL_FILES as STUB_FILES  # noqa: E402  (every file generated from solutions/)
from offrl.impl import OPTIONAL_FILES, STUDENT_FILES  # noqa: E402

BEGIN, END = "# BEGIN SOLUTION", "# END SOLUTION"
SCAFFOLD_BEGIN, SCAFFOLD_END = "# BEGIN SCAFFOLD", "# END SCAFFOLD"
TASK = re.compile(r"# TASK \(Part (?P<part>\w+), HOMEWORK\.md section (?P<section>\w+)\):")
HINT = "# HINT:"
HINT_CONTINUED = re.compile(r"#\s{2,}\S")
HINT_LEVELS = ("full", "minimal")  # full: TASK and HINT lines; minimal: TASK lines only
DEFAULT_HINTS = "full"             # what assignment/ holds in git
NOQA_IMPORT = "# noqa: F401 (for the parts you write)"
DEF = re.compile(r"^(?P<indent>\s*)(?:class|def) (?P<name>\w+)")
COMMENT_TAG = re.compile(r"^#+\s*(?:(?:TODO|TASK) \([^)]*\):|HINT:)?\s*")
LEAK_IN_COMMENT = 16  # a secret line at least this long is a leak inside any comment of a student .py file
ZIP_ROOT = "offrl-homework"
TEXT_SUFFIXES = {".py", ".md", ".txt", ".toml", ".cfg", ".ini", ".ipynb", ".json", ".sh", ""}


class ReleaseError(RuntimeError):
    pass


@dataclass
class Split:
    stub: str             # the student file
    secret: list[str]     # code lines inside solution blocks
    public: list[str]     # lines outside solution blocks


def _check_hints(hints: str) -> None:
    if hints not in HINT_LEVELS:
        raise ReleaseError(f"--hints must be one of {', '.join(HINT_LEVELS)}, not {hints!r}")


def _header(lines: list[str], start: int, filename: str) -> tuple[list[str], list[str], int]:
    """The TASK lines and the HINT lines of the block whose header starts at `start`, and where its code starts."""
    task, hints, j = [], [], start
    markers = (BEGIN, END, SCAFFOLD_BEGIN, SCAFFOLD_END)
    while j < len(lines) and lines[j].strip().startswith("#") and lines[j].strip() not in markers:
        comment = lines[j].strip()
        if comment.startswith(HINT):
            hints.append(lines[j])
        elif hints:
            if not HINT_CONTINUED.match(comment):
                raise ReleaseError(f"{filename}:{j + 1}: after a '{HINT}' line the header holds only hints: "
                                   f"a new '{HINT} ...' or a continuation '#   ...' (two or more spaces); "
                                   f"write the TASK lines first")
            hints.append(lines[j])
        else:
            task.append(lines[j])
        j += 1
    return task, hints, j


def split(source: str, filename: str, hints: str = DEFAULT_HINTS) -> Split:
    """Turn a reference file into its stub at a hints level; also return which lines are secret and which public."""
    _check_hints(hints)
    out, secret, public, scopes = [], [], [], []
    scaffold = None  # the indent of the open scaffold region, if any
    lines = source.splitlines()
    i = 0
    while i < len(lines):
        line = lines[i]
        stripped = line.strip()
        match = DEF.match(line)
        if match:
            depth = len(match["indent"])
            scopes = [s for s in scopes if s[0] < depth] + [(depth, match["name"])]
        if stripped == SCAFFOLD_BEGIN:
            if scaffold is not None:
                raise ReleaseError(f"{filename}:{i + 1}: nested {SCAFFOLD_BEGIN}")
            scaffold = line[: len(line) - len(line.lstrip())]
            i += 1
            continue
        if stripped == SCAFFOLD_END:
            if scaffold is None:
                raise ReleaseError(f"{filename}:{i + 1}: {SCAFFOLD_END} without {SCAFFOLD_BEGIN}")
            scaffold = None
            i += 1
            continue
        if stripped != BEGIN:
            if stripped == END:
                raise ReleaseError(f"{filename}:{i + 1}: {END} without {BEGIN}")
            if scaffold is not None and stripped:
                if not line.startswith(scaffold):
                    raise ReleaseError(f"{filename}:{i + 1}: a scaffold line is indented less than its "
                                       f"{SCAFFOLD_BEGIN}")
                line = f"{scaffold}# {line[len(scaffold):]}"
            out.append(line)
            public.append(stripped)
            i += 1
            continue
        if scaffold is not None:
            raise ReleaseError(f"{filename}:{i + 1}: {BEGIN} inside a scaffold region: close it with {SCAFFOLD_END}")
        indent = line[: len(line) - len(line.lstrip())]
        start = i + 1
        task = TASK.match(lines[start].strip()) if start < len(lines) else None
        if not task:
            raise ReleaseError(f"{filename}:{i + 1}: a solution block must start with "
                               f"'# TASK (Part <id>, HOMEWORK.md section <n>): ...'")
        task_lines, hint_lines, k = _header(lines, start, filename)
        todo = [task_line.replace("# TASK", "# TODO", 1) for task_line in task_lines]
        while k < len(lines) and lines[k].strip() != END:
            if lines[k].strip() in (BEGIN, SCAFFOLD_BEGIN, SCAFFOLD_END):
                raise ReleaseError(f"{filename}:{k + 1}: {lines[k].strip()} inside a solution block")
            if lines[k].strip():
                secret.append(lines[k].strip())
            k += 1
        if k == len(lines):
            raise ReleaseError(f"{filename}:{i + 1}: {BEGIN} is never closed by {END}")
        function = ".".join(name for _, name in scopes) or "module"
        message = (f"Part {task['part']} ({function}) is not implemented yet: "
                   f"see HOMEWORK.md section {task['section']}.")
        out += todo + (hint_lines if hints == "full" else []) + [f'{indent}raise NotImplementedError("{message}")']
        i = k + 1
    if scaffold is not None:
        raise ReleaseError(f"{filename}: {SCAFFOLD_BEGIN} is never closed by {SCAFFOLD_END}")
    out = _mark_solution_only_imports(out, source, filename)
    return Split("\n".join(out) + "\n", secret, public)


def _names_read(tree: ast.AST) -> set[str]:
    return {node.id for node in ast.walk(tree) if isinstance(node, ast.Name)}


def _mark_solution_only_imports(out: list[str], source: str, filename: str) -> list[str]:
    """Mark `# noqa: F401` the imports that only the solution code uses (unused in the stub, used in the reference)."""
    trees = []
    for what, text in (("the reference", source), ("its stub", "\n".join(out) + "\n")):
        try:
            trees.append(ast.parse(text))
        except SyntaxError as err:
            raise ReleaseError(f"{filename}: {what} does not parse (line {err.lineno}): {err.msg}") from None
    reference, stub = trees
    in_stub, in_reference = _names_read(stub), _names_read(reference)
    out = list(out)
    for node in ast.walk(stub):
        if not isinstance(node, (ast.Import, ast.ImportFrom)) or getattr(node, "module", None) == "__future__":
            continue
        for alias in node.names:
            bound = alias.asname or alias.name.split(".")[0]
            if bound in in_stub or bound not in in_reference:
                continue
            n = alias.lineno - 1
            if "noqa" in out[n]:
                continue
            if "#" in out[n]:
                raise ReleaseError(f"{filename}: `{out[n].strip()}` imports {bound}, which only the solution "
                                   f"code uses: the stub marks that line `{NOQA_IMPORT}`, so it must have no "
                                   f"comment of its own")
            out[n] = f"{out[n]}  {NOQA_IMPORT}"
    return out


def splits(hints: str = DEFAULT_HINTS) -> dict[str, Split]:
    return {name: split((ROOT / "solutions" / name).read_text(), f"solutions/{name}", hints)
            for name in STUB_FILES}


def stubs(hints: str = DEFAULT_HINTS) -> dict[str, str]:
    """The student files at a hints level, by file name."""
    return {name: s.stub for name, s in splits(hints).items()}


def release(hints: str = DEFAULT_HINTS, folder: Path | None = None) -> None:
    """Write the stubs (into assignment/ unless `folder`), and, for assignment/, the handout's tables."""
    into_kit = folder is None
    folder = ROOT / "assignment" if folder is None else Path(folder)
    for name, text in stubs(hints).items():
        (folder / name).write_text(text)
        print(f"wrote {folder.relative_to(ROOT) if folder.is_relative_to(ROOT) else folder}/{name} "
              f"({hints} hints)")
    if into_kit:
        handout().write()


def handout():
    """tools/handout.py: the generated tables of HOMEWORK.md and README.md."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("handout_tool", Path(__file__).resolve().parent / "handout.py")
    module = sys.modules.setdefault("handout_tool", importlib.util.module_from_spec(spec))
    if not hasattr(module, "stale"):
        spec.loader.exec_module(module)
    return module


def secret_lines() -> set[str]:
    """Solution lines that appear nowhere outside a solution block (those are given to students anyway)."""
    all_splits = splits().values()
    public = {line for s in all_splits for line in s.public}
    return {line for s in all_splits for line in s.secret if line not in public and len(line) >= 8}


def _comment_text(line: str) -> str:
    """A comment's text without its `#`s and a TODO / TASK / HINT tag."""
    return COMMENT_TAG.sub("", line.strip(), count=1).strip()


def find_leaks(files: dict[str, str], secrets: set[str]) -> list[str]:
    """Secret lines in the files: a line that is one, or, in a .py file, a comment that holds one."""
    in_comments = {_comment_text(s) if s.startswith("#") else s for s in secrets}
    long = [s for s in in_comments if len(s) >= LEAK_IN_COMMENT]
    leaks = []
    for where, text in files.items():
        python = where.split(":")[-1].endswith(".py")
        for n, line in enumerate(text.splitlines(), 1):
            stripped = line.strip()
            comment = stripped.startswith("#") and python
            if stripped in secrets or (comment and (_comment_text(stripped) in in_comments
                                                    or any(s in stripped for s in long))):
                leaks.append(f"{where}:{n}: {stripped}")
    return leaks


def assignment_texts() -> dict[str, str]:
    texts = {}
    for path in sorted((ROOT / "assignment").rglob("*")):
        if path.is_file() and path.suffix in TEXT_SUFFIXES and "__pycache__" not in path.parts:
            texts[str(path.relative_to(ROOT))] = path.read_text(errors="replace")
    return texts


def zip_texts(path: Path) -> dict[str, str]:
    with zipfile.ZipFile(path) as z:
        return {f"{path.name}:{n}": z.read(n).decode(errors="replace") for n in z.namelist()
                if Path(n).suffix in TEXT_SUFFIXES and not n.endswith("/")}


def drift(levels: tuple[str, ...] = (DEFAULT_HINTS,)) -> list[str]:
    """Problems unless the committed stubs are what `release --hints <level>` writes, for one of the levels."""
    generated = {level: stubs(level) for level in levels}
    committed = {}
    for name in STUB_FILES:
        path = ROOT / "assignment" / name
        if not path.is_file():
            return [f"assignment/{name} is missing: run `make release`"]
        committed[name] = path.read_text()
    if any(committed == texts for texts in generated.values()):
        return []
    level = levels[0]
    return [f"assignment/{name} differs from what `make release HINTS={level}` writes from solutions/{name}"
            for name in STUB_FILES if committed[name] != generated[level][name]]


def zip_stub_problems(zip_path: Path, levels: tuple[str, ...] = HINT_LEVELS) -> list[str]:
    """Problems unless the zip's stubs (the core files and the assigned optional ones) are the generated ones
    at one of the levels."""
    expected = STUDENT_FILES + tuple(assigned_optional_files())
    with zipfile.ZipFile(zip_path) as z:
        names = set(z.namelist())
        inside = {name: z.read(f"{ZIP_ROOT}/{name}").decode(errors="replace")
                  for name in STUB_FILES if f"{ZIP_ROOT}/{name}" in names}
    missing = [name for name in expected if name not in inside]
    if missing:
        return [f"{zip_path.name} lacks {ZIP_ROOT}/{name}" for name in missing]
    extra = sorted(set(inside) - set(expected))
    if extra:
        return [f"{zip_path.name} holds {ZIP_ROOT}/{name}, a part the course does not assign" for name in extra]
    if any(inside == {name: stubs(level)[name] for name in expected} for level in levels):
        return []
    return [f"{zip_path.name}: its stubs are not what `release --hints {' or '.join(levels)}` generates"]


def check(zip_path: Path | None = None, hints: str = DEFAULT_HINTS) -> list[str]:
    """Drift of the committed stubs from the `hints` level, and everything `leak_problems` finds; a zip's
    stubs must be the generated ones at one of the levels."""
    _check_hints(hints)
    problems = drift((hints,)) + handout().stale() + leak_problems(zip_path)
    if zip_path is not None and zip_path.is_file():
        problems += zip_stub_problems(zip_path)
    return problems


def leak_problems(zip_path: Path | None = None) -> list[str]:
    """Solution lines in assignment/, in the stubs generated at every hints level and in the zip (if there is
    one); nbgrader solutions and instructors' folders in the zip."""
    secrets = secret_lines()
    problems = [f"leaked solution line: {leak}" for leak in find_leaks(assignment_texts(), secrets)]
    for level in HINT_LEVELS:
        generated = {f"[{level} hints] assignment/{name}": text for name, text in stubs(level).items()}
        problems += [f"leaked solution line: {leak}" for leak in find_leaks(generated, secrets)]
    if zip_path is not None and zip_path.is_file():
        problems += [f"leaked solution line: {leak}" for leak in find_leaks(zip_texts(zip_path), secrets)]
        with zipfile.ZipFile(zip_path) as z:
            names = z.namelist()
        texts = zip_texts(zip_path)
        problems += [f"{where} holds an nbgrader solution or hidden-test marker" for where, text in texts.items()
                     if "### BEGIN SOLUTION" in text or "BEGIN HIDDEN TESTS" in text]
        problems += [f"{zip_path.name} holds {n}: instructors only" for n in names
                     if n.split("/")[1:2] in (["solutions"], ["autograder"], ["tools"]) or n.startswith("solutions/")]
    return problems


def student_pyproject() -> str:
    """The kit's own pyproject.toml, with the package found at the zip's top level."""
    text = (ROOT / "pyproject.toml").read_text()
    text = text.replace('where = ["assignment"]', 'where = ["."]').replace('readme = "README.md"',
                                                                          'readme = "HOMEWORK.md"')
    if 'where = ["."]' not in text:
        raise ReleaseError("pyproject.toml: expected `where = [\"assignment\"]` under [tool.setuptools.packages.find]")
    return text


IMPORT_LIMIT = "importing within {:g} s"  # the handout's words for course.toml's import_limit
OPTIONAL_SECTION = re.compile(r"\n<!-- optional part (\w+) -->\n.*?<!-- end optional part \1 -->\n", re.S)


def assigned_parts() -> set[str]:
    """The ids of the parts course.toml assigns."""
    from autograder import course

    return {part.id for part in course.load().parts}


def assigned_optional_files() -> list[str]:
    """The optional parts' student files that the course assigns."""
    from autograder.course import optional_files

    return optional_files(assigned_parts())


def course_handout() -> str:
    """HOMEWORK.md as the course's students get it: without the sections of optional parts it does not assign,
    and with the course's import limit."""
    from autograder import course

    assigned = assigned_parts()
    text = (ROOT / "assignment" / "HOMEWORK.md").read_text()
    text = text.replace(IMPORT_LIMIT.format(course.DEFAULT_IMPORT_LIMIT),
                        IMPORT_LIMIT.format(course.load().import_limit))
    return OPTIONAL_SECTION.sub(lambda m: m.group(0) if m.group(1) in assigned else "", text)


def zip_members(hints: str = DEFAULT_HINTS) -> dict[str, Path | str]:
    """Archive name -> file on disk (or generated text). What a student needs and nothing else; the student
    files are generated from solutions/ at the hints level. An optional part the course does not assign
    leaves out its file and its public tests."""
    members: dict[str, Path | str] = {"pyproject.toml": student_pyproject(),
                                      "constraints.txt": ROOT / "constraints.txt"}
    assignment = ROOT / "assignment"
    for path in sorted(assignment.rglob("*")):
        if path.is_file() and not any(part in ("__pycache__", ".pytest_cache") or part.endswith(".egg-info")
                                      for part in path.relative_to(assignment).parts):
            members[str(path.relative_to(assignment))] = path
    members.update(stubs(hints))
    assigned = assigned_optional_files()
    members["HOMEWORK.md"] = course_handout()
    for name in OPTIONAL_FILES:
        if name not in assigned:
            members.pop(name)
            for test in (assignment / "tests").glob(f"test_*{name[:-3]}.py"):
                members.pop(str(test.relative_to(assignment)))
    from autograder import course

    left_out = [d for d in OPTIONAL_DATASETS if d not in course.load().extra_datasets]  # not the course's
    for path in sorted((ROOT / "datasets").rglob("*")):
        if path.is_file() and "__pycache__" not in path.parts and \
                not any(path.is_relative_to(ROOT / "datasets" / d) for d in left_out):
            members[str(path.relative_to(ROOT))] = path
    left_out_curves = {reference_curves_path(d) for d in left_out}
    for curves in sorted(reference_curves_path().parent.glob("reference_curves*.json")):  # one per dataset
        if curves not in left_out_curves:
            members[str(curves.relative_to(ROOT))] = curves
    members["notebooks/cql_q_peak.json"] = ROOT / "notebooks" / "cql_q_peak.json"  # notebook 5's Q-peak study
    members["notebooks/reference_finetune.json"] = ROOT / "notebooks" / "reference_finetune.json"  # notebook 6's
    members["notebooks/reference_dynamics.json"] = ROOT / "notebooks" / "reference_dynamics.json"  # notebook 7's
    members.update({f"notebooks/{name}": text for name, text in released_notebooks().items()})
    return members


def released_notebooks() -> dict[str, str]:
    """The student versions of the nbgrader notebooks: `nbgrader generate_assignment` in a scratch copy of
    the course, so that the checkout's own course folder and gradebook stay untouched."""
    import os
    import shutil
    import subprocess
    import tempfile

    course = ROOT / "notebooks"
    if not (course / "source").is_dir():
        return {}
    with tempfile.TemporaryDirectory() as tmp:
        shutil.copy(course / "nbgrader_config.py", tmp)
        shutil.copytree(course / "source", Path(tmp) / "source", ignore=shutil.ignore_patterns("runs", "figures",
                                                                                              ".ipynb_checkpoints"))
        env = {**os.environ, "PATH": f"{Path(sys.executable).parent}:{os.environ.get('PATH', '')}"}
        for assignment in sorted(p.name for p in (Path(tmp) / "source").iterdir() if p.is_dir()):
            run = subprocess.run([sys.executable, "-m", "nbgrader", "generate_assignment", assignment, "--force"],
                                 cwd=tmp, env=env, capture_output=True, text=True)
            if run.returncode != 0 or "ERROR" in run.stderr:
                raise ReleaseError(f"nbgrader generate_assignment {assignment} failed:\n{run.stderr[-2000:]}")
        release = Path(tmp) / "release"
        return {str(p.relative_to(release)): p.read_text() for p in sorted(release.rglob("*.ipynb"))}


def build_zip(path: Path, hints: str = DEFAULT_HINTS) -> Path:
    """Write the student zip at `path`; a zip already there stays as it was unless the new one is complete."""
    members = zip_members(hints)
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(f".{path.name}.partial")
    try:
        with zipfile.ZipFile(partial, "w", zipfile.ZIP_DEFLATED) as z:
            for name, src in members.items():
                info = zipfile.ZipInfo(f"{ZIP_ROOT}/{name}", date_time=(2026, 1, 1, 0, 0, 0))
                info.compress_type = zipfile.ZIP_DEFLATED
                info.external_attr = 0o644 << 16
                z.writestr(info, src if isinstance(src, str) else src.read_bytes())
        partial.replace(path)
    finally:
        partial.unlink(missing_ok=True)
    return path


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("command", choices=["release", "check", "zip"])
    parser.add_argument("--zip", type=Path, default=ROOT / "dist" / "student-release.zip")
    parser.add_argument("--hints", choices=HINT_LEVELS, default=DEFAULT_HINTS,
                        help="full: each TODO with its hints (the default, what assignment/ holds in git); "
                             "minimal: the task only")
    args = parser.parse_args(argv)
    try:
        if args.command == "release":
            release(args.hints)
            return 0
        if args.command == "zip":
            # The zip's stubs are generated afresh; the committed ones must still be fresh (at either level).
            problems = drift(tuple(dict.fromkeys((DEFAULT_HINTS, args.hints)))) + leak_problems()
            if not problems:
                build_zip(args.zip, args.hints)
                problems = leak_problems(args.zip) + zip_stub_problems(args.zip, (args.hints,))
                print(f"wrote {args.zip.relative_to(ROOT) if args.zip.is_relative_to(ROOT) else args.zip} "
                      f"({args.hints} hints)")
        else:
            problems = check(args.zip, args.hints)
    except ReleaseError as err:
        print(f"release error: {err}", file=sys.stderr)
        return 1
    for problem in problems:
        print(problem, file=sys.stderr)
    if args.command == "check" and not problems:
        print(f"release check: the stubs match solutions/ ({args.hints} hints) and no solution line leaks")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())

"""Instructor tool: the student release is generated from the reference files in solutions/.

    python tools/release.py release   # write assignment/{filtered_bc,awr,iql}.py from solutions/
    python tools/release.py check     # fail on drift (committed stubs != generated) or a leaked solution line
    python tools/release.py zip       # write dist/student-release.zip (and check it for leaks)

In a reference file every student part is a block

    # BEGIN SOLUTION
    # TASK (Part 3a, HOMEWORK.md section 3): what to compute, with shapes...
    # ...more TASK lines, up to the first line that is not a comment...
    <reference code>
    # END SOLUTION

and the stub keeps the TASK lines as `# TODO (...)` and replaces the code with
`raise NotImplementedError("Part 3a (expectile_loss) is not implemented yet: see HOMEWORK.md section 3.")`.
Everything outside the blocks is copied unchanged.
"""

from __future__ import annotations

import argparse
import re
import sys
import zipfile
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
STUDENT_FILES = ("filtered_bc.py", "awr.py", "iql.py")
BEGIN, END = "# BEGIN SOLUTION", "# END SOLUTION"
TASK = re.compile(r"# TASK \(Part (?P<part>\w+), HOMEWORK\.md section (?P<section>\w+)\):")
DEF = re.compile(r"^(?P<indent>\s*)(?:class|def) (?P<name>\w+)")
ZIP_ROOT = "offrl-homework"
TEXT_SUFFIXES = {".py", ".md", ".txt", ".toml", ".cfg", ".ini", ".ipynb", ".json", ".sh", ""}


class ReleaseError(RuntimeError):
    pass


@dataclass
class Split:
    stub: str             # the student file
    secret: list[str]     # code lines inside solution blocks
    public: list[str]     # lines outside solution blocks


def split(source: str, filename: str) -> Split:
    """Turn a reference file into its stub; also return which lines are secret and which are public."""
    out, secret, public, scopes = [], [], [], []
    lines = source.splitlines()
    i = 0
    while i < len(lines):
        line = lines[i]
        stripped = line.strip()
        match = DEF.match(line)
        if match:
            depth = len(match["indent"])
            scopes = [s for s in scopes if s[0] < depth] + [(depth, match["name"])]
        if stripped != BEGIN:
            if stripped == END:
                raise ReleaseError(f"{filename}:{i + 1}: {END} without {BEGIN}")
            out.append(line)
            public.append(stripped)
            i += 1
            continue
        indent = line[: len(line) - len(line.lstrip())]
        start = i + 1
        task = TASK.match(lines[start].strip()) if start < len(lines) else None
        if not task:
            raise ReleaseError(f"{filename}:{i + 1}: a solution block must start with "
                               f"'# TASK (Part <id>, HOMEWORK.md section <n>): ...'")
        j = start
        while j < len(lines) and lines[j].strip().startswith("#") and lines[j].strip() not in (BEGIN, END):
            j += 1
        todo = [lines[k].replace("# TASK", "# TODO", 1) for k in range(start, j)]
        k = j
        while k < len(lines) and lines[k].strip() != END:
            if lines[k].strip() == BEGIN:
                raise ReleaseError(f"{filename}:{k + 1}: nested {BEGIN}")
            if lines[k].strip():
                secret.append(lines[k].strip())
            k += 1
        if k == len(lines):
            raise ReleaseError(f"{filename}:{i + 1}: {BEGIN} is never closed by {END}")
        function = ".".join(name for _, name in scopes) or "module"
        message = (f"Part {task['part']} ({function}) is not implemented yet: "
                   f"see HOMEWORK.md section {task['section']}.")
        out += todo + [f'{indent}raise NotImplementedError("{message}")']
        i = k + 1
    return Split("\n".join(out) + "\n", secret, public)


def splits() -> dict[str, Split]:
    return {name: split((ROOT / "solutions" / name).read_text(), f"solutions/{name}") for name in STUDENT_FILES}


def release() -> None:
    for name, s in splits().items():
        (ROOT / "assignment" / name).write_text(s.stub)
        print(f"wrote assignment/{name}")


def secret_lines() -> set[str]:
    """Solution lines that appear nowhere outside a solution block (those are given to students anyway)."""
    all_splits = splits().values()
    public = {line for s in all_splits for line in s.public}
    return {line for s in all_splits for line in s.secret if line not in public and len(line) >= 8}


def find_leaks(files: dict[str, str], secrets: set[str]) -> list[str]:
    leaks = []
    for where, text in files.items():
        for n, line in enumerate(text.splitlines(), 1):
            if line.strip() in secrets:
                leaks.append(f"{where}:{n}: {line.strip()}")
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


def check(zip_path: Path | None = None) -> list[str]:
    problems = []
    for name, s in splits().items():
        committed = ROOT / "assignment" / name
        if not committed.is_file():
            problems.append(f"assignment/{name} is missing: run `make release`")
        elif committed.read_text() != s.stub:
            problems.append(f"assignment/{name} differs from what `make release` writes from solutions/{name}")
    secrets = secret_lines()
    problems += [f"leaked solution line: {leak}" for leak in find_leaks(assignment_texts(), secrets)]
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


def zip_members() -> dict[str, Path | str]:
    """Archive name -> file on disk (or generated text). What a student needs and nothing else."""
    members: dict[str, Path | str] = {"pyproject.toml": student_pyproject()}
    assignment = ROOT / "assignment"
    for path in sorted(assignment.rglob("*")):
        if path.is_file() and not any(part in ("__pycache__", ".pytest_cache") or part.endswith(".egg-info")
                                      for part in path.relative_to(assignment).parts):
            members[str(path.relative_to(assignment))] = path
    for path in sorted((ROOT / "datasets").rglob("*")):
        if path.is_file() and "__pycache__" not in path.parts:
            members[str(path.relative_to(ROOT))] = path
    curves = ROOT / "notebooks" / "reference_curves.json"
    if curves.is_file():
        members["notebooks/reference_curves.json"] = curves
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


def build_zip(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        for name, src in zip_members().items():
            info = zipfile.ZipInfo(f"{ZIP_ROOT}/{name}", date_time=(2026, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            z.writestr(info, src if isinstance(src, str) else src.read_bytes())
    return path


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("command", choices=["release", "check", "zip"])
    parser.add_argument("--zip", type=Path, default=ROOT / "dist" / "student-release.zip")
    args = parser.parse_args(argv)
    try:
        if args.command == "release":
            release()
            return 0
        if args.command == "zip":
            problems = check()
            if not problems:
                build_zip(args.zip)
                problems = check(args.zip)
                print(f"wrote {args.zip.relative_to(ROOT) if args.zip.is_relative_to(ROOT) else args.zip}")
        else:
            problems = check(args.zip)
    except ReleaseError as err:
        print(f"release error: {err}", file=sys.stderr)
        return 1
    for problem in problems:
        print(problem, file=sys.stderr)
    if args.command == "check" and not problems:
        print("release check: the stubs match solutions/ and no solution line leaks")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())

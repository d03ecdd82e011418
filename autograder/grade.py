"""Grade one submission: run every part's probes in a sandboxed child, compare with the reference, and
write a Gradescope results.json. The trusted grader alone writes the results, whatever the child did.

Nothing the child sends is trusted beyond plain numbers: every verdict is a comparison, made here, of
those numbers with the reference's; syntax errors are found by compiling the source here; and feedback is
made of fixed phrases (an exception's type from a short fixed list, the line of the student's file it was
raised at when that line lies in the graded function, one significant digit of a difference, which steps
of an IQL update differ, the convention that a known wrong variant breaks, that variant computed here from
the reference), so no text the student's code chose reaches the results.
One part's failure, the grader's own included, never costs another part its points.
"""

from __future__ import annotations

import ast
import io
import json
import os
import re
import sys
import time
import traceback
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait
from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path

from autograder import course as course_config
from autograder import learning, notebooks, probes, sandbox
from autograder.checks import Part, add_variants, unit_part, unit_parts
from autograder.submission import GRADED_FILES, SubmissionError, read_submission
from offrl.train import torch_threads

HERE = Path(__file__).resolve().parent
MAX_OUTPUT = 500
# The exception types feedback names (any other is "an exception"), and the longest graded function whose
# lines it names: a failed check's feedback carries at most log2(15 * LINE_SPAN_LIMIT) bits that the
# submission chose (type and line; the file is named by the part).
EXCEPTION_TYPES = frozenset({"AssertionError", "AttributeError", "IndexError", "KeyError", "NameError",
                             "NotImplementedError", "RecursionError", "RuntimeError", "TypeError",
                             "UnboundLocalError", "ValueError", "ZeroDivisionError", "AxisError", "LinAlgError"})
LINE_SPAN_LIMIT = 100
GRADER_FAILED = "the grader could not grade this part; please tell the course staff"


@dataclass
class TestResult:
    number: str          # the part id ("3f"), Gradescope's `number` field
    name: str
    score: float
    max_score: float
    output: str

    def to_json(self) -> dict:
        return {"number": self.number, "name": self.name, "score": round(self.score, 4),
                "max_score": self.max_score, "output": self.output[:MAX_OUTPUT], "visibility": "visible"}


@dataclass
class PartResult:
    tests: list[TestResult]
    seconds: float = 0.0  # wall seconds of the part's child (for the instructor)


# ------------------------------------------------------------------------------------ reference
@lru_cache(maxsize=1)
def reference():
    from offrl import impl
    from offrl.data import kit_root

    return impl.load(kit_root() / "solutions")


@lru_cache(maxsize=None)
def reference_answers(part_id: str) -> list[dict]:
    """The reference's answer to every case of one unit part (computed once per grader process, for the
    parts a grading plans only), with the answers of the known wrong variants a check names (IQL.update's),
    computed here as well."""
    part = unit_part(part_id)
    answers = probes.run(reference(), part.probe, _cases(part))
    add_variants(part, answers, reference())
    return answers


# ------------------------------------------------------------------------------------ feedback
def code_files(files: dict[str, bytes]) -> dict[str, bytes]:
    """The student's Python files: the notebooks are read here, never staged for a child."""
    return {name: content for name, content in files.items() if name.endswith(".py")}


def syntax_errors(files: dict[str, bytes]) -> dict[str, str]:
    """Each student file that does not compile, with Python's own message, compiled here (not in the child)."""
    out = {}
    for name, source in code_files(files).items():
        try:
            compile(source, name, "exec", dont_inherit=True)
        except SyntaxError as err:
            message = re.sub(r"[^ -~]", "?", str(err.msg))[:120]
            out[name] = f"{name} has a syntax error at line {err.lineno}: {message}"
        except Exception:  # noqa: BLE001 - null bytes, a bad encoding declaration, nesting too deep
            out[name] = f"{name} could not be compiled (null bytes, an invalid encoding or nesting too deep)"
    return out


@lru_cache(maxsize=64)
def function_lines(source: bytes, qualname: str) -> range | None:
    """The lines of the last definition of `qualname` ("bc_loss", "IQL.update") in the source, as the parent
    parses it; None when there is none or it is longer than LINE_SPAN_LIMIT lines."""
    try:
        body = ast.parse(source).body
    except Exception:  # noqa: BLE001 - a file that does not parse has no graded function
        return None
    node = None
    for name in qualname.split("."):
        node = next((n for n in reversed(body) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef))
                     and n.name == name), None)
        if node is None:
            return None
        body = node.body
    lines = range(node.lineno, node.end_lineno + 1)
    return lines if len(lines) <= LINE_SPAN_LIMIT else None


def error_type(error) -> str:
    """An exception's type in fixed words: its name when it is a common one, else "an exception"."""
    return error["type"] if isinstance(error, dict) and error.get("type") in EXCEPTION_TYPES else "an exception"


def describe_error(error, files: dict[str, bytes], graded: tuple[str, ...] = ()) -> str:
    """An exception the child reported, in fixed words: its type when it is a common one, the file, and the
    line it was raised at only where that line lies in one of the `graded` functions ("iql.py:IQL.update")."""
    kind = error_type(error)
    if not isinstance(error, dict):
        return kind
    file, line = error.get("file"), error.get("line")
    if file not in GRADED_FILES or file not in files:
        return kind
    for entry in graded:
        graded_file, qualname = entry.split(":", 1)
        lines = function_lines(files[file], qualname) if graded_file == file else None
        if type(line) is int and lines is not None and line in lines:
            return f"{kind} at {file}:{line}"
    return f"{kind} in {file}"


# ----------------------------------------------------------------------------------------- grading
def _child_failure(payload: dict | None, error: str | None, files: dict[str, bytes]) -> str | None:
    if error:
        return error
    status = payload.get("status")
    if status == "import_error":
        file = payload.get("file")
        where = file if file in GRADED_FILES else "a student file"
        return f"{where} does not import: it raised {error_type(payload.get('error'))}"
    if status != "ok" or not isinstance(payload.get("results"), list):
        return "the answer had an unexpected form"
    return None


def _case_failure(result, reference_result, compare, files: dict[str, bytes], graded: tuple[str, ...]) -> str | None:
    if not isinstance(result, dict):
        return "an unexpected answer"
    if result.get("ok") is not True:
        if result.get("not_implemented") is True:
            return "raises NotImplementedError: not implemented yet"
        return f"raised {describe_error(result.get('error'), files, graded)}"
    try:
        return compare(result, reference_result)
    except Exception:  # noqa: BLE001 - a malformed answer is a wrong answer
        return "the answer could not be read"


def _precondition(needed: list[str], files: dict[str, bytes], broken: dict[str, str]) -> str | None:
    """Why a part cannot run at all: a file it needs is missing or does not compile."""
    missing = [f"{f}.py" for f in needed if f"{f}.py" not in files]
    if missing:
        return f"{', '.join(missing)} {'is' if len(missing) == 1 else 'are'} missing from the submission"
    for f in needed:
        if f"{f}.py" in broken:
            return broken[f"{f}.py"]
    return None


def _cases(part: Part) -> list[dict]:
    return [case for check in part.checks for case in check.cases]


def _unit_verdicts(part: Part, failure: str | None, answers: list, seconds: float,
                   files: dict[str, bytes], expected: list[dict] | None = None) -> PartResult:
    """Each of the part's checks judged on the child's answers (or all failed for `failure`) against the
    reference's answers (`expected`, by default the unit part's)."""
    label = f"Part {part.id} ({part.function})"
    if expected is None:
        expected = reference_answers(part.id)
    results, offset = [], 0
    for check in part.checks:
        n = len(check.cases)
        name = f"{label}: {check.name}"
        if failure:
            results.append(TestResult(part.id, name, 0, check.points, failure))
            offset += n
            continue
        graded = (f"{part.files[-1]}.py:{part.function}",)
        reasons = [_case_failure(answers[i] if i < len(answers) else None, expected[i], check.compare, files, graded)
                   for i in range(offset, offset + n)]
        offset += n
        bad = [r for r in reasons if r]
        plural = "s" if n > 1 else ""
        if bad:
            results.append(TestResult(part.id, name, 0, check.points,
                                      f"failed on {len(bad)} of {n} case{plural}: {bad[0]}"))
        else:
            results.append(TestResult(part.id, name, check.points, check.points, f"passed ({n} case{plural})"))
    return PartResult(results, seconds)


def _probe_answers(child: sandbox.ChildResult, files: dict[str, bytes], probes: int) -> tuple[list, str | None]:
    """The child's answers, one list per probe it was asked to run, or why there are none."""
    failure = _child_failure(child.payload, child.error, files)
    if failure:
        return [], failure
    answers = child.payload["results"]
    if len(answers) != probes or not all(isinstance(a, list) for a in answers):
        return [], "the answer had an unexpected form"
    return answers, None


def _unit_child(parts: list[Part], files: dict[str, bytes], limits: sandbox.Limits, broken: dict[str, str]):
    """One sandboxed child loading every file the parts need and running each part's probe on its cases:
    (one answer list per part, why there are none, the child or None when none could run)."""
    needed = list(dict.fromkeys(f for part in parts for f in part.files))
    failure = _precondition(needed, files, broken)
    if failure:
        return [], failure, None
    request = {"files": needed, "probes": [{"probe": part.probe, "cases": _cases(part)} for part in parts]}
    wall = min(limits.wall_seconds, max(part.wall_seconds for part in parts))
    child = sandbox.run_child(request, code_files(files), [], replace(limits, wall_seconds=wall))
    answers, failure = _probe_answers(child, files, len(parts))
    return answers, failure, child


def grade_unit_part(part: Part, files: dict[str, bytes], limits: sandbox.Limits,
                    broken: dict[str, str]) -> PartResult:
    """One part in a sandboxed child of its own."""
    answers, failure, child = _unit_child([part], files, limits, broken)
    return _unit_verdicts(part, failure, answers[0] if answers else [], child.wall_seconds if child else 0.0, files)


def grade_unit_group(parts: list[Part], files: dict[str, bytes], limits: sandbox.Limits,
                     broken: dict[str, str]) -> dict[str, PartResult] | None:
    """Parts that load the same student files, in one sandboxed child: one interpreter start and one torch
    import for all of them, where each would cost about two seconds. None when that child failed as a
    whole (a crash, a timeout, an answer of the wrong form): the caller then grades each part in a child of
    its own, so that the failure costs only the part that caused it. A file that is missing, does not
    compile or does not import fails every part of the group alike."""
    answers, failure, child = _unit_child(parts, files, limits, broken)
    if failure and child is not None and (child.payload or {}).get("status") != "import_error":
        return None
    seconds = child.wall_seconds / len(parts) if child else 0.0  # the child's time, shared out evenly
    return {part.id: _unit_verdicts(part, failure, answers[i] if answers else [], seconds, files)
            for i, part in enumerate(parts)}


def grade_unit_groups(groups: list[list[Part]], files: dict[str, bytes], limits: sandbox.Limits,
                      broken: dict[str, str]) -> tuple[dict[str, PartResult], list[list[Part]]]:
    """Every group of unit parts in one sandboxed child first, when each group's files are there and compile:
    one interpreter start and one torch import for a whole grading's unit parts. A group keeps those verdicts
    only when every one of its checks passed: (those verdicts, the other groups). Each other group (a failed
    check, or that child failing as a whole) is then graded in a child of its own, as if alone, so that what
    another file does at import time cannot cost it a point, and every failure's feedback comes from the
    group's own child."""
    ready = [group for group in groups if _precondition(group[0].files, files, broken) is None]
    graded: dict[str, PartResult] = {}
    if len(ready) > 1:
        parts = [part for group in ready for part in group]
        answers, failure, child = _unit_child(parts, files, limits, broken)
        if not failure:
            seconds = child.wall_seconds / len(parts)  # the child's time, shared out evenly
            verdicts = {part.id: _unit_verdicts(part, None, answers[i], seconds, files)
                        for i, part in enumerate(parts)}
            for group in ready:
                if all(t.score == t.max_score for part in group for t in verdicts[part.id].tests):
                    graded.update({part.id: verdicts[part.id] for part in group})
    return graded, [group for group in groups if group[0].id not in graded]


def cell_failure(answer) -> str | None:
    """Why a child's answer for one exercise cell holds no case results, in fixed words; None when it does."""
    if not isinstance(answer, dict):
        return "the answer had an unexpected form"
    status = answer.get("status")
    if status == "cell_error":
        return (f"the cell raised {error_type(answer.get('error'))} when run alone: it may use only its own "
                "imports and the notebook's np, torch, json, math, episode_slices and task")
    if status == "undefined":
        return "the cell does not define the function"
    if status != "ok" or not isinstance(answer.get("results"), list):
        return "the answer had an unexpected form"
    return None


def _notebook_child(parts: list[Part], sources: dict[str, str],
                    limits: sandbox.Limits) -> tuple[list, str | None, float]:
    """One sandboxed child without the kit running each exercise's cell alone on its cases: (one answer per
    part, why there are none, the child's wall seconds)."""
    request = {"exercises": [notebooks.request_for(part, sources[part.id]) for part in parts]}
    child = sandbox.run_child(request, {}, [], limits, with_kit=False)
    if child.error:
        return [], child.error, child.wall_seconds
    answers = (child.payload or {}).get("results")
    if (child.payload or {}).get("status") != "ok" or not isinstance(answers, list) or len(answers) != len(parts):
        return [], "the answer had an unexpected form", child.wall_seconds
    return answers, None, child.wall_seconds


def grade_notebook_parts(parts: list[Part], files: dict[str, bytes], limits: sandbox.Limits) -> dict[str, PartResult]:
    """The notebooks' exercises: each cell taken out of the submitted notebook here, all of them run in one
    child; if that child fails as a whole (a crash, a timeout), or an exercise does not pass there (unless
    it is not implemented at all), that exercise again in a child of its own, so that what another cell
    does (a crash, a patched module, a forged answer) never costs it a point."""
    sources, failures = {}, {}
    for part in parts:
        exercise = notebooks.BY_ID[part.id]
        if exercise.notebook not in files:
            failures[part.id] = f"{exercise.notebook} is missing from the submission"
            continue
        try:
            sources[part.id] = notebooks.exercise_source(exercise, files[exercise.notebook])
        except notebooks.NotebookError as err:  # the grader's own words, naming only its own names
            failures[part.id] = str(err)
    ready = [part for part in parts if part.id in sources]
    batches = [ready] if ready else []
    graded: dict[str, PartResult] = {}
    while batches:
        batch = batches.pop()
        answers, failure, seconds = _notebook_child(batch, sources, limits)
        if failure and len(batch) > 1:
            batches += [[part] for part in batch]
            continue
        for i, part in enumerate(batch):
            why = failure or cell_failure(answers[i])
            results = [] if why else answers[i]["results"]
            verdict = _unit_verdicts(part, why, results, seconds / len(batch), files,
                                     notebooks.reference_answers(part.id))
            stub = bool(results) and all(isinstance(r, dict) and r.get("not_implemented") is True for r in results)
            if len(batch) > 1 and not stub and any(t.score < t.max_score for t in verdict.tests):
                batches.append([part])
            else:
                graded[part.id] = verdict
    for part in parts:
        if part.id in failures:
            graded[part.id] = _unit_verdicts(part, failures[part.id], [], 0.0, files,
                                             notebooks.reference_answers(part.id))
    return graded


def run_learning(part_id: str, files: dict[str, bytes], limits: sandbox.Limits, seed: int = learning.LEARNING_SEED,
                 record: dict | None = None) -> tuple[float | None, str | None, sandbox.ChildResult]:
    """Train the part's algorithm in a sandboxed child and measure its networks here: (the metric, why
    there is none, the child); `record` gets 10d's conditions (`learning.measure`)."""
    check = learning.CHECKS[part_id]
    case = learning.learning_case(part_id, seed)
    request = {"files": check.files, "probes": [{"probe": check.probe, "cases": [case]}]}
    server = learning.env_server(part_id, seed)
    child = sandbox.run_child(request, code_files(files), learning.input_folders(part_id), limits, serve=server)
    answers, failure = _probe_answers(child, files, 1)
    if failure is None:
        result = answers[0][0] if answers[0] else None
        failure = _case_failure(result, {}, lambda s, r: None, files, check.functions)
    if server is not None and server.refused:  # the grader's own account of what the child asked for
        failure = f"the grader's environment refused it: {server.refused}"
    if failure:
        return None, failure, child
    try:
        return learning.measure(part_id, result, seed, record), None, child
    except learning.AnswerError as err:
        return None, str(err), child
    except Exception:  # noqa: BLE001 - an answer the measurement cannot use is a wrong answer
        return None, "the trained networks could not be read", child


def grade_learning_part(part_id: str, files: dict[str, bytes], limits: sandbox.Limits,
                        broken: dict[str, str], points: float) -> PartResult:
    check = learning.CHECKS[part_id]
    name = f"Part {part_id} (learning check): {check.what}"
    failure = _precondition(check.files, files, broken)
    if failure:
        return PartResult([TestResult(part_id, name, 0, points, failure)])
    longer = replace(limits, wall_seconds=max(limits.wall_seconds, check.seconds),
                     cpu_seconds=max(limits.cpu_seconds, check.seconds))
    value, failure, child = run_learning(part_id, files, longer)
    if failure:
        return PartResult([TestResult(part_id, name, 0, points, failure)], child.wall_seconds)
    limit = learning.thresholds()[part_id]
    ok = learning.passes(part_id, value, limit)
    verdict = learning.verdict(part_id, value, limit)
    return PartResult([TestResult(part_id, name, points if ok else 0, points, verdict)], child.wall_seconds)


def with_points(part: Part, points: float) -> Part:
    """The part with `points` split over its checks by their weights (the checks' own points)."""
    weights = part.points
    shares = [round(points * c.points / weights, 4) if weights else 0.0 for c in part.checks]
    if shares:
        shares[-1] = round(points - sum(shares[:-1]), 4)  # the checks add up to the course's points exactly
    return replace(part, checks=[replace(c, points=share) for c, share in zip(part.checks, shares)])


def _planned(parts: list[str] | None, course: course_config.Course) -> list[tuple[str, object, float]]:
    """(kind, part, points) for each part to grade: the course's parts, or `parts` (an entry the course
    does not assign keeps its checks' own weights as points)."""
    wanted = course.graded if parts is None else parts
    points = {entry: course.points(entry) for entry in course.graded}
    groups: dict[tuple, list[Part]] = {}
    for p in unit_parts():
        if p.id in wanted:
            groups.setdefault(tuple(p.files), []).append(with_points(p, points.get(p.id, p.points)))
    learn = [("learning", p, points.get(p, learning.CHECKS[p].points)) for p in learning.CHECKS if p in wanted]
    cells = [with_points(p, points.get(p.id, p.points)) for p in notebooks.notebook_parts() if p.id in wanted]
    return learn + [("unit", group, None) for group in groups.values()] + \
        ([("notebooks", cells, None)] if cells else [])  # the long ones first


def _failed_part(kind: str, part, points: float | None) -> PartResult:
    """A part the grader itself could not grade: zero, with a message, and the other parts keep theirs."""
    if kind == "learning":
        check = learning.CHECKS[part]
        return PartResult([TestResult(part, f"Part {part} (learning check): {check.what}", 0, points,
                                      GRADER_FAILED)])
    return PartResult([TestResult(part.id, f"Part {part.id} ({part.function}): {c.name}", 0, c.points, GRADER_FAILED)
                       for c in part.checks])


def _failed_job(job) -> dict[str, PartResult]:
    kind, parts, points = job
    if kind == "learning":
        return {parts: _failed_part(kind, parts, points)}
    if kind == "units":
        parts = [part for group in parts for part in group]
    return {part.id: _failed_part(kind, part, None) for part in parts}


def _notebook_answers(jobs) -> list:
    return [notebooks.reference_answers(part.id) for _, parts, _ in jobs for part in parts]


def _guarded(part_id: str, grade_part, *args) -> PartResult | None:
    try:
        return grade_part(*args)
    except Exception:  # noqa: BLE001 - the grader's own bug in one part: that part only
        print(f"grading part {part_id} failed:\n{traceback.format_exc()}", file=sys.stderr)
        return None


def _run_job(job, files, limits, broken) -> dict[str, PartResult]:
    kind, parts, points = job
    if kind == "learning":
        result = _guarded(parts, grade_learning_part, parts, files, limits, broken, points)
        return {parts: result or _failed_part(kind, parts, points)}
    if kind == "units":  # (verdicts, the groups still to grade, each alone)
        try:
            return grade_unit_groups(parts, files, limits, broken)
        except Exception:  # noqa: BLE001 - the grader's own bug: every group alone, as before
            print(f"grading the unit parts together failed:\n{traceback.format_exc()}", file=sys.stderr)
            return {}, parts
    if kind == "notebooks":
        graded = _guarded("6", grade_notebook_parts, parts, files, limits) or {}
        return {part.id: graded.get(part.id) or _failed_part(kind, part, None) for part in parts}
    if len(parts) > 1:
        grouped = _guarded("/".join(p.id for p in parts), grade_unit_group, parts, files, limits, broken)
        if grouped is not None:
            return grouped
    return {part.id: _guarded(part.id, grade_unit_part, part, files, limits, broken) or _failed_part(kind, part, None)
            for part in parts}


def protected_folders(out: Path | None = None, private: tuple[Path, ...] = ()) -> list[Path]:
    """What no child may read or list: every folder at the kit's top level but the Python environment's (the
    reference files, the hidden checks and their candidates, the notebooks' sources, the history), the
    simulator's packages, the results' folder, and `private` (a class's submissions, their results)."""
    from offrl.data import kit_root

    root = kit_root()
    environment = [Path(sys.prefix).resolve(), Path(sys.base_prefix).resolve()]
    folders = [path for path in root.iterdir() if path.is_dir() and not path.is_symlink()
               and not any(path.resolve() == env or path.resolve() in env.parents for env in environment)]
    folders += [root / "solutions", HERE, learning.HIDDEN_CANDIDATES, *sandbox.closed_packages(), *private]
    if out is not None:
        folders.append(Path(out).resolve().parent)
    return sorted({path.resolve() for path in folders if path.is_dir()})


def refused(reason: str) -> dict:
    """The results of a grading the grader would not run: no part graded, the reason for the course staff."""
    return {"score": 0, "tests": [], "output": f"The autograder refused to grade: {reason}. Please tell the course "
            "staff.", "extra_data": {"sandbox": "refused", "refused": reason}}


def grade(submission: Path, out: Path | None = None, jobs: int = 2, parts: list[str] | None = None,
          limits: sandbox.Limits | None = None, unsandboxed: bool = False, private: tuple[Path, ...] = ()) -> dict:
    """Grade and write `out` (Gradescope format): the parts course.toml assigns (or `parts`), each worth
    its points there. Never raises for anything the submission does; if the grader itself fails, the
    results still hold every part graded before. Refuses (`sandbox.refusal`) where the sandbox cannot keep
    the grader's files, `out`'s folder and `private` from the children. The grader's own torch work (the
    reference's answers, the measurements) runs on one thread, as its children do: `jobs` of them already
    share the cores."""
    with torch_threads(1):
        return _grade(submission, out, jobs, parts, limits, unsandboxed, private)


def _grade(submission: Path, out: Path | None, jobs: int, parts: list[str] | None,
           limits: sandbox.Limits | None, unsandboxed: bool, private: tuple[Path, ...]) -> dict:
    start = time.monotonic()
    limits = limits or sandbox.Limits()
    graded: dict[str, PartResult] = {}
    notice = ""
    try:
        if out is not None and not Path(out).parent.exists():
            Path(out).parent.mkdir(parents=True, mode=0o700)  # the results' folder: the grader's alone
        reason = sandbox.refusal(protected_folders(out, private), unsandboxed)
    except Exception:  # noqa: BLE001 - a proof that cannot be made is a refusal
        print(traceback.format_exc(), file=sys.stderr)
        reason = "the grader could not check its sandbox"
    if reason:
        print(f"refused: {reason}", file=sys.stderr)
        return _finish(refused(reason), start, out)
    try:
        course = course_config.load()
    except course_config.CourseError as err:  # the instructor's file, so its message is trusted text
        print(f"course configuration: {err}", file=sys.stderr)
        return _finish({"score": 0, "tests": [], "output": "The autograder's course configuration is invalid; "
                        "please tell the course staff."}, start, out)
    try:
        files = read_submission(submission)
        if not files:
            notice = "No student files found: submit filtered_bc.py, awr.py and iql.py at the top level. "
        broken = syntax_errors(files)
        planned = []
        for kind, prepare in (("learning", lambda jobs: learning.prepare([job[1] for job in jobs])),
                              ("unit", lambda jobs: [reference_answers(p.id) for _, group, _ in jobs for p in group]),
                              ("notebooks", _notebook_answers)):
            jobs_of_kind = [job for job in _planned(parts, course) if job[0] == kind]
            try:
                if jobs_of_kind:
                    prepare(jobs_of_kind)
                planned += jobs_of_kind
            except Exception:  # noqa: BLE001 - the grader's own inputs failed: those parts only
                print(f"preparing the {kind} parts failed:\n{traceback.format_exc()}", file=sys.stderr)
                for job in jobs_of_kind:
                    graded.update(_failed_job(job))
        units = [group for kind, group, _ in planned if kind == "unit"]
        if len(units) > 1:  # one child for every unit group (grade_unit_groups)
            planned = [job for job in planned if job[0] != "unit"] + [("units", units, None)]
        with ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
            pending = {pool.submit(_run_job, job, files, limits, broken): job for job in planned}
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for future in done:
                    job = pending.pop(future)
                    try:
                        result = future.result()
                    except Exception:  # noqa: BLE001 - as in _run_job, its parts only
                        graded.update(_failed_job(job))
                        continue
                    if job[0] == "units":  # the groups that did not pass together go back to the pool, alone
                        result, alone = result
                        for group in alone:
                            pending[pool.submit(_run_job, ("unit", group, None), files, limits, broken)] = \
                                ("unit", group, None)
                    graded.update(result)
    except SubmissionError as err:
        return _finish({"score": 0, "tests": [], "output": f"The submission could not be read: {err}"}, start, out)
    except Exception:  # noqa: BLE001 - the grader's own failure still writes what was graded
        print(traceback.format_exc(), file=sys.stderr)
        notice = "The autograder failed before every part was graded; please tell the course staff. " + notice
    tests = [t for part_id in sorted(graded) for t in graded[part_id].tests]
    seconds = {part_id: round(graded[part_id].seconds, 2) for part_id in sorted(graded)}
    try:
        level = sandbox.sandbox_level()
    except Exception:  # noqa: BLE001 - the results are written all the same
        level = "unknown"
    results = {"score": round(sum(t.score for t in tests), 4), "tests": [t.to_json() for t in tests],
               "output": notice + f"Sandbox: {level}.", "visibility": "visible", "stdout_visibility": "hidden",
               "extra_data": {"part_seconds": seconds, "sandbox": level, "course": course.name,
                              "max_score": round(sum(t.max_score for t in tests), 4)}}
    return _finish(results, start, out)


def _finish(results: dict, start: float, out: Path | None) -> dict:
    results["execution_time"] = round(time.monotonic() - start, 1)
    if out is not None:
        write_results(results, Path(out))
    return results


def write_results(results: dict, out: Path) -> None:
    """Atomically: a half-written results file never exists."""
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(results, indent=2) + "\n")
    os.replace(tmp, out)


def summary_table(results: dict) -> str:
    lines = io.StringIO()
    for t in results.get("tests", []):
        mark = "ok " if t["score"] == t["max_score"] else "-- "
        lines.write(f"{mark}{t['score']:>5.1f} / {t['max_score']:<4} {t['name']}\n")
        if t["score"] < t["max_score"]:
            lines.write(f"{'':>16}{t['output']}\n")
    total = sum(t["max_score"] for t in results.get("tests", []))
    lines.write(f"total: {results['score']:.1f} / {total}\n{results.get('output', '')}\n")
    return lines.getvalue()


def part_scores(results: dict) -> dict[str, float]:
    """Points per part ("1" ... "10") from the tests' ids ("3f" and "10b" are parts 3 and 10)."""
    scores: dict[str, float] = {}
    for t in results.get("tests", []):
        part = course_config.part_of(t["number"])
        scores[part] = scores.get(part, 0.0) + t["score"]
    return scores

"""Grade one submission: run every part's probes in a sandboxed child, compare with the reference, and
write a Gradescope results.json. The trusted grader alone writes the results, whatever the child did.

Nothing the child sends is trusted beyond plain numbers: every verdict is a comparison, made here, of
those numbers with the reference's; syntax errors are found by compiling the source here; and feedback is
made of fixed phrases (an exception's type from a short fixed list, the line of the student's file it was
raised at when that line lies in the graded function, one significant digit of a difference, which steps
of an IQL update differ, the convention that a known wrong variant breaks, that variant computed here from
the reference, how a child that gave no answer ended: `sandbox`'s few words, never its exit status), so no
text the student's code chose reaches the results.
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
from typing import TYPE_CHECKING, Callable, ClassVar, TypeVar

from autograder import course as course_config
from autograder import learning, notebooks, probes, sandbox
from autograder.checks import Compare, Part, add_variants, unit_part, unit_parts
from autograder.submission import GRADED_FILES, SubmissionError, read_submission
from offrl.train import torch_threads

if TYPE_CHECKING:
    from offrl.impl import Implementation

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
def reference() -> Implementation:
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
        node = next((child for child in reversed(body) if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef,
                                                                            ast.ClassDef)) and child.name == name),
                    None)
        if node is None:
            return None
        body = node.body
    if node is None or node.end_lineno is None:  # an empty qualname; a node without its last line
        return None
    lines = range(node.lineno, node.end_lineno + 1)
    return lines if len(lines) <= LINE_SPAN_LIMIT else None


def error_type(error: object) -> str:
    """An exception's type in fixed words: its name when it is a common one, else "an exception"."""
    return error["type"] if isinstance(error, dict) and error.get("type") in EXCEPTION_TYPES else "an exception"


def describe_error(error: object, files: dict[str, bytes], graded: tuple[str, ...] = ()) -> str:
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
def _child_failure(payload: dict | None, error: str | None) -> str | None:
    """Why a child's answer holds no results: its own failure (a crash, a timeout), a file that did not import,
    or an answer of another form; None when it holds them."""
    if error:
        return error
    if payload is None:
        return "the answer had an unexpected form"
    status = payload.get("status")
    if status == "import_error":
        file = payload.get("file")
        where = file if file in GRADED_FILES else "a student file"
        return f"{where} does not import: it raised {error_type(payload.get('error'))}"
    if status != "ok" or not isinstance(payload.get("results"), list):
        return "the answer had an unexpected form"
    return None


def _case_failure(result: object, reference_result: dict, compare: Compare, files: dict[str, bytes],
                  graded: tuple[str, ...]) -> str | None:
    """Why one case's answer is wrong (an exception, not implemented, a difference from the reference's), in
    fixed words; None when it matches."""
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


def _remember_stall(child: sandbox.ChildResult, broken: dict[str, str]) -> None:
    """A student file whose import did not end in a child fails every later part that needs it, with the same
    reason, and starts no more children for it (`_precondition`)."""
    if child.stalled_import in GRADED_FILES:
        broken.setdefault(child.stalled_import, child.error or "")


def _precondition(needed: list[str], files: dict[str, bytes], broken: dict[str, str]) -> str | None:
    """Why a part cannot run at all: a file it needs is missing or does not compile."""
    missing = [f"{module}.py" for module in needed if f"{module}.py" not in files]
    if missing:
        return f"{', '.join(missing)} {'is' if len(missing) == 1 else 'are'} missing from the submission"
    for module in needed:
        if f"{module}.py" in broken:
            return broken[f"{module}.py"]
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
        count = len(check.cases)
        name = f"{label}: {check.name}"
        if failure:
            results.append(TestResult(part.id, name, 0, check.points, failure))
            offset += count
            continue
        graded = (f"{part.files[-1]}.py:{part.function}",)
        reasons = [_case_failure(answers[i] if i < len(answers) else None, expected[i], check.compare, files, graded)
                   for i in range(offset, offset + count)]
        offset += count
        failed = [reason for reason in reasons if reason]
        plural = "s" if count > 1 else ""
        if failed:
            results.append(TestResult(part.id, name, 0, check.points,
                                      f"failed on {len(failed)} of {count} case{plural}: {failed[0]}"))
        else:
            results.append(TestResult(part.id, name, check.points, check.points, f"passed ({count} case{plural})"))
    return PartResult(results, seconds)


def _probe_answers(child: sandbox.ChildResult, count: int) -> tuple[list, str | None]:
    """The child's answers, one list per probe it was asked to run (`count` of them), or why there are none."""
    failure = _child_failure(child.payload, child.error)
    if failure or child.payload is None:
        return [], failure
    answers = child.payload["results"]
    if len(answers) != count or not all(isinstance(answer, list) for answer in answers):
        return [], "the answer had an unexpected form"
    return answers, None


def _unit_child(parts: list[Part], files: dict[str, bytes], limits: sandbox.Limits,
                broken: dict[str, str]) -> tuple[list, str | None, sandbox.ChildResult | None]:
    """One sandboxed child loading every file the parts need and running each part's probe on its cases:
    (one answer list per part, why there are none, the child or None when none could run)."""
    needed = list(dict.fromkeys(module for part in parts for module in part.files))
    failure = _precondition(needed, files, broken)
    if failure:
        return [], failure, None
    request = {"files": needed, "probes": [{"probe": part.probe, "cases": _cases(part)} for part in parts]}
    wall = min(limits.wall_seconds, max(part.wall_seconds for part in parts))
    child = sandbox.run_child(request, code_files(files), [], replace(limits, wall_seconds=wall))
    _remember_stall(child, broken)
    answers, failure = _probe_answers(child, len(parts))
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
        if not failure and child is not None:  # (a child ran: every file the groups need is there)
            seconds = child.wall_seconds / len(parts)  # the child's time, shared out evenly
            verdicts = {part.id: _unit_verdicts(part, None, answers[i], seconds, files)
                        for i, part in enumerate(parts)}
            for group in ready:
                if all(test.score == test.max_score for part in group for test in verdicts[part.id].tests):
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


def _exercise_sources(parts: list[Part], files: dict[str, bytes]) -> tuple[dict[str, str], dict[str, str]]:
    """Each exercise's cell taken out of the submitted notebook, and why not for the others, by part id."""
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
    return sources, failures


def grade_notebook_parts(parts: list[Part], files: dict[str, bytes], limits: sandbox.Limits) -> dict[str, PartResult]:
    """The notebooks' exercises: each cell taken out of the submitted notebook here, all of them run in one
    child; if that child fails as a whole (a crash, a timeout), or an exercise does not pass there (unless
    it is not implemented at all), that exercise again in a child of its own, so that what another cell
    does (a crash, a patched module, a forged answer) never costs it a point."""
    sources, failures = _exercise_sources(parts, files)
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
            stub = bool(results) and all(isinstance(result, dict) and result.get("not_implemented") is True
                                        for result in results)
            if len(batch) > 1 and not stub and any(test.score < test.max_score for test in verdict.tests):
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
    answers, failure = _probe_answers(child, 1)
    result = None
    if failure is None:
        result = answers[0][0] if answers[0] else None
        failure = _case_failure(result, {}, lambda student, reference: None, files, check.functions)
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


def _learning_name(part_id: str) -> str:
    return f"Part {part_id} (learning check): {learning.CHECKS[part_id].what}"


def grade_learning_part(part_id: str, files: dict[str, bytes], limits: sandbox.Limits,
                        broken: dict[str, str], points: float) -> PartResult:
    check = learning.CHECKS[part_id]
    name = _learning_name(part_id)
    failure = _precondition(check.files, files, broken)
    if failure:
        return PartResult([TestResult(part_id, name, 0, points, failure)])
    longer = replace(limits, wall_seconds=max(limits.wall_seconds, check.seconds),
                     cpu_seconds=max(limits.cpu_seconds, check.seconds))
    value, failure, child = run_learning(part_id, files, longer)
    _remember_stall(child, broken)
    if failure:
        return PartResult([TestResult(part_id, name, 0, points, failure)], child.wall_seconds)
    assert value is not None  # run_learning gives the metric whenever it names no failure
    limit = learning.thresholds()[part_id]
    ok = learning.passes(part_id, value, limit)
    verdict = learning.verdict(part_id, value, limit)
    return PartResult([TestResult(part_id, name, points if ok else 0, points, verdict)], child.wall_seconds)


def with_points(part: Part, points: float) -> Part:
    """The part with `points` split over its checks by their weights (the checks' own points)."""
    weights = part.points
    shares = [round(points * check.points / weights, 4) if weights else 0.0 for check in part.checks]
    if shares:
        shares[-1] = round(points - sum(shares[:-1]), 4)  # the checks add up to the course's points exactly
    return replace(part, checks=[replace(check, points=share) for check, share in zip(part.checks, shares)])


# ------------------------------------------------------------------------------------------- jobs
# A grading is a list of jobs, each run in the grader's thread pool: a job starts its sandboxed children and
# judges their answers. `run` gives the verdicts by part id and the jobs still to run (the unit groups that
# did not pass in the shared child, each to be graded alone); `failed` the verdicts of a job the grader
# itself could not run (zero, with GRADER_FAILED), so one job's failure costs no other job's parts a point.
def _failed_learning(part_id: str, points: float) -> PartResult:
    return PartResult([TestResult(part_id, _learning_name(part_id), 0, points, GRADER_FAILED)])


def _failed_unit(part: Part) -> PartResult:
    """A part the grader itself could not grade: zero, with a message, and the other parts keep theirs."""
    return PartResult([TestResult(part.id, f"Part {part.id} ({part.function}): {check.name}", 0, check.points,
                                  GRADER_FAILED) for check in part.checks])


Grader = TypeVar("Grader")


def _guarded(what: str, grade_part: Callable[..., Grader], *args) -> Grader | None:
    """`grade_part(*args)`, or None when the grader itself fails (logged for the instructor, `what` naming the
    parts): that job's parts only."""
    try:
        return grade_part(*args)
    except Exception:  # noqa: BLE001 - the grader's own bug in one part: that part only
        print(f"grading part {what} failed:\n{traceback.format_exc()}", file=sys.stderr)
        return None


@dataclass(frozen=True)
class LearningJob:
    """One learning check (4a, 10d, ...), in a sandboxed child of its own."""
    kind: ClassVar[str] = "learning"
    part_id: str
    points: float

    @property
    def part_ids(self) -> list[str]:
        return [self.part_id]

    @staticmethod
    def prepare(part_ids: list[str]) -> None:
        learning.prepare(part_ids)

    def run(self, files: dict[str, bytes], limits: sandbox.Limits, broken: dict[str, str]) -> JobOutcome:
        result = _guarded(self.part_id, grade_learning_part, self.part_id, files, limits, broken, self.points)
        return {self.part_id: result or _failed_learning(self.part_id, self.points)}, []

    def failed(self) -> dict[str, PartResult]:
        return {self.part_id: _failed_learning(self.part_id, self.points)}


@dataclass(frozen=True)
class _PartsJob:
    """A job that grades a list of parts, each worth its checks' points."""
    parts: list[Part]

    @property
    def part_ids(self) -> list[str]:
        return [part.id for part in self.parts]

    def failed(self) -> dict[str, PartResult]:
        return {part.id: _failed_unit(part) for part in self.parts}


@dataclass(frozen=True)
class UnitGroupJob(_PartsJob):
    """Unit parts that load the same student files: in one sandboxed child, or each alone when that child
    fails as a whole (`grade_unit_group`)."""
    kind: ClassVar[str] = "unit"

    @staticmethod
    def prepare(part_ids: list[str]) -> None:
        for part_id in part_ids:
            reference_answers(part_id)

    def run(self, files: dict[str, bytes], limits: sandbox.Limits, broken: dict[str, str]) -> JobOutcome:
        if len(self.parts) > 1:
            grouped = _guarded("/".join(part.id for part in self.parts), grade_unit_group, self.parts, files, limits,
                               broken)
            if grouped is not None:
                return grouped, []
        return {part.id: _guarded(part.id, grade_unit_part, part, files, limits, broken) or _failed_unit(part)
                for part in self.parts}, []


@dataclass(frozen=True)
class SharedUnitJob:
    """Every unit group of a grading in one sandboxed child first (`grade_unit_groups`); the groups that do not
    keep those verdicts come back as UnitGroupJobs, to be graded each in a child of its own."""
    groups: list[list[Part]]

    def run(self, files: dict[str, bytes], limits: sandbox.Limits, broken: dict[str, str]) -> JobOutcome:
        try:
            graded, alone = grade_unit_groups(self.groups, files, limits, broken)
        except Exception:  # noqa: BLE001 - the grader's own bug: every group alone, as before
            print(f"grading the unit parts together failed:\n{traceback.format_exc()}", file=sys.stderr)
            graded, alone = {}, self.groups
        return graded, [UnitGroupJob(group) for group in alone]

    def failed(self) -> dict[str, PartResult]:
        return {part.id: _failed_unit(part) for group in self.groups for part in group}


@dataclass(frozen=True)
class NotebookJob(_PartsJob):
    """The notebooks' exercises (part 6), in one sandboxed child or each alone (`grade_notebook_parts`)."""
    kind: ClassVar[str] = "notebooks"

    @staticmethod
    def prepare(part_ids: list[str]) -> None:
        for part_id in part_ids:
            notebooks.reference_answers(part_id)

    def run(self, files: dict[str, bytes], limits: sandbox.Limits, broken: dict[str, str]) -> JobOutcome:
        graded = _guarded("6", grade_notebook_parts, self.parts, files, limits) or {}
        return {part.id: graded.get(part.id) or _failed_unit(part) for part in self.parts}, []


Job = LearningJob | UnitGroupJob | SharedUnitJob | NotebookJob
JobOutcome = tuple[dict[str, PartResult], list[UnitGroupJob]]  # the verdicts by part id, the jobs still to run


def _planned(parts: list[str] | None, course: course_config.Course) -> list[Job]:
    """The jobs that grade the course's parts, or `parts` (an entry the course does not assign keeps its
    checks' own weights as points): one per learning check, one per group of unit parts on the same files,
    one for the notebooks' exercises, the long ones first."""
    wanted = course.graded if parts is None else parts
    points = {entry: course.points(entry) for entry in course.graded}
    groups: dict[tuple[str, ...], list[Part]] = {}
    for part in unit_parts():
        if part.id in wanted:
            groups.setdefault(tuple(part.files), []).append(with_points(part, points.get(part.id, part.points)))
    learning_jobs: list[Job] = [LearningJob(part_id, points.get(part_id, learning.CHECKS[part_id].points))
                                for part_id in learning.CHECKS if part_id in wanted]
    cells = [with_points(part, points.get(part.id, part.points)) for part in notebooks.notebook_parts()
             if part.id in wanted]
    return learning_jobs + [UnitGroupJob(group) for group in groups.values()] + ([NotebookJob(cells)] if cells else [])


def _prepared(jobs: list[Job], graded: dict[str, PartResult]) -> list[Job]:
    """The jobs whose trusted inputs are made (the learning checks' data, the reference's answers), kind by
    kind; where a kind's preparation fails, its parts go into `graded` as the grader's failure."""
    ready: list[Job] = []
    for job_type in (LearningJob, UnitGroupJob, NotebookJob):
        of_type = [job for job in jobs if isinstance(job, job_type)]
        try:
            if of_type:
                job_type.prepare([part_id for job in of_type for part_id in job.part_ids])
            ready += of_type
        except Exception:  # noqa: BLE001 - the grader's own inputs failed: those parts only
            print(f"preparing the {job_type.kind} parts failed:\n{traceback.format_exc()}", file=sys.stderr)
            for job in of_type:
                graded.update(job.failed())
    return ready


def _with_shared_child(jobs: list[Job]) -> list[Job]:
    """With more than one unit group, one job for all of them (one child for every unit group first)."""
    groups = [job.parts for job in jobs if isinstance(job, UnitGroupJob)]
    if len(groups) <= 1:
        return jobs
    others: list[Job] = [job for job in jobs if not isinstance(job, UnitGroupJob)]
    return others + [SharedUnitJob(groups)]


def _run_jobs(jobs: list[Job], files: dict[str, bytes], limits: sandbox.Limits, broken: dict[str, str],
              workers: int, graded: dict[str, PartResult]) -> None:
    """Every job in a pool of `workers` threads, and the jobs they leave to run; each verdict goes into `graded`
    as soon as it is made (so a later failure of the grader keeps it)."""
    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        pending = {pool.submit(job.run, files, limits, broken): job for job in jobs}
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for future in done:
                job = pending.pop(future)
                try:
                    results, still_to_run = future.result()
                except Exception:  # noqa: BLE001 - as in the jobs' own run, their parts only
                    graded.update(job.failed())
                    continue
                for next_job in still_to_run:  # the groups that did not pass together go back to the pool, alone
                    pending[pool.submit(next_job.run, files, limits, broken)] = next_job
                graded.update(results)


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
          limits: sandbox.Limits | None = None, unsandboxed: bool = False, private: tuple[Path, ...] = (),
          time_limit: float | None = None, import_limit: float | None = None) -> dict:
    """Grade and write `out` (Gradescope format): the parts course.toml assigns (or `parts`), each worth
    its points there. Never raises for anything the submission does; if the grader itself fails, the
    results still hold every part graded before. No child runs past `time_limit` seconds from the start
    (course.toml's `time_limit` by default): the parts not graded by then fail, and the results are written.
    Each child's imports may take `import_limit` seconds (course.toml's `import_limit`, unless `limits` or this
    says otherwise).
    Refuses (`sandbox.refusal`) where the sandbox cannot keep the grader's files, `out`'s folder and `private`
    from the children. The grader's own torch work (the reference's answers, the measurements) runs on one
    thread, as its children do: `jobs` of them already share the cores."""
    with torch_threads(1):
        return _grade(submission, out, jobs, parts, limits, unsandboxed, private, time_limit, import_limit)


def _grade(submission: Path, out: Path | None, workers: int, parts: list[str] | None,
           limits: sandbox.Limits | None, unsandboxed: bool, private: tuple[Path, ...],
           time_limit: float | None, import_limit: float | None) -> dict:
    start = time.monotonic()
    reason = _sandbox_refusal(out, private, unsandboxed)
    if reason:
        print(f"refused: {reason}", file=sys.stderr)
        return _finish(refused(reason), start, out)
    try:
        course = course_config.load()
    except course_config.CourseError as err:  # the instructor's file, so its message is trusted text
        print(f"course configuration: {err}", file=sys.stderr)
        return _finish({"score": 0, "tests": [], "output": "The autograder's course configuration is invalid; "
                        "please tell the course staff."}, start, out)
    time_limit = time_limit or course.time_limit
    limits = limits or sandbox.Limits(import_seconds=course.import_limit)
    limits = replace(limits, deadline=start + time_limit, import_seconds=import_limit or limits.import_seconds)
    graded: dict[str, PartResult] = {}
    notice = ""
    try:
        files = read_submission(submission)
        if not files:
            notice = "No student files found: submit filtered_bc.py, awr.py and iql.py at the top level. "
        broken = syntax_errors(files)
        jobs = _with_shared_child(_prepared(_planned(parts, course), graded))
        _run_jobs(jobs, files, limits, broken, workers, graded)
    except SubmissionError as err:
        return _finish({"score": 0, "tests": [], "output": f"The submission could not be read: {err}"}, start, out)
    except Exception:  # noqa: BLE001 - the grader's own failure still writes what was graded
        print(traceback.format_exc(), file=sys.stderr)
        notice = "The autograder failed before every part was graded; please tell the course staff. " + notice
    if any(test.output == sandbox.DEADLINE_PASSED for part in graded.values() for test in part.tests):
        notice += (f"The grading's time limit of {time_limit:.0f} s ran out: the parts not graded by then score 0. ")
    results = _results(graded, notice, course.name)
    results["extra_data"].update(time_limit_seconds=time_limit, import_limit_seconds=limits.import_seconds)
    return _finish(results, start, out)


def _sandbox_refusal(out: Path | None, private: tuple[Path, ...], unsandboxed: bool) -> str | None:
    """Why the grader will not grade here (`sandbox.refusal`), after making the results' folder; None when it will."""
    try:
        if out is not None and not Path(out).parent.exists():
            Path(out).parent.mkdir(parents=True, mode=0o700)  # the results' folder: the grader's alone
        return sandbox.refusal(protected_folders(out, private), unsandboxed)
    except Exception:  # noqa: BLE001 - a proof that cannot be made is a refusal
        print(traceback.format_exc(), file=sys.stderr)
        return "the grader could not check its sandbox"


def _results(graded: dict[str, PartResult], notice: str, course_name: str) -> dict:
    """The results (Gradescope format) of the parts graded, in the order of their ids."""
    tests = [test for part_id in sorted(graded) for test in graded[part_id].tests]
    seconds = {part_id: round(graded[part_id].seconds, 2) for part_id in sorted(graded)}
    try:
        level = sandbox.sandbox_level()
    except Exception:  # noqa: BLE001 - the results are written all the same
        level = "unknown"
    return {"score": round(sum(test.score for test in tests), 4), "tests": [test.to_json() for test in tests],
            "output": notice + f"Sandbox: {level}.", "visibility": "visible", "stdout_visibility": "hidden",
            "extra_data": {"part_seconds": seconds, "sandbox": level, "course": course_name,
                           "max_score": round(sum(test.max_score for test in tests), 4)}}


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
    for test in results.get("tests", []):
        mark = "ok " if test["score"] == test["max_score"] else "-- "
        lines.write(f"{mark}{test['score']:>5.1f} / {test['max_score']:<4} {test['name']}\n")
        if test["score"] < test["max_score"]:
            lines.write(f"{'':>16}{test['output']}\n")
    total = sum(test["max_score"] for test in results.get("tests", []))
    lines.write(f"total: {results['score']:.1f} / {total}\n{results.get('output', '')}\n")
    return lines.getvalue()


def part_scores(results: dict) -> dict[str, float]:
    """Points per part ("1" ... "10") from the tests' ids ("3f" and "10b" are parts 3 and 10)."""
    scores: dict[str, float] = {}
    for test in results.get("tests", []):
        part = course_config.part_of(test["number"])
        scores[part] = scores.get(part, 0.0) + test["score"]
    return scores

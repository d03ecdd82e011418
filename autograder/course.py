"""The course configuration (`course.toml` at the kit's top): which parts a course assigns and their points.

The grader's maximum scores and the handout's points tables are read from here, so an instructor changes
a part's points once. A part's points are split over its checks by the checks' weights
(`autograder/checks.py`, `autograder/learning.py`, `autograder/notebooks.py`); the notebooks' written
answers are graded by hand in nbgrader, with the points of their cells.
"""

from __future__ import annotations

import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
COURSE_FILE = ROOT / "course.toml"
NOTEBOOKS = ROOT / "notebooks" / "source"
GRADINGS = ("automatic", "by hand", "notebooks")
GRADED = ("automatic", "notebooks")  # the gradings whose entries the autograder grades
# What the code needs, whatever the course: IQL's update calls the student's own awr_weights and
# weighted_bc_loss, the learning checks train the student's three files, and fine-tuning (11e) the student's IQL.
REQUIRES = {"3": ("2",), "4": ("1", "2", "3"), "7": ("2",), "9": ("2",), "11": ("2", "3")}
# The optional parts (the lecture's other methods) and their student files: the student zip holds a file and
# its public tests only when the course assigns its part.
OPTIONAL_PARTS = {"7": "awac.py", "8": "cql.py", "9": "rcbc.py", "10": "fqe.py", "11": "finetune.py", "12": "bcq.py",
                  "13": "mopo.py"}


DEFAULT_TIME_LIMIT = 480.0  # under Gradescope's default of 10 minutes for a whole run, with its setup
DEFAULT_IMPORT_LIMIT = 45.0  # seconds a child may take to import the kit and the student's files


class CourseError(ValueError):
    """course.toml is missing or wrong; the message names the file and the entry."""


@dataclass(frozen=True)
class CoursePart:
    id: str
    file: str
    what: str
    grading: str
    points: dict[str, float] = field(default_factory=dict)  # graded entry ("3f") -> points

    @property
    def total(self) -> float:
        return sum(self.points.values())


@dataclass(frozen=True)
class Course:
    name: str
    parts: tuple[CoursePart, ...]  # the assigned ones, in the file's order
    time_limit: float = DEFAULT_TIME_LIMIT  # seconds one grading may take in all (`time_limit` in course.toml)
    import_limit: float = DEFAULT_IMPORT_LIMIT  # seconds each child's imports may take (`import_limit`)
    extra_datasets: tuple[str, ...] = ()  # the optional datasets the student zip carries (`extra_datasets`)

    def points(self, entry: str) -> float:
        """The points of one automatically graded entry ("1a", "4c")."""
        for part in self.parts:
            if entry in part.points:
                return part.points[entry]
        raise KeyError(entry)

    @property
    def graded(self) -> list[str]:
        """Every automatically graded entry the course assigns, in order."""
        return [entry for part in self.parts if part.grading in GRADED for entry in part.points]

    @property
    def optional_files(self) -> list[str]:
        """The student files of the optional parts the course assigns."""
        return optional_files(part.id for part in self.parts)

    @property
    def automatic_total(self) -> float:
        return sum(part.total for part in self.parts if part.grading in GRADED)


def part_of(entry: str) -> str:
    """The part a graded entry belongs to: "3f" -> "3", "10b" -> "10"."""
    return entry.rstrip("abcdefghijklmnopqrstuvwxyz")


def optional_files(part_ids) -> list[str]:
    """The student files of the optional parts among `part_ids`, in the parts' order."""
    assigned = set(part_ids)
    return [name for part, name in OPTIONAL_PARTS.items() if part in assigned]


def written_answer_points(folder: Path | None = None) -> float:
    """The nbgrader points of the notebooks' cells, all of them written answers graded by hand (no cell is
    autograded by nbgrader: the autograder grades the exercises, `autograder/notebooks.py`)."""
    total = 0.0
    for path in sorted(Path(folder or NOTEBOOKS).rglob("*.ipynb")):
        if ".ipynb_checkpoints" in path.parts:
            continue
        for cell in json.loads(path.read_text())["cells"]:
            meta = cell.get("metadata", {}).get("nbgrader", {})
            if meta.get("grade") and meta.get("points"):
                total += float(meta["points"])
    return total


def load(path: Path | None = None, known: list[str] | None = None) -> Course:
    """Read and check course.toml (COURSE_FILE by default). `known`: the entries the grader can grade."""
    path = Path(path or COURSE_FILE)
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise CourseError(f"{path} is missing: the course configuration (parts, points)") from None
    except tomllib.TOMLDecodeError as err:
        raise CourseError(f"{path} is not valid TOML: {err}") from None
    if known is None:
        known = graded_entries()
    parts: list[CoursePart] = []
    for index, entry in enumerate(raw.get("parts", [])):
        parts.append(_course_part(entry, f"{path}: parts[{index}]", known, {part.id for part in parts}))
    assigned = [str(part_id) for part_id in raw.get("assign", [part.id for part in parts])]
    _check_assignment(path, parts, assigned)
    time_limit = _seconds(raw, "time_limit", DEFAULT_TIME_LIMIT, 60, 86400, path)
    import_limit = _seconds(raw, "import_limit", DEFAULT_IMPORT_LIMIT, 5, min(600.0, time_limit), path)
    return Course(str(raw.get("name", "")), tuple(part for part in parts if part.id in assigned), time_limit,
                  import_limit, _extra_datasets(raw, path))


def _extra_datasets(raw: dict, path: Path) -> tuple[str, ...]:
    """course.toml's `extra_datasets`: ids among the kit's optional datasets (offrl.data.OPTIONAL_DATASETS)."""
    from offrl.data import OPTIONAL_DATASETS

    chosen = raw.get("extra_datasets", [])
    if not isinstance(chosen, list) or not all(name in OPTIONAL_DATASETS for name in chosen):
        raise CourseError(f"{path}: extra_datasets must list some of {', '.join(OPTIONAL_DATASETS)}, not {chosen!r}")
    return tuple(chosen)


def _seconds(raw: dict, key: str, default: float, low: float, high: float, path: Path) -> float:
    """A number of seconds from course.toml, within [low, high]."""
    value = raw.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int | float) or not low <= value <= high:
        raise CourseError(f"{path}: {key} must be a number of seconds from {low:g} to {high:g}, not {value!r}")
    return float(value)


def _course_part(entry: dict, where: str, known: list[str], defined: set[str]) -> CoursePart:
    """One [[parts]] entry of course.toml, checked (`defined`: the ids of the entries before it); `where` names
    it in the errors."""
    missing = [key for key in ("id", "file", "what", "grading") if key not in entry]
    if missing:
        raise CourseError(f"{where} lacks {', '.join(missing)}")
    part_id, grading = str(entry["id"]), entry["grading"]
    if grading not in GRADINGS:
        raise CourseError(f"{where}: grading must be one of {', '.join(GRADINGS)}, not {grading!r}")
    if part_id in defined:
        raise CourseError(f"{where}: part {part_id} appears twice")
    points = entry.get("points", {})
    if grading in GRADED:
        _check_points(points, where, part_id, known)
    elif points:
        raise CourseError(f"{where}: only the parts the autograder grades list points here "
                          f"(grading = {grading!r})")
    return CoursePart(part_id, entry["file"], entry["what"], grading,
                      {name: float(value) for name, value in points.items()})


def _check_points(points, where: str, part_id: str, known: list[str]) -> None:
    """The points table of a part the autograder grades: a number >= 0 for each entry the grader knows."""
    if not isinstance(points, dict) or not points:
        raise CourseError(f"{where}: a part the autograder grades gives points to each graded entry, "
                          f"e.g. points = {{ \"{part_id}a\" = 5 }}")
    for name, value in points.items():
        if name not in known:
            raise CourseError(f"{where}: the grader has no entry {name!r} (it grades {', '.join(known)})")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or value < 0:
            raise CourseError(f"{where}: points for {name} must be a number >= 0, not {value!r}")


def _check_assignment(path: Path, parts: list[CoursePart], assigned: list[str]) -> None:
    """The assigned parts: each defined, each with the parts its code uses, no entry given points twice."""
    unknown = sorted(set(assigned) - {part.id for part in parts})
    if unknown:
        raise CourseError(f"{path}: assign names part(s) {', '.join(unknown)} that no [[parts]] entry defines")
    for part_id in assigned:
        lacking = [need for need in REQUIRES.get(part_id, ()) if need not in assigned]
        if lacking:
            raise CourseError(f"{path}: part {part_id} needs part(s) {', '.join(lacking)} assigned too "
                              f"(its code uses theirs)")
    graded = [name for part in parts if part.id in assigned for name in part.points]
    if len(graded) != len(set(graded)):
        raise CourseError(f"{path}: an entry is given points in two parts")


def graded_entries() -> list[str]:
    """Every entry the grader can grade: the unit parts, the learning checks and the notebooks' exercises."""
    from autograder import learning, notebooks
    from autograder.checks import unit_parts

    return [p.id for p in unit_parts()] + list(learning.CHECKS) + [e.id for e in notebooks.EXERCISES]

"""Grade one submission: run every part's probes in a sandboxed child, compare with the reference, and
write a Gradescope results.json. The trusted grader alone writes the results, whatever the child did.
"""

from __future__ import annotations

import atexit
import io
import json
import os
import shutil
import tempfile
import time
import traceback
import zipfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path

import numpy as np

from autograder import probes, sandbox
from autograder.checks import Part, spearman, unit_parts

STUDENT_FILES = ("filtered_bc.py", "awr.py", "iql.py")
MAX_FILE_BYTES = 512 * 1024
HERE = Path(__file__).resolve().parent
THRESHOLDS = HERE / "thresholds.json"
DATASET = "pointmaze-medium-stitch-v0"

# Part 4: short seeded training runs of the student's own algorithms on the embedded maze.
LEARNING = {
    "4a": dict(function="FilteredBC", file="filtered_bc", cls="FilteredBC", config_class="FilteredBCConfig",
               config={"hidden": 128, "top_percent": 10.0}, steps=1500, points=5,
               what="filtered BC fits the actions of the top 10% of episodes"),
    "4b": dict(function="AWR", file="awr", cls="AWR", config_class="AWRConfig",
               config={"hidden": 128, "temperature": 0.1}, steps=3000, points=5,
               what="AWR's value fits the Monte-Carlo returns"),
    "4c": dict(function="IQL", file="iql", cls="IQL", config_class="IQLConfig",
               config={"hidden": 128, "expectile": 0.9, "temperature": 0.1}, steps=2000, points=5,
               what="IQL's value ranks the maze's cells by their distance to the goal"),
}
LEARNING_SEED = 0
PART_SECONDS: dict[str, float] = {}  # wall seconds of each part's child in the last grading (for the instructor)


class SubmissionError(ValueError):
    pass


@dataclass
class TestResult:
    name: str
    score: float
    max_score: float
    output: str

    def to_json(self) -> dict:
        return {"name": self.name, "score": round(self.score, 4), "max_score": self.max_score,
                "output": self.output, "visibility": "visible"}


# ------------------------------------------------------------------------------------ submission
def read_submission(path: Path) -> dict[str, bytes]:
    """The student files from a folder or a zip: at its top level, or inside one top folder."""
    path = Path(path)
    found: dict[str, bytes] = {}
    if path.is_dir():
        candidates = {p.name: p for p in path.rglob("*") if p.is_file() and p.name in STUDENT_FILES
                      and len(p.relative_to(path).parts) <= 2 and "__MACOSX" not in p.parts}
        for name, p in candidates.items():
            if p.stat().st_size > MAX_FILE_BYTES:
                raise SubmissionError(f"{name} is larger than {MAX_FILE_BYTES // 1024} KiB")
            found[name] = p.read_bytes()
    elif path.is_file() and zipfile.is_zipfile(path):
        with zipfile.ZipFile(path) as z:
            for info in z.infolist():
                name = info.filename.rsplit("/", 1)[-1]
                if name in STUDENT_FILES and info.filename.count("/") <= 1 and "__MACOSX" not in info.filename:
                    if info.file_size > MAX_FILE_BYTES:
                        raise SubmissionError(f"{name} is larger than {MAX_FILE_BYTES // 1024} KiB")
                    found[name] = z.read(info)
    elif not path.exists():
        raise SubmissionError(f"no submission at {path}")
    else:
        raise SubmissionError(f"{path} is neither a folder nor a zip file")
    return found


# ------------------------------------------------------------------------------------ reference
@lru_cache(maxsize=1)
def reference():
    from offrl import impl
    from offrl.data import kit_root

    return impl.load(kit_root() / "solutions")


@lru_cache(maxsize=1)
def reference_answers() -> dict[str, list[dict]]:
    """The reference's answer to every case of every unit part (computed once per grader process)."""
    out = {}
    for part in unit_parts():
        cases = [case for check in part.checks for case in check.cases]
        out[part.id] = probes.run(reference(), part.probe, cases)
    return out


@lru_cache(maxsize=1)
def learning_inputs() -> tuple[Path, dict]:
    """The embedded dataset as a flat .npz for the children, and the probe states of part 4."""
    from offrl.data import Normalizer, load_transitions
    from offrl.maze import PointMazeTask, bfs_distances

    data = load_transitions(DATASET)
    folder = Path(tempfile.mkdtemp(prefix="offrl-grader-data-"))
    atexit.register(shutil.rmtree, folder, True)
    os.chmod(folder, 0o755)
    data_file = folder / "transitions.npz"
    np.savez(data_file, **{k: getattr(data, k) for k in ("observations", "actions", "rewards", "next_observations",
                                                          "terminals", "timeouts")})
    os.chmod(data_file, 0o644)
    norm = Normalizer.fit(data.observations)
    ref = reference()
    rng = np.random.default_rng(1234)
    top = ref.filtered_bc.filter_top_trajectories(data, 10.0)
    pick = rng.choice(len(top), 512, replace=False)
    returns = ref.awr.discounted_returns_to_go(data.rewards, data.episode_ends, 0.99)
    pick_all = rng.choice(len(data), 512, replace=False)
    env = PointMazeTask()
    dist = bfs_distances(env.maze_map, env.task.goal_cell)
    cells = sorted(dist)
    common = {"data_file": str(data_file), "mean": norm.mean.tolist(), "std": norm.std.tolist(), "seed": LEARNING_SEED}
    inputs = {
        "4a": {**common, "probe_states": top.observations[pick].tolist(), "targets": top.actions[pick].tolist()},
        "4b": {**common, "probe_states": data.observations[pick_all].tolist(), "targets": returns[pick_all].tolist()},
        "4c": {**common, "probe_states": [[*env.cell_center(c), 0.0, 0.0] for c in cells],
               "targets": [-float(dist[c]) for c in cells]},
    }
    return folder, inputs


def learning_metric(part_id: str, result: dict, targets: list) -> float:
    """Part 4's measurement from the child's plain answer: lower is better for 4a/4b, higher for 4c."""
    if part_id == "4a":
        actions = probes_values(result.get("actions"), (len(targets), 2))
        return float(np.mean((actions - np.asarray(targets)) ** 2))
    values = probes_values(result.get("values"), (len(targets),))
    if part_id == "4b":
        return float(np.mean((values - np.asarray(targets)) ** 2))
    return spearman(values, targets)


def probes_values(desc, shape) -> np.ndarray:
    if not isinstance(desc, dict) or list(desc.get("shape", [])) != list(shape):
        raise ValueError("the answer has the wrong shape")
    out = np.asarray(desc["values"], dtype=np.float64).reshape(shape)
    if not np.all(np.isfinite(out)):
        raise ValueError("the answer holds NaN or infinite values")
    return out


def learning_case(part_id: str, steps: int | None = None, seed: int | None = None) -> dict:
    spec = LEARNING[part_id]
    _, inputs = learning_inputs()
    case = {k: v for k, v in inputs[part_id].items() if k != "targets"}
    case.update(file=spec["file"], **{"class": spec["cls"]}, config_class=spec["config_class"], config=spec["config"],
                steps=steps or spec["steps"])
    if seed is not None:
        case["seed"] = seed
    return case


def thresholds() -> dict:
    return json.loads(THRESHOLDS.read_text())


# ----------------------------------------------------------------------------------------- grading
def _child_failure(payload: dict | None, error: str | None) -> str | None:
    if error:
        return error
    status = payload.get("status")
    if status == "import_error":
        return f"the submission does not import: {str(payload.get('message'))[:400]}"
    if status != "ok" or not isinstance(payload.get("results"), list):
        return "the answer had an unexpected form"
    return None


def _case_failure(result, reference_result, compare) -> str | None:
    if not isinstance(result, dict):
        return "an unexpected answer"
    if not result.get("ok"):
        if result.get("not_implemented"):
            return "raises NotImplementedError: not implemented yet"
        return f"raised {str(result.get('error'))[:200]}"
    try:
        return compare(result, reference_result)
    except Exception:  # noqa: BLE001 - a malformed answer is a wrong answer
        return "the answer could not be read"


def grade_unit_part(part: Part, files: dict[str, bytes], limits: sandbox.Limits, slot: int) -> list[TestResult]:
    cases = [case for check in part.checks for case in check.cases]
    missing = [f"{f}.py" for f in part.files if f"{f}.py" not in files]
    label = f"Part {part.id} ({part.function})"
    if missing:
        return [TestResult(f"{label}: {c.name}", 0, c.points, f"{', '.join(missing)} is missing from the submission")
                for c in part.checks]
    request = {"probe": part.probe, "files": part.files, "cases": cases}
    child = sandbox.run_child(request, files, [], replace(limits, wall_seconds=min(limits.wall_seconds,
                                                                                   part.wall_seconds)), slot)
    PART_SECONDS[part.id] = round(child.wall_seconds, 2)
    failure = _child_failure(child.payload, child.error)
    results = []
    answers = child.payload.get("results", []) if failure is None else []
    expected = reference_answers()[part.id]
    offset = 0
    for check in part.checks:
        n = len(check.cases)
        if failure:
            results.append(TestResult(f"{label}: {check.name}", 0, check.points, failure))
            offset += n
            continue
        reasons = []
        for i in range(offset, offset + n):
            student = answers[i] if i < len(answers) else None
            reasons.append(_case_failure(student, expected[i], check.compare))
        offset += n
        bad = [r for r in reasons if r]
        if not bad:
            results.append(TestResult(f"{label}: {check.name}", check.points, check.points,
                                      f"passed ({n} case{'s' if n > 1 else ''})"))
        else:
            results.append(TestResult(f"{label}: {check.name}", 0, check.points,
                                      f"failed on {len(bad)} of {n} case{'s' if n > 1 else ''}: {bad[0]}"))
    return results


def learning_files(part_id: str) -> list[str]:
    """The student files a learning check imports (iql.py imports awr.py)."""
    file = LEARNING[part_id]["file"]
    return [file] + (["awr"] if file == "iql" else [])


def run_learning(part_id: str, files: dict[str, bytes], limits: sandbox.Limits, slot: int = 0,
                 seed: int | None = None) -> tuple[dict | None, str | None, sandbox.ChildResult]:
    """Train the part's algorithm in a sandboxed child: (its answer, why there is none, the child)."""
    folder, _ = learning_inputs()
    request = {"probe": "learn", "files": learning_files(part_id), "cases": [learning_case(part_id, seed=seed)]}
    child = sandbox.run_child(request, files, [folder], limits, slot)
    failure = _child_failure(child.payload, child.error)
    result = None
    if failure is None:
        result = child.payload["results"][0] if child.payload["results"] else None
        failure = _case_failure(result, {}, lambda s, r: None)
    return result, failure, child


def grade_learning_part(part_id: str, files: dict[str, bytes], limits: sandbox.Limits, slot: int) -> TestResult:
    spec = LEARNING[part_id]
    name = f"Part {part_id} (learning check): {spec['what']}"
    missing = [f"{f}.py" for f in learning_files(part_id) if f"{f}.py" not in files]
    if missing:
        return TestResult(name, 0, spec["points"], f"{', '.join(missing)} is missing from the submission")
    longer = replace(limits, wall_seconds=max(limits.wall_seconds, 120), cpu_seconds=max(limits.cpu_seconds, 120))
    result, failure, child = run_learning(part_id, files, longer, slot)
    PART_SECONDS[part_id] = round(child.wall_seconds, 2)
    if failure:
        return TestResult(name, 0, spec["points"], failure)
    limit = thresholds()[part_id]
    try:
        value = learning_metric(part_id, result, learning_inputs()[1][part_id]["targets"])
    except (ValueError, TypeError, KeyError):
        return TestResult(name, 0, spec["points"], "the trained networks' outputs could not be read")
    ok = value <= limit["threshold"] if limit["direction"] == "max" else value >= limit["threshold"]
    bound = "at most" if limit["direction"] == "max" else "at least"
    verdict = "passed" if ok else "failed"
    return TestResult(name, spec["points"] if ok else 0, spec["points"],
                      f"{verdict}: {limit['metric']} after {spec['steps']} steps is {value:.3g}, needs {bound} "
                      f"{limit['threshold']:.3g} (the reference: {min(limit['reference']):.3g} to "
                      f"{max(limit['reference']):.3g} over seeds 0-2)")


def grade(submission: Path, out: Path | None = None, jobs: int = 2, parts: list[str] | None = None,
          limits: sandbox.Limits | None = None) -> dict:
    """Grade and write `out` (Gradescope format). Never raises for anything the submission does."""
    start = time.monotonic()
    limits = limits or sandbox.Limits()
    PART_SECONDS.clear()
    try:
        files = read_submission(submission)
        unit = [p for p in unit_parts() if parts is None or p.id in parts]
        learning = [p for p in LEARNING if parts is None or p in parts]
        reference_answers()
        if learning:
            learning_inputs()
        jobs_list = [("learning", p) for p in learning] + [("unit", p) for p in unit]  # the long ones first
        with ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
            futures = {(kind, getattr(p, "id", p)): pool.submit(_run_job, kind, p, files, limits, slot)
                       for slot, (kind, p) in enumerate(jobs_list)}
            tests = [t for key in sorted(futures, key=lambda k: k[1]) for t in futures[key].result()]
        notice = "" if files else "No student files found: submit filtered_bc.py, awr.py and iql.py at the top level. "
        results = {"score": round(sum(t.score for t in tests), 4), "tests": [t.to_json() for t in tests],
                   "output": notice + f"Graded in {time.monotonic() - start:.0f} s; sandbox: {sandbox.sandbox_level()}.",
                   "execution_time": round(time.monotonic() - start, 1), "visibility": "visible",
                   "stdout_visibility": "hidden", "extra_data": {"part_seconds": dict(sorted(PART_SECONDS.items())),
                                                                 "sandbox": sandbox.sandbox_level()}}
    except SubmissionError as err:
        results = {"score": 0, "tests": [], "output": f"The submission could not be read: {err}",
                   "execution_time": round(time.monotonic() - start, 1)}
    except Exception:  # noqa: BLE001 - the grader's own failure still yields a results file
        results = {"score": 0, "tests": [], "output": "The autograder failed; please tell the course staff.",
                   "execution_time": round(time.monotonic() - start, 1)}
        print(traceback.format_exc())
    if out is not None:
        write_results(results, Path(out))
    return results


def _run_job(kind, part, files, limits, slot):
    if kind == "unit":
        return grade_unit_part(part, files, limits, slot)
    return [grade_learning_part(part, files, limits, slot)]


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
    """Points per part (1, 2, 3, 4) from the test names."""
    scores: dict[str, float] = {}
    for t in results.get("tests", []):
        part = t["name"].split()[1][0]
        scores[part] = scores.get(part, 0.0) + t["score"]
    return scores

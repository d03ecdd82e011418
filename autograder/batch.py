"""Grade a whole class: one folder or zip per student in FOLDER, N submissions at a time.

Each submission is graded in its own process, so one that breaks the grader's process (or takes all of
its time) costs only its own row. The gradebook gets one row per student, with the part scores.
"""

from __future__ import annotations

import csv
import json
import multiprocessing as mp
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

from tqdm import tqdm


def graded_parts() -> list[str]:
    """The gradebook's part columns: every part the course grades automatically, in order."""
    from autograder import course

    return list(dict.fromkeys(course.part_of(entry) for entry in course.load().graded))


def submissions(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_dir() or p.suffix == ".zip")


def _grade_one(path: str, results_dir: str | None, parts: list[str] | None, columns: list[str],
               unsandboxed: bool, private: tuple[Path, ...]) -> dict:
    from autograder.grade import grade, part_scores

    out = Path(results_dir) / f"{Path(path).stem}.json" if results_dir else None
    results = grade(Path(path), out, jobs=1, parts=parts, unsandboxed=unsandboxed, private=private)
    return {"student": Path(path).stem, **{f"part{p}": part_scores(results).get(p, 0.0) for p in columns},
            "total": results["score"], "note": results.get("output", "")[:200]}


def batch(folder: Path, out: Path, jobs: int, results_dir: Path | None = None, parts: list[str] | None = None,
          unsandboxed: bool = False) -> int:
    """Every submission of `folder` into the gradebook `out`; the class's folder, the gradebook's and the
    results' are kept from every child as the grader's own files are (refused, exit 2, where they cannot be)."""
    from autograder.grade import protected_folders
    from autograder.sandbox import refusal

    if not folder.is_dir():
        print(f"error: {folder} is not a folder of submissions")
        return 2
    paths = submissions(folder)
    for made in (out.parent, results_dir):  # new folders are the grader's alone
        if made is not None and not made.exists():
            made.mkdir(parents=True, mode=0o700)
    private = tuple(p for p in (folder, out.resolve().parent, results_dir) if p is not None)
    reason = refusal(protected_folders(None, private), unsandboxed)
    if reason:
        print(f"error: the autograder refused to grade: {reason}")
        return 2
    columns = graded_parts()
    rows = []
    with ProcessPoolExecutor(max_workers=max(1, jobs), mp_context=mp.get_context("spawn")) as pool:
        results = str(results_dir) if results_dir else None
        futures = {pool.submit(_grade_one, str(p), results, parts, columns, unsandboxed, private): p for p in paths}
        for future in tqdm(as_completed(futures), total=len(futures), desc="grading", unit="submission"):
            path = futures[future]
            try:
                rows.append(future.result())
            except Exception as err:  # noqa: BLE001 - the grader process itself died: the row says so
                rows.append({"student": path.stem, **{f"part{p}": 0.0 for p in columns}, "total": 0.0,
                             "note": f"grading failed: {type(err).__name__}"})
    rows.sort(key=lambda r: r["student"])
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["student", *[f"part{p}" for p in columns], "total", "note"])
        writer.writeheader()
        writer.writerows(rows)
    print(json.dumps({"graded": len(rows), "gradebook": str(out)}))
    return 0

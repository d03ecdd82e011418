"""Grading benchmark: wall time of full gradings of the reference (its files and the source notebooks) and of
the stubs (the files alone), how each splits between the parts' sandboxed children, and a class of
`--batch N` submissions (reference and stubs, alternating) graded with `--jobs 2`. Where the zygote serves
(root, bubblewrap), each grading is timed with it and with every child starting its own Python
(OFFRL_NO_ZYGOTE=1). `make bench`; writes results/grading_bench.json."""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

from autograder import sandbox
from autograder.batch import batch
from autograder.grade import grade
from autograder.notebooks import NOTEBOOK_FILES, SOURCE
from offrl.data import kit_root
from offrl.impl import STUDENT_FILES


def submission(folder: Path, name: str) -> Path:
    """A submission in `folder`: the files of `name` ("solutions" with the source notebooks, or "assignment")."""
    folder.mkdir()
    for file in STUDENT_FILES:
        shutil.copy(kit_root() / name / file, folder / file)
    for notebook in NOTEBOOK_FILES if name == "solutions" else ():
        shutil.copy(SOURCE / notebook, folder / notebook)
    return folder


def time_batch(n: int, jobs: int) -> dict:
    with tempfile.TemporaryDirectory() as folder:
        for i in range(n):
            submission(Path(folder) / f"student{i:02d}", "solutions" if i % 2 == 0 else "assignment")
        gradebook = Path(folder) / "gradebook.csv"
        start = time.monotonic()
        batch(Path(folder), gradebook, jobs)
        wall = time.monotonic() - start
        totals = sorted({float(row["total"]) for row in csv.DictReader(gradebook.open())})
    return {"submissions": n, "jobs": jobs, "wall_seconds": round(wall, 1), "seconds_per_submission":
            round(wall / n, 1), "distinct_totals": totals}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--batch", type=int, default=0, help="also grade a class of this many submissions")
    parser.add_argument("--jobs", type=int, default=2)
    args = parser.parse_args(argv)
    out = {}
    grade(kit_root() / "solutions", None, parts=["1a"])  # warm-up: reference answers, dataset cache, zygote
    modes = ["zygote", "own Python"] if sandbox.zygote_usable() else ["own Python"]
    asked = os.environ.get("OFFRL_NO_ZYGOTE")
    scratch = Path(tempfile.mkdtemp(prefix="offrl-bench-"))
    for name in ("solutions", "assignment"):
        folder = submission(scratch / name, name)
        for mode in modes:
            os.environ["OFFRL_NO_ZYGOTE"] = "1" if mode == "own Python" else asked or "0"
            start = time.monotonic()
            results = grade(folder, None)
            wall = time.monotonic() - start
            key = name if mode == modes[0] else f"{name} ({mode})"
            out[key] = {"score": results["score"], "wall_seconds": round(wall, 1), "children": mode,
                        "part_seconds": results["extra_data"]["part_seconds"]}
            print(f"{name:<11} {mode:<10} score {results['score']:>5.1f}  {wall:5.1f} s wall  "
                  + " ".join(f"{k}:{v:.1f}" for k, v in results["extra_data"]["part_seconds"].items()))
    shutil.rmtree(scratch, ignore_errors=True)
    os.environ.pop("OFFRL_NO_ZYGOTE")
    if asked is not None:  # the batch as asked
        os.environ["OFFRL_NO_ZYGOTE"] = asked
    if args.batch:
        out["batch"] = time_batch(args.batch, args.jobs)
        print(f"batch of {args.batch} with --jobs {args.jobs}: {out['batch']['wall_seconds']} s "
              f"({out['batch']['seconds_per_submission']} s per submission), totals {out['batch']['distinct_totals']}")
    path = Path("results/grading_bench.json")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

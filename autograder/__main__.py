"""The autograder's command line.

    python -m autograder grade SUBMISSION --out results.json     one submission (folder or zip)
    python -m autograder batch FOLDER --jobs 2 --out gradebook.csv   a class: one folder or zip per student
    python -m autograder calibrate [--parts 10d]                 learning checks' thresholds from the reference
    python -m autograder gradescope --out dist/gradescope-autograder.zip
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m autograder", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    g = sub.add_parser("grade", help="grade one submission")
    g.add_argument("submission", type=Path)
    g.add_argument("--out", type=Path, default=Path("results.json"))
    g.add_argument("--jobs", type=int, default=2, help="children run in parallel")
    g.add_argument("--parts", nargs="+", default=None, help="only these parts, e.g. 1a 3f 4c")
    b = sub.add_parser("batch", help="grade every submission in a folder")
    b.add_argument("folder", type=Path)
    b.add_argument("--jobs", type=int, default=2, help="submissions graded in parallel")
    b.add_argument("--out", type=Path, default=Path("gradebook.csv"))
    b.add_argument("--results-dir", type=Path, default=None, help="also keep each student's results.json here")
    b.add_argument("--parts", nargs="+", default=None, help="only these parts")
    c = sub.add_parser("calibrate", help="measure the learning checks (4a-4c, 10d) with the reference over seeds "
                       "and write thresholds.json")
    c.add_argument("--seeds", nargs="+", type=int, default=list(range(10)), help="seeds the thresholds come from")
    c.add_argument("--check-seeds", nargs="+", type=int, default=list(range(10, 20)),
                   help="other seeds on which the reference's pass rate is measured")
    c.add_argument("--jobs", type=int, default=2, help="reference runs in parallel (sandboxed children)")
    c.add_argument("--parts", nargs="+", default=None, help="only these checks (the others keep their thresholds)")
    z = sub.add_parser("gradescope", help="build the Gradescope autograder zip")
    z.add_argument("--out", type=Path, default=Path("dist/gradescope-autograder.zip"))
    args = parser.parse_args(argv)

    if args.command == "grade":
        from autograder.grade import grade, summary_table

        results = grade(args.submission, args.out, jobs=args.jobs, parts=args.parts)
        print(summary_table(results), end="")
        print(f"wrote {args.out}")
        return 0
    if args.command == "batch":
        from autograder.batch import batch

        return batch(args.folder, args.out, args.jobs, args.results_dir, args.parts)
    if args.command == "calibrate":
        from autograder.calibrate import calibrate

        return calibrate(args.seeds, args.check_seeds, args.jobs, args.parts)
    from autograder.gradescope import build

    print(f"wrote {build(args.out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The autograder's command line.

    python -m autograder grade SUBMISSION --out results/results.json   one submission (folder or zip)
    python -m autograder batch FOLDER --jobs 2 --out results/gradebook.csv   a class: a folder or zip each
    python -m autograder calibrate [--parts 10d]                 learning checks' thresholds from the reference
    python -m autograder gradescope --out dist/gradescope-autograder.zip
    python -m autograder protect                                 as root: the kit's files closed to the children

Without bubblewrap the grader refuses to grade as a user other than root, unless given --unsandboxed, and as
root until `protect` (or the equivalent permissions) keeps its files from the children's uids.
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
    g.add_argument("--out", type=Path, default=Path("results/results.json"))
    g.add_argument("--jobs", type=int, default=2, help="children run in parallel")
    g.add_argument("--parts", nargs="+", default=None, help="only these parts, e.g. 1a 3f 4c")
    unsandboxed = "grade even where no sandbox can keep the grader's files from the submission (not root, no " \
        "bubblewrap): the results say so"
    g.add_argument("--unsandboxed", action="store_true", help=unsandboxed)
    time_limit = "seconds one grading may take in all (default: course.toml's time_limit)"
    g.add_argument("--time-limit", type=float, default=None, help=time_limit)
    import_limit = "seconds each child may take to import the student's files (default: course.toml's import_limit)"
    g.add_argument("--import-limit", type=float, default=None, help=import_limit)
    b = sub.add_parser("batch", help="grade every submission in a folder")
    b.add_argument("folder", type=Path)
    b.add_argument("--jobs", type=int, default=2, help="submissions graded in parallel")
    b.add_argument("--out", type=Path, default=Path("results/gradebook.csv"))
    b.add_argument("--results-dir", type=Path, default=None, help="also keep each student's results.json here")
    b.add_argument("--parts", nargs="+", default=None, help="only these parts")
    b.add_argument("--unsandboxed", action="store_true", help=unsandboxed)
    c = sub.add_parser("calibrate", help="measure the learning checks (4a-4c, 10d, 11e) with the reference over seeds "
                       "and write thresholds.json")
    c.add_argument("--seeds", nargs="+", type=int, default=list(range(10)), help="seeds the thresholds come from")
    c.add_argument("--check-seeds", nargs="+", type=int, default=list(range(10, 20)),
                   help="other seeds on which the reference's pass rate is measured")
    c.add_argument("--jobs", type=int, default=2, help="reference runs in parallel (sandboxed children)")
    c.add_argument("--parts", nargs="+", default=None, help="only these checks (the others keep their thresholds)")
    p = sub.add_parser("protect", help="as root: close the kit's files to others, so that a grader without "
                       "bubblewrap can prove its children cannot read them")
    p.add_argument("--kit", type=Path, default=None, help="the kit's folder (default: this one)")
    z = sub.add_parser("gradescope", help="build the Gradescope autograder zip")
    z.add_argument("--out", type=Path, default=Path("dist/gradescope-autograder.zip"))
    args = parser.parse_args(argv)

    if args.command == "grade":
        from autograder.grade import grade, summary_table

        results = grade(args.submission, args.out, jobs=args.jobs, parts=args.parts, unsandboxed=args.unsandboxed,
                        time_limit=args.time_limit, import_limit=args.import_limit)
        print(summary_table(results), end="")
        print(f"wrote {args.out}")
        return 2 if "refused" in results.get("extra_data", {}) else 0
    if args.command == "batch":
        from autograder.batch import batch

        return batch(args.folder, args.out, args.jobs, args.results_dir, args.parts, args.unsandboxed)
    if args.command == "protect":
        from autograder.sandbox import protect_kit
        from offrl.data import kit_root

        try:
            changed = protect_kit((args.kit or kit_root()).resolve())
        except PermissionError as err:
            print(f"error: {err}")
            return 2
        print("\n".join(changed) if changed else "the kit was already protected")
        return 0
    if args.command == "calibrate":
        from autograder.calibrate import calibrate

        return calibrate(args.seeds, args.check_seeds, args.jobs, args.parts)
    from autograder.gradescope import build

    print(f"wrote {build(args.out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

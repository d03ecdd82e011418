"""Grading benchmark: wall time of full gradings of the reference and of the stubs, and how each splits
between the parts' sandboxed children. `make bench`; writes results/grading_bench.json."""

from __future__ import annotations

import json
import time
from pathlib import Path

from autograder.grade import grade
from offrl.data import kit_root


def main() -> int:
    out = {}
    grade(kit_root() / "solutions", None, parts=["1a"])  # warm-up: reference answers, dataset cache
    for name in ("solutions", "assignment"):
        start = time.monotonic()
        results = grade(kit_root() / name, None)
        wall = time.monotonic() - start
        out[name] = {"score": results["score"], "wall_seconds": round(wall, 1),
                     "part_seconds": results["extra_data"]["part_seconds"]}
        print(f"{name:<11} score {results['score']:>5.1f}  {wall:5.1f} s wall  "
              + " ".join(f"{k}:{v:.1f}" for k, v in results["extra_data"]["part_seconds"].items()))
    path = Path("results/grading_bench.json")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

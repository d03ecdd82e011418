"""Part 4's thresholds, measured: the reference's learning checks over several seeds, run in the same
sandbox as a student's, with a margin. Writes autograder/thresholds.json (committed; rerun after changing
a learning check)."""

from __future__ import annotations

import json

from autograder import sandbox
from autograder.grade import LEARNING, THRESHOLDS, learning_inputs, learning_metric, run_learning

MARGIN = {"4a": ("max", 1.5), "4b": ("max", 1.3), "4c": ("min", 0.25)}
METRIC = {"4a": "mean squared action error on top-10% states", "4b": "mean squared error of V to the returns",
          "4c": "rank correlation of V(cell) with minus the distance to the goal"}


def calibrate(seeds: list[int]) -> int:
    from offrl.data import kit_root

    files = {f"{n}.py": (kit_root() / "solutions" / f"{n}.py").read_bytes() for n in ("filtered_bc", "awr", "iql")}
    _, inputs = learning_inputs()
    out = {}
    for part_id, spec in LEARNING.items():
        measured = []
        for seed in seeds:
            result, failure, child = run_learning(part_id, files, sandbox.Limits(wall_seconds=300, cpu_seconds=300),
                                                  seed=seed)
            if failure:
                raise RuntimeError(f"the reference failed part {part_id}: {failure}\n{child.log_tail}")
            measured.append(learning_metric(part_id, result, inputs[part_id]["targets"]))
            print(f"{part_id} seed {seed}: {measured[-1]:.4f} ({child.wall_seconds:.1f} s)")
        direction, margin = MARGIN[part_id]
        threshold = max(measured) * margin if direction == "max" else min(measured) - margin
        out[part_id] = {"metric": METRIC[part_id], "direction": direction, "threshold": round(threshold, 4),
                        "reference": [round(m, 4) for m in measured], "seeds": seeds, "steps": spec["steps"],
                        "margin": f"x{margin}" if direction == "max" else f"-{margin}"}
    THRESHOLDS.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {THRESHOLDS}")
    return 0

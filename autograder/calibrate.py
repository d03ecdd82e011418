"""Part 4's thresholds, measured: the reference's learning checks over several seeds, run in the same
sandbox as a student's and measured by the same trusted code, with a margin. Then the reference is run
on other seeds against those thresholds: its pass rate there is the check's false-fail rate. Writes
autograder/thresholds.json (committed; rerun `make calibrate` after changing a learning check)."""

from __future__ import annotations

import json

from autograder import learning, sandbox
from autograder.grade import run_learning

MARGIN = {"4a": 1.5, "4b": 1.3, "4c": 0.25}  # x for "max" metrics, - for "min" metrics


def measure_reference(part_id: str, seeds: list[int]) -> list[float]:
    from offrl.data import kit_root

    files = {f"{n}.py": (kit_root() / "solutions" / f"{n}.py").read_bytes() for n in ("filtered_bc", "awr", "iql")}
    measured = []
    for seed in seeds:
        value, failure, child = run_learning(part_id, files, sandbox.Limits(wall_seconds=300, cpu_seconds=300), seed)
        if failure:
            raise RuntimeError(f"the reference failed part {part_id} on seed {seed}: {failure}\n{child.log_tail}")
        print(f"{part_id} seed {seed}: {value:.4f} ({child.wall_seconds:.1f} s)", flush=True)
        measured.append(value)
    return measured


def calibrate(seeds: list[int], check_seeds: list[int]) -> int:
    out = {}
    for part_id, check in learning.CHECKS.items():
        measured = measure_reference(part_id, seeds)
        margin = MARGIN[part_id]
        threshold = max(measured) * margin if check.direction == "max" else min(measured) - margin
        limit = {"metric": check.metric, "direction": check.direction, "threshold": round(threshold, 4),
                 "reference": [round(m, 4) for m in measured], "seeds": seeds, "steps": check.steps,
                 "margin": f"x{margin}" if check.direction == "max" else f"-{margin}"}
        held_out = measure_reference(part_id, check_seeds)
        passed = sum(learning.passes(part_id, v, limit) for v in held_out)
        limit.update(check_seeds=check_seeds, check_values=[round(v, 4) for v in held_out],
                     reference_pass_rate=round(passed / len(check_seeds), 3))
        print(f"{part_id}: threshold {limit['threshold']}, reference passes {passed} of {len(check_seeds)} "
              f"other seeds", flush=True)
        out[part_id] = limit
    learning.THRESHOLDS.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {learning.THRESHOLDS}")
    return 0

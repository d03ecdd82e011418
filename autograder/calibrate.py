"""Part 4's thresholds, measured: the reference's learning checks over several seeds, run in the same
sandbox as a student's and measured by the same trusted code, with a margin, and never more than halfway
from the reference to what a learner without the algorithm reaches (`learning.trivial_value`: a constant
action, a constant V, a V that ignores the wall). Then the reference is run
on other seeds against those thresholds: its pass rate there is the check's false-fail rate. Writes
autograder/thresholds.json (committed; rerun `make calibrate` after changing a learning check), with the CPU
that measured it: another CPU's float sums give other digits (within CPU_TOLERANCE, far inside the margins).
10d's two conditions (`learning.FQE_CONDITIONS`) get limits the same way, under "conditions"."""

from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor, as_completed

from tqdm import tqdm

from autograder import learning, sandbox
from autograder.grade import run_learning
from offrl.bench import cpu
from offrl.impl import ALL_FILES

MARGIN = {"4a": 1.5, "4b": 1.3, "4c": 0.25, "10d": 0.25, "11e": 0.5}  # x for "max" metrics, - for "min" metrics
CONDITION_MARGIN = {"error": 2.0, "agreement": 0.25}  # 10d's conditions, the same way
CPU_TOLERANCE = 0.01  # relative: how far a reference value may move on a CPU other than the calibration's


def measure_reference(runs: list[tuple[str, int]], jobs: int,
                      conditions: dict | None = None) -> dict[tuple[str, int], float]:
    """The reference's value on each (part, seed), `jobs` sandboxed children at a time (each one torch
    thread, the same value whichever runs beside it), under one progress bar; `conditions[part, seed]` gets
    10d's conditions' values."""
    from offrl.data import kit_root

    files = {name: (kit_root() / "solutions" / name).read_bytes() for name in ALL_FILES}  # fqe.py for 10d
    limits = sandbox.Limits(wall_seconds=300, cpu_seconds=300)
    learning.prepare({part_id for part_id, _ in runs})  # made once, before the threads

    def measure(run: tuple[str, int]) -> float:
        part_id, seed = run
        record = {} if conditions is None else conditions.setdefault(run, {})
        value, failure, child = run_learning(part_id, files, limits, seed, record)
        if failure:
            raise RuntimeError(f"the reference failed part {part_id} on seed {seed}: {failure}\n{child.log_tail}")
        return value

    with ThreadPoolExecutor(max_workers=max(1, jobs)) as pool, \
            tqdm(total=len(runs), desc=f"calibration: {len(runs)} runs on {jobs} workers", unit="run") as bar:
        futures = {pool.submit(measure, run): run for run in runs}
        for future in as_completed(futures):
            bar.update(1)
            bar.set_postfix_str(f"last: {futures[future][0]} seed {futures[future][1]}")
        return {run: future.result() for future, run in futures.items()}


def condition_limits(values: dict[int, dict], seeds: list[int], check_seeds: list[int]) -> dict:
    """10d's conditions' limits from the reference's values over `seeds`, as the thresholds are (with the
    margin CONDITION_MARGIN, at most halfway to the trivial learner), and which of `check_seeds` pass."""
    out = {}
    for name, (what, direction) in learning.FQE_CONDITIONS.items():
        measured = [values[seed][name] for seed in seeds]
        trivial = learning.trivial_conditions()[name]
        limit = bound_for(direction, measured, trivial, CONDITION_MARGIN[name])
        held_out = [values[seed][name] for seed in check_seeds]
        out[name] = {"what": what, "direction": direction, "limit": round(limit, 4),
                     "reference": [round(m, 4) for m in measured], "trivial": round(trivial, 4),
                     "check_values": [round(v, 4) for v in held_out],
                     "check_passes": [learning.within(v, limit, direction) for v in held_out]}
    return out


def bound_for(direction: str, measured: list[float], trivial: float, margin: float) -> float:
    """The reference's worst value with the margin (x for "max", - for "min"), but at most halfway to trivial."""
    if direction == "max":
        return min(max(measured) * margin, (max(measured) + trivial) / 2)
    return max(min(measured) - margin, (min(measured) + trivial) / 2)


def threshold_for(part_id: str, measured: list[float], trivial: float) -> dict:
    check, margin = learning.CHECKS[part_id], MARGIN[part_id]
    threshold = bound_for(check.direction, measured, trivial, margin)
    return {"metric": check.metric, "direction": check.direction, "threshold": round(threshold, 4),
            "reference": [round(m, 4) for m in measured], "trivial": round(trivial, 4),
            "margin": f"x{margin}" if check.direction == "max" else f"-{margin}", "or": "halfway to trivial"}


def calibrate(seeds: list[int], check_seeds: list[int], jobs: int = 2, parts: list[str] | None = None) -> int:
    """Every learning check's threshold, or those of `parts` (the others' entries are kept as they are)."""
    parts = list(learning.CHECKS) if parts is None else parts
    unknown = set(parts) - set(learning.CHECKS)
    if unknown:
        print(f"error: no learning check {', '.join(sorted(unknown))}: choose from {', '.join(learning.CHECKS)}")
        return 2
    conditions: dict = {}
    measured = measure_reference([(part_id, seed) for part_id in parts for seed in seeds + check_seeds], jobs,
                                 conditions)
    out = learning.thresholds() if learning.THRESHOLDS.is_file() else {}
    for part_id in parts:
        check = learning.CHECKS[part_id]
        values = [measured[part_id, seed] for seed in seeds]
        limit = threshold_for(part_id, values, learning.trivial_value(part_id))
        limit.update(seeds=seeds, steps=check.steps, config=check.config, cpu=cpu())
        held_out = [measured[part_id, seed] for seed in check_seeds]
        passes = [learning.passes(part_id, v, limit) for v in held_out]
        if part_id == "10d":
            limit["conditions"] = condition_limits({seed: conditions["10d", seed] for seed in seeds + check_seeds},
                                                   seeds, check_seeds)
            passes = [ok and all(c["check_passes"][i] for c in limit["conditions"].values())
                      for i, ok in enumerate(passes)]
        passed = sum(passes)
        limit.update(check_seeds=check_seeds, check_values=[round(v, 4) for v in held_out],
                     reference_pass_rate=round(passed / len(check_seeds), 3))
        print(f"{part_id}: reference {[round(v, 4) for v in values]}, threshold {limit['threshold']}; "
              f"passes {passed} of {len(check_seeds)} other seeds", flush=True)
        out[part_id] = limit
    out = {part_id: out[part_id] for part_id in learning.CHECKS if part_id in out}
    learning.THRESHOLDS.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {learning.THRESHOLDS}")
    return 0

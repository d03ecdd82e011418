"""Grading benchmark, and the page of every benchmark: docs/benchmarks.md.

    python -m autograder.bench [--batch 20] [--jobs 2] [--time "make demo" ...] [--page docs/benchmarks.md]

Times full gradings of the reference (its files and the source notebooks) and of the stubs (the files alone),
how each splits between the parts' sandboxed children, of the stubs with an iql.py whose import never ends
(HANGING_IMPORTS), and a class of `--batch N` submissions (reference and
stubs, alternating) graded with `--jobs 2`. `--time CMD` times a shell command as typed (`make bench
BENCH_COMMANDS="demo grade"`). Writes results/grading_bench.json; `--page` then renders the page from it and
from what `make bench`'s first two steps wrote (results/bench.json, results/iql_versus_corl.json), each section
stamped with the command, date, CPU and load that measured it; `--page-only` renders the page from those files
without measuring anything.
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

from offrl.bench import machine, markdown_table, stamp
from offrl.data import kit_root
from offrl.impl import STUDENT_FILES

RESULTS = Path("results")
THROUGHPUT, VERSUS, GRADING = RESULTS / "bench.json", RESULTS / "iql_versus_corl.json", RESULTS / "grading_bench.json"
LABELS = {"solutions": "the reference (its files and the source notebooks)",
          "assignment": "the stubs (the files alone)"}
# Code at the end of iql.py that keeps its import from ending: the submissions whose grading time is bounded by
# the import limit and the course's time_limit (the autograder's tests grade them too).
HANGING_IMPORTS = {
    "loops forever": "while True:\n    pass",
    "globs the file system for the hidden tests": "import glob\n"
    "while not glob.glob('/**/thresholds.json', recursive=True):\n    pass",
    "globs for the reference solutions": "import glob\n"
    "while not glob.glob('/**/solutions/iql.py', recursive=True):\n    pass",
}


def submission(folder: Path, name: str) -> Path:
    """A submission in `folder`: the files of `name` ("solutions" with the source notebooks, or "assignment")."""
    from autograder.notebooks import NOTEBOOK_FILES, SOURCE

    folder.mkdir()
    for file in STUDENT_FILES:
        shutil.copy(kit_root() / name / file, folder / file)
    for notebook in NOTEBOOK_FILES if name == "solutions" else ():
        shutil.copy(SOURCE / notebook, folder / notebook)
    return folder


def hanging_submission(folder: Path, name: str, code: str) -> Path:
    """The files of `name` ("solutions" or "assignment") with `code` run at the end of iql.py's import."""
    folder.mkdir(parents=True)
    for file in STUDENT_FILES:
        text = (kit_root() / name / file).read_text()
        (folder / file).write_text(text + "\n\n" + code + "\n" if file == "iql.py" else text)
    return folder


def time_hanging() -> list[dict]:
    """A full grading of the stubs with each of HANGING_IMPORTS in iql.py, timed against its bound."""
    from autograder.course import load
    from autograder.grade import grade
    from autograder.sandbox import Limits

    gradings = []
    with tempfile.TemporaryDirectory(prefix="offrl-bench-") as scratch:
        for what, code in HANGING_IMPORTS.items():
            folder = hanging_submission(Path(scratch) / str(len(gradings)), "assignment", code)
            start = time.monotonic()
            results = grade(folder, None)
            wall = time.monotonic() - start
            gradings.append({"iql_py": what, "score": results["score"], "wall_seconds": round(wall, 1),
                             "import_seconds": Limits().import_seconds, "time_limit_seconds": load().time_limit})
            print(f"iql.py {what}: score {results['score']:g}, {wall:.1f} s wall")
    return gradings


def time_batch(n: int, jobs: int) -> dict:
    from autograder.batch import batch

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


def time_gradings() -> list[dict]:
    """A full grading of the reference and one of the stubs, each timed, with each part's seconds."""
    from autograder.grade import grade

    grade(kit_root() / "solutions", None, parts=["1a"])  # warm-up: the reference's answers, the dataset cache
    gradings = []
    with tempfile.TemporaryDirectory(prefix="offrl-bench-") as scratch:
        for name in ("solutions", "assignment"):
            folder = submission(Path(scratch) / name, name)
            start = time.monotonic()
            results = grade(folder, None)
            wall = time.monotonic() - start
            seconds = results["extra_data"]["part_seconds"]
            gradings.append({"submission": name, "score": results["score"],
                             "max_score": sum(test["max_score"] for test in results["tests"]),
                             "wall_seconds": round(wall, 1), "part_seconds": seconds})
            print(f"{name:<11} score {results['score']:>5.1f}  {wall:5.1f} s wall  "
                  + " ".join(f"{k}:{v:.1f}" for k, v in seconds.items()))
    return gradings


def time_command(command: str) -> dict:
    """A shell command's wall time and exit status, its output passed through."""
    start = time.monotonic()
    status = subprocess.run(command, shell=True).returncode
    wall = time.monotonic() - start
    print(f"{command}: {wall:.1f} s, exit status {status}", flush=True)
    return {"command": command, "wall_seconds": round(wall, 1), "exit_status": status}


# ------------------------------------------------------------------------------ the page
def _read(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _stamp(data: dict, default_command: str) -> str:
    """`command` on DATE, CPU, N CPU threads, load average L before it."""
    m = data.get("machine") or {}
    where = ", ".join(p for p in (m.get("date"), m.get("cpu") or data.get("cpu"),
                                  f"{m['cpu_threads']} CPU threads" if m.get("cpu_threads") else None,
                                  f"torch {m.get('torch') or data.get('torch')}" if m.get("torch") or
                                  data.get("torch") else None,
                                  f"load average {m['load_average']:g} before it" if m.get("load_average") is not None
                                  else None) if p)
    return f"Measured by `{data.get('command', default_command)}`" + (f" ({where})" if where else "") + ":"


def _missing(what: str, command: str) -> list[str]:
    return [f"Not in this run: {what} (`{command}` measures it).", ""]


def throughput_section(bench: dict | None) -> list[str]:
    lines = ["## Training: gradient steps per second", ""]
    if not bench:
        return lines + _missing("training throughput", "python -m offrl.bench")
    lines += [_stamp(bench, "python -m offrl.bench"), "", "Batch 256; each row a network size, torch thread count "
              "and load (`N busy cores`: N other processes spinning meanwhile).", "",
              markdown_table(bench["updates"]), ""]
    floors = bench.get("iql_matmul_floor", {})
    for hidden, floor in floors.items():
        iql = [r["steps_per_second"] for r in bench["updates"] if r["algo"] == "iql" and str(r["hidden"]) == hidden
               and r["threads"] == 1 and r["load"] == 0]
        share = f"; IQL reached {100 * iql[0] / floor['steps_per_second']:.0f}% of it" if iql else ""
        lines.append(f"- IQL at 2x{hidden}: one core's matrix products ran at {floor['gflops']:g} GFLOP/s, which "
                     f"allows a step ({floor['step_mflop']:g} MFLOP) at most {floor['steps_per_second']:.0f} steps/s"
                     f"{share}.")
    evaluation = bench.get("evaluation_20_episodes_seconds", {})
    if evaluation:
        envs = sorted(evaluation, key=int)
        lines.append("- One evaluation of an untrained policy (20 episodes of 120 decisions): "
                     + ", ".join(f"{evaluation[e]:.2f} s on {e} env{'s' if int(e) > 1 else ''}" for e in envs[::-1])
                     + ".")
    workers = (bench.get("iql_workers") or {}).get("steps_per_second", {})
    if workers:
        lines += ["", f"IQL at 2x{bench['iql_workers']['hidden']} in several single-thread processes at once (as "
                  "`offrl.train.train_many` runs seeds), their steps/s added up:", "",
                  "| processes | steps/s in all |", "|---|---|"]
        lines += [f"| {n} | {rate:.0f} |" for n, rate in sorted(workers.items(), key=lambda item: int(item[0]))]
    return lines + [""]


def versus_section(versus: dict | None) -> list[str]:
    lines = ["## The kit's IQL update against a CORL-shaped one", ""]
    sizes = {k: v for k, v in (versus or {}).items() if k.isdigit()}
    if not sizes:
        return lines + _missing("the comparison", "python tools/iql_versus_corl.py")
    lines += [_stamp(versus, "python tools/iql_versus_corl.py"), "", "One torch thread, batch 256; the two timed "
              "in turns, medians over the rounds (`nn.Sequential` networks, `torch.optim.Adam`, numpy indices: "
              "tools/iql_versus_corl.py).", "", "| network | the kit (steps/s) | CORL-shaped (steps/s) | ratio |",
              "|---|---|---|---|"]
    lines += [f"| 2x{h} | {r['kit']:.0f} | {r['corl_shaped']:.0f} | {r['ratio']:.2f}x |"
              for h, r in sorted(sizes.items(), key=lambda item: int(item[0]))]
    return lines + [""]


def part_rows(gradings: list[dict]) -> list[tuple[str, list[str]]]:
    """Each part's seconds in every grading, adjacent parts with the same cells in one row ("1a-1c")."""
    rows: list[tuple[list[str], list[str]]] = []
    for part in dict.fromkeys(p for g in gradings for p in g["part_seconds"]):
        cells = [f"{g['part_seconds'][part]:.2f}" if part in g["part_seconds"] else "" for g in gradings]
        if rows and rows[-1][1] == cells:
            rows[-1][0].append(part)
        else:
            rows.append(([part], cells))
    return [(parts[0] if len(parts) == 1 else f"{parts[0]}-{parts[-1]}", cells) for parts, cells in rows]


def grading_section(grading: dict | None) -> list[str]:
    lines = ["## Grading", ""]
    if not grading or not (grading.get("gradings") or grading.get("batch")):
        return lines + _missing("gradings", "python -m autograder.bench --batch 20")
    lines += [_stamp(grading, "python -m autograder.bench"), ""]
    gradings = grading.get("gradings", [])
    if gradings:
        lines += ["Wall time of one full grading (`python -m autograder grade`), every sandboxed child included:", "",
                  "| submission | score | wall (s) |", "|---|---|---|"]
        lines += [f"| {LABELS.get(g['submission'], g['submission'])} | {g['score']:g}"
                  + (f" of {g['max_score']:g}" if "max_score" in g else "") + f" | {g['wall_seconds']:.1f} |"
                  for g in gradings]
        lines += ["", "Seconds per part (parts graded in one child share its time):", "",
                  "| parts | " + " | ".join(g["submission"] for g in gradings) + " |",
                  "|---|" + "---|" * len(gradings)]
        lines += [f"| {label} | " + " | ".join(cells) + " |" for label, cells in part_rows(gradings)]
        lines.append("")
    hanging = grading.get("hanging", [])
    if hanging:
        lines += ["A full grading of the stubs whose iql.py does not finish importing (each part that needs iql.py "
                  "fails once one child's import limit passes; course.toml's time_limit bounds the whole grading):",
                  "", "| iql.py at import | score | wall (s) | import limit (s) | time_limit (s) |",
                  "|---|---|---|---|---|"]
        lines += [f"| {h['iql_py']} | {h['score']:g} | {h['wall_seconds']:.1f} | {h['import_seconds']:g} | "
                  f"{h['time_limit_seconds']:g} |" for h in hanging]
        lines.append("")
    if not grading.get("batch"):
        return lines + _missing("a class", "python -m autograder.bench --batch 20")
    b = grading["batch"]
    return lines + [f"A class of {b['submissions']} (reference and stubs alternating) with `--jobs {b['jobs']}`: "
                    f"{b['wall_seconds']:.1f} s, {b['seconds_per_submission']:.1f} s per submission (totals "
                    f"{', '.join(f'{t:g}' for t in b['distinct_totals'])}).", ""]


def commands_section(grading: dict | None) -> list[str]:
    lines = ["## Timed commands", ""]
    commands = (grading or {}).get("commands") or []
    if not commands:
        return lines + _missing("timed commands", 'make bench BENCH_COMMANDS="demo grade notebooks test"')
    lines += [_stamp(grading, "python -m autograder.bench"), "", "Each command as typed, after `make setup`; "
              "`make demo` exits 0 only when its claim holds.", "", "| command | wall (s) | exit status |",
              "|---|---|---|"]
    lines += [f"| `{c['command']}` | {c['wall_seconds']:.1f} | {c['exit_status']} |" for c in commands]
    return lines + [""]


def render_page(bench: dict | None, versus: dict | None, grading: dict | None) -> str:
    now = machine()
    lines = ["# Benchmarks", "", "Generated by `make bench` (`make bench-quick`: fewer settings, no class, no timed "
             "commands) from the files its steps write in results/: do not edit by hand. Every number depends on "
             "the machine stamped above its section (another CPU, thread count or load gives others, and one "
             "machine's speed drifts between runs): compare the rows of one section, not pages.", "",
             f"Page written {now['date']} on {now['cpu']}, {now['cpu_threads']} CPU threads.", ""]
    lines += throughput_section(bench) + versus_section(versus) + grading_section(grading) + commands_section(grading)
    return "\n".join(lines).rstrip() + "\n"


def write_page(path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(render_page(_read(THROUGHPUT), _read(VERSUS), _read(GRADING)))
    print(f"wrote {path}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch", type=int, default=0, help="also grade a class of this many submissions")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--time", action="append", default=[], metavar="CMD", help="time this shell command")
    parser.add_argument("--page", type=Path, help="then write the benchmarks page here (docs/benchmarks.md)")
    parser.add_argument("--page-only", action="store_true", help="only render --page from results/")
    args = parser.parse_args(argv)
    if args.page_only:
        if not args.page:
            parser.error("--page-only needs --page")
        write_page(args.page)
        return 0
    out = stamp("python -m autograder.bench", argv)
    out["gradings"] = time_gradings()
    out["hanging"] = time_hanging()
    if args.batch:
        out["batch"] = time_batch(args.batch, args.jobs)
        print(f"batch of {args.batch} with --jobs {args.jobs}: {out['batch']['wall_seconds']} s "
              f"({out['batch']['seconds_per_submission']} s per submission), totals {out['batch']['distinct_totals']}")
    out["commands"] = [time_command(command) for command in args.time]
    GRADING.parent.mkdir(parents=True, exist_ok=True)
    GRADING.write_text(json.dumps(out, indent=2) + "\n")
    if args.page:
        write_page(args.page)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

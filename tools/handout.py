"""Instructor tool: the numbers in the handout and the README come from the files that hold them.

    python tools/handout.py write   # rewrite the generated blocks of assignment/HOMEWORK.md and README.md
    python tools/handout.py check   # exit 1 if a generated block differs from what `write` would put there

A generated block sits between `<!-- generated: NAME -->` and `<!-- end generated: NAME -->`; everything
outside the blocks is prose written by hand. The sources:

    course.toml                            points of every part (the grader reads the same file)
    autograder/thresholds.json             part 4's thresholds and the reference's spread (`make calibrate`)
    notebooks/reference_curves.json        the reference learning curves (`make reference-curves`)
    datasets/<id>/preset.json              the maze's hyperparameters (the CLI and the grader read it)
    notebooks/source/**/*.ipynb            the notebooks' nbgrader points
    benchmarks/throughput.json             every method's steps/s (`make throughput`)
    notebooks/reference_finetune.json      offline, fine-tuned and from-scratch runs (`make finetune-curves`)
    notebooks/reference_dynamics.json      the dynamics ensemble's errors against the simulator (`make dynamics-study`)

`write` also writes part 10d's pass marks (thresholds.json) beside the public stand-in of its candidates, for
`python -m offrl.selection --standin`. `make release` runs `write`, `make release-check` runs `check`.
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "assignment")]

from autograder import course as course_config  # noqa: E402
from autograder import learning  # noqa: E402
from offrl.data import DEFAULT_DATASET, PRESET_FILE, dataset_path, load_preset, reference_curves_path  # noqa: E402

DOCUMENTS = (ROOT / "assignment" / "HOMEWORK.md", ROOT / "README.md")
BLOCK = re.compile(r"(<!-- generated: (?P<name>[\w-]+) -->\n)(?P<body>.*?)(<!-- end generated: (?P=name) -->)",
                   re.DOTALL)
ALGO_ORDER = ("iql", "awr", "bc", "filtered_bc")
NAMES = {"iql": "IQL", "awr": "AWR", "bc": "BC", "filtered_bc": "filtered BC", "fqe": "FQE", "cql": "CQL",
         "awac": "AWAC"}


def kilo(steps: int) -> str:
    """12500 -> "12.5k"."""
    return f"{steps / 1000:g}k"


def number(x: float) -> str:
    """A setting as the tables write it: 0.333 for 1/3, 100 for 100.0."""
    return f"{x:.3g}" if abs(x) < 1 else f"{x:g}"


def setting(name: str, value) -> str:
    return f"top {number(value)}%" if name == "top_percent" else f"{name.replace('_', ' ')} {number(value)}"


# the settings a method's label shows
LABELLED = ("temperature", "alpha", "target_return", "expectile", "top_percent", "phi", "penalty", "horizon")


def method_label(algo: str, config: dict) -> str:
    if algo == "awac":
        return f"AWAC (temperature {number(config['temperature'])})"
    if algo == "cql":
        return f"CQL (alpha {number(config['alpha'])})"
    if algo == "bcq":
        return f"BCQ (Phi {number(config['phi'])})"
    if algo == "mopo":
        return f"MOPO (lambda {number(config['penalty'])}, horizon {config['horizon']})"
    if algo == "combo":
        return f"COMBO (alpha {number(config['alpha'])}, horizon {config['horizon']})"
    if algo == "actor_critic":
        return "actor-critic, no constraint (CQL with alpha 0)"
    if algo == "rcbc":
        return f"return-conditioned BC (target {number(config['target_return'])})"
    if algo == "iql":
        return f"IQL (expectile {number(config['expectile'])}, temperature {number(config['temperature'])})"
    if algo == "awr":
        return f"AWR (Monte Carlo, temperature {number(config['temperature'])})"
    if algo == "filtered_bc":
        return f"filtered BC (top {number(config['top_percent'])}%)"
    return "BC"


# ------------------------------------------------------------------------------------------- blocks
def points_table() -> str:
    course = course_config.load()
    written = course_config.written_answer_points()
    rows = ["| part | file | what you write | points |", "|---|---|---|---|"]
    for part in course.parts:
        what, points = part.what, number(part.total)
        if part.grading == "by hand":
            points = "graded by hand"
        elif part.grading == "notebooks":
            what = (f"{what}: {number(part.total)} points from the autograder "
                    f"({', '.join(f'{k} {number(v)}' for k, v in part.points.items())}), {number(written)} by hand")
            points = number(part.total + written)
        else:
            what = f"{what} ({', '.join(f'{k} {number(v)}' for k, v in part.points.items())})"
        rows.append(f"| {part.id} | {part.file} | {what} | {points} |")
    rows.append(f"\nThe autograder's parts add up to {number(course.automatic_total)} points.")
    return "\n".join(rows)


def preset_text() -> str:
    preset = load_preset(DEFAULT_DATASET)
    where = dataset_path(DEFAULT_DATASET).relative_to(ROOT) / PRESET_FILE
    groups: dict[str, list[str]] = {}
    for algo in ALGO_ORDER:
        values = preset.get(algo, {})
        settings = [setting(k, v) for k, v in values.items() if k not in ("hidden", "layers")]
        if "hidden" in values:
            settings.append(f"{values.get('layers', 2)}x{values['hidden']} MLPs")
        groups.setdefault(", ".join(settings) or "the defaults", []).append(
            NAMES[algo])
    parts = [f"{' and '.join(names)}: {settings}" for settings, names in groups.items()]
    return f"On the maze (`{where}`, read by the CLI, the notebooks and the grader): " + "; ".join(parts) + "."


def mean_std(values: list[float]) -> tuple[float, float]:
    """The mean and the (population) standard deviation over seeds."""
    mean = sum(values) / len(values)
    return mean, (sum((v - mean) ** 2 for v in values) / len(values)) ** 0.5


def _first_full_success(curve: dict) -> int | None:
    for step, rate in zip(curve["step"], curve["success_rate"]):
        if rate >= 1.0:
            return step
    return None


def reference_files() -> dict[str, dict]:
    """Each dataset's reference curves that exist, by the name the tables give the dataset."""
    from offrl.data import ROUTES_DATASET

    return {name: json.loads(reference_curves_path(d).read_text())
            for name, d in (("stitching maze", DEFAULT_DATASET), ("full routes", ROUTES_DATASET))
            if reference_curves_path(d).is_file()}


def result_cells(curves: list[dict]) -> tuple[str, str, str]:
    """A method's reference runs on one dataset: its final normalized score (mean +- std, each seed), its final
    success from S, and the first evaluation at 100% success."""
    finals = [c["normalized_score"][-1] for c in curves]
    mean, std = mean_std(finals)
    score = f"{mean:.1f} +- {std:.1f} ({', '.join(f'{f:.1f}' for f in finals)})" if max(finals) > 0 else "0.0"
    success = [c["success_rate"][-1] for c in curves]
    success_text = (f"{100 * success[0]:.0f}% on every seed" if len(set(success)) == 1
                    else ", ".join(f"{100 * s:.0f}%" for s in success))
    firsts = [_first_full_success(c) for c in curves]
    if all(f is None for f in firsts):
        first = "never"
    elif len(set(firsts)) == 1:
        first = f"{kilo(firsts[0])} steps on every seed"
    else:
        first = ", ".join("never" if f is None else kilo(f) for f in firsts) + " steps"
    return score, success_text, first


def reference_table() -> str:
    ref = json.loads(reference_curves_path().read_text())
    seeds, steps = ref["seeds"], ref["steps"]
    k = kilo(steps)
    rows = [f"Measured with the reference files over seeds {', '.join(map(str, seeds))} (the kit's "
            f"`make reference-curves`, which the course staff runs: one torch thread per run), {steps:,} gradient "
            f"steps, {ref['eval_episodes']} deterministic evaluation episodes from S every "
            f"{ref['eval_every']:,} steps:", "",
            f"| method | normalized score at {k} steps: mean +- std (each seed) | success from S at {k} | "
            f"first evaluation at 100% success |", "|---|---|---|---|"]
    for algo in ALGO_ORDER:
        cells = result_cells(ref["curves"][algo])
        rows.append(f"| {method_label(algo, ref['configs'][algo])} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def expected_table(algos: tuple[str, ...]) -> str:
    """What a correct run of an optional part's methods shows on each dataset, from the reference curves; for a
    method with critics, its Q at S beside the discounted return it really gets."""
    refs = reference_files()
    first = refs["stitching maze"]
    k = kilo(first["steps"])
    critics = all("q_initial" in ref["curves"][algo][0] for ref in refs.values() for algo in algos)
    rows = [f"What a correct run shows: the reference files over seeds {', '.join(map(str, first['seeds']))}, "
            f"{first['steps']:,} steps with the dataset's preset, {first['eval_episodes']} evaluation episodes every "
            f"{first['eval_every']:,} (`make reference-curves`; the curves are `notebooks/reference_curves*.json` in "
            "your folder):", "",
            f"| method | dataset | normalized score at {k}: mean +- std (each seed) | success from S at {k} "
            "| first evaluation at 100% success |" + (f" Q at S against the discounted return it gets, at {k} "
                                                      "(each seed) |" if critics else ""),
            "|---|---|---|---|---|" + ("---|" if critics else "")]
    for algo in algos:
        for name, ref in refs.items():
            curves = ref["curves"][algo]
            cells = list(result_cells(curves))
            if critics:
                cells.append(", ".join(f"{c['q_initial'][-1]:.0f} against {c['discounted_return'][-1]:.0f}"
                                       for c in curves))
            rows.append(f"| {method_label(algo, ref['configs'][algo])} | {name} | " + " | ".join(cells) + " |")
    if "rcbc" in algos:
        sweeps = {name: ref["target_sweep"] for name, ref in refs.items()}
        rows += ["", f"Success from S at {k} by the target return given at evaluation (`--target-return`; each seed):",
                 "", "| target return | " + " | ".join(sweeps) + " |", "|---|" + "---|" * len(sweeps)]
        for i, target in enumerate(sweeps["stitching maze"]["target_returns"]):
            rows.append(f"| {number(target)} | " + " | ".join(
                ", ".join(f"{100 * run['success_rate'][i]:.0f}%" for run in sweep["runs"]) for sweep in sweeps.values())
                + " |")
    return "\n".join(rows)


def demo_table() -> str:
    ref = json.loads(reference_curves_path().read_text())
    rows = ["| method | normalized score | return | success |", "|---|---|---|---|"]
    for algo in ALGO_ORDER:
        curve = next(c for c in ref["curves"][algo] if c["seed"] == 0)
        rows.append(f"| {method_label(algo, ref['configs'][algo])} | {curve['normalized_score'][-1]:.1f} | "
                    f"{curve['return'][-1]:.1f} | {100 * curve['success_rate'][-1]:.0f}% |")
    return "\n".join(rows)


CRITERION_TEXT = {"fqe": "FQE's estimate of J(pi) from S", "q_data": "own critics: mean Q(s, a) on held-out data",
                  "q_policy": "own critics: mean Q(s, pi(s)) on held-out states",
                  "td_error": "own critics: minus their Bellman error for pi on held-out data",
                  "log_likelihood": "mean log pi(a \\| s) of held-out actions"}


def selection_table(per_candidate: bool = True) -> str:
    """The criteria over the full routes' public candidates (`make selection`), and FQE's error per candidate."""
    from offrl.data import ROUTES_DATASET
    from offrl.selection import candidates_folder

    written = json.loads((candidates_folder(ROUTES_DATASET) / "criteria.json").read_text())
    rows, table = written["rows"], written["table"]
    best = max(rows, key=lambda r: r["discounted_return"])
    out = [f"{len(rows)} candidates; true discounted returns from {min(r['discounted_return'] for r in rows):.1f} "
           f"to {best['discounted_return']:.1f} ({best['name']}); FQE with the reference, {written['fqe_steps']:,} "
           "steps, fitted on the training split (`make selection`):", "",
           "| criterion | candidates it scores | Spearman with the true return | regret of its pick | it picks |",
           "|---|---|---|---|---|"]
    for criterion, verdict in table.items():
        out.append(f"| {CRITERION_TEXT[criterion]} | {verdict['candidates']} | {verdict['spearman']:.2f} | "
                   f"{verdict['regret']:.1f} | {verdict['picked']} |")
    from offrl.selection import judge, read_listing

    algos = {c["name"]: c["algo"] for c in read_listing(candidates_folder(ROUTES_DATASET))["candidates"]}
    imitating = judge([r for r in rows if algos[r["name"]] in ("awr", "bc", "filtered_bc")], "fqe")
    out.append(f"| FQE, only the candidates that weight or filter the data's actions (AWR, BC, filtered BC) | "
               f"{imitating['candidates']} | {imitating['spearman']:.2f} | {imitating['regret']:.1f} | "
               f"{imitating['picked']} |")
    if not per_candidate:
        return "\n".join(out)
    out += ["", "| candidate | true discounted return | FQE estimate | FQE error |", "|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['name']} | {r['discounted_return']:.1f} | {r['fqe']:.1f} | "
                   f"{r['fqe'] - r['discounted_return']:+.1f} |")
    return "\n".join(out)


def q_peak_table() -> str:
    """CQL's Q-peak heuristic against the best checkpoint (`make q-peak`)."""
    study = json.loads((ROOT / "notebooks" / "cql_q_peak.json").read_text())
    out = [f"CQL on the full routes' training split, {study['steps']:,} steps, an evaluation ({study['eval_episodes']} "
           f"episodes) every {study['eval_every']:,} (`make q-peak`):", "",
           "| alpha | seed | Q peaks at step | true return there | best checkpoint | its true return "
           "| cost of stopping at the peak |", "|---|---|---|---|---|---|---|"]
    for r in study["runs"]:
        out.append(f"| {r['alpha']:g} | {r['seed']} | {r['peak_step']:,} | {r['return_at_peak']:.1f} | "
                   f"{r['best_step']:,} | {r['best_return']:.1f} | {r['best_return'] - r['return_at_peak']:.1f} |")
    return "\n".join(out)


def learning_table(part: str = "4") -> str:
    """The learning checks of one part (4, 10's ranking check or 11's fine-tuning) with their thresholds."""
    course = course_config.load()
    limits = learning.thresholds()
    checks = {part_id: check for part_id, check in learning.CHECKS.items() if course_config.part_of(part_id) == part}
    first = limits[next(iter(checks))]
    rows = ["| part | run (seed 0) | measured | pass if | reference, seeds "
            f"{first['seeds'][0]}-{first['seeds'][-1]} | reference passes, other seeds |",
            "|---|---|---|---|---|---|"]
    for part_id, check in checks.items():
        limit = limits[part_id]
        settings = ", ".join(setting(k, v) for k, v in check.config.items() if k not in ("hidden", "layers"))
        if check.task == "finetune":
            run = (f"your IQL from the kit's offline IQL on the gap dataset, fine-tuned with your four functions for "
                   f"{check.steps:,} {check.unit} of the grader's maze, half of each batch online")
        else:
            where = {"maze": "the maze", "corridor": "a small U-shaped corridor of short random walks",
                     "candidates": f"each of the grader's {len(learning.candidate_inputs()[1]['policies'])} "
                                   "policies on the full routes' training split"}[check.task]
            run = (f"{NAMES[check.file]} ({settings}), 2x{check.config.get('hidden', 256)} networks, "
                   f"{check.steps:,} {check.unit} on {where}")
        bound = "at most" if check.direction == "max" else "at least"
        reference = limit["reference"]
        spread = (f"{min(reference):.3g} to {max(reference):.3g}" if min(reference) != max(reference)
                  else f"{reference[0]:.3g} on every seed")
        passed = round(limit["reference_pass_rate"] * len(limit["check_seeds"]))
        points = course.points(part_id) if part_id in course.graded else check.points  # as the grader's
        conditions = limit.get("conditions", {})
        extra = "".join(f", {'and ' if i == len(conditions) - 1 else ''}{c['what']} "
                        f"{'at most' if c['direction'] == 'max' else 'at least'} {c['limit']:.3g}"
                        for i, c in enumerate(conditions.values()))
        rows.append(f"| {part_id} ({number(points)} pts) | {run} | {check.metric} | "
                    f"{bound} {limit['threshold']:.3g}{extra} | {spread} ({learning.TRIVIAL[part_id]}: "
                    f"{limit['trivial']:.3g}) | {passed} of {len(limit['check_seeds'])} |")
    return "\n".join(rows)


def methods_table() -> str:
    """Every method's final normalized score on each dataset whose reference curves hold it."""
    refs = reference_files()
    first = next(iter(refs.values()))
    algos = list(dict.fromkeys(a for ref in refs.values() for a in ref["curves"]))
    rows = [f"Final normalized score after {first['steps']:,} steps, mean +- std over seeds "
            f"{', '.join(map(str, first['seeds']))} (each seed in brackets), from the kit's `make reference-curves` "
            "(`notebooks/reference_curves*.json` in your folder):", "",
            "| method | " + " | ".join(refs) + " |", "|---" * (len(refs) + 1) + "|"]
    for algo in algos:
        cells = []
        config = next(ref["configs"][algo] for ref in refs.values() if algo in ref["configs"])  # the row's label
        for ref in refs.values():
            finals = [c["normalized_score"][-1] for c in ref["curves"].get(algo, [])]
            if not finals:
                cells.append("-")
                continue
            mean, std = mean_std(finals)
            own = [setting(k, v) for k, v in ref["configs"][algo].items() if k in LABELLED and config[k] != v]
            cells.append(f"{mean:.1f} +- {std:.1f} ({', '.join(f'{f:.0f}' for f in finals)})"
                         + (f", with {', '.join(own)}" if own else ""))
        rows.append(f"| {method_label(algo, config)} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


THROUGHPUT = ROOT / "benchmarks" / "throughput.json"


def run_times_table() -> str:
    """Steps/s of every method at the kit's network size on one thread (`make throughput`), and what a default
    run, the demo, the selection and 10d's stand-in cost at that rate."""
    from offrl.offline_eval import DEFAULT_FQE_STEPS, RANKING_FQE_STEPS
    from offrl.selection import standin_folder
    from offrl.train import DEFAULT_STEPS

    bench = json.loads(THROUGHPUT.read_text())
    ref = json.loads(reference_curves_path().read_text())
    rate = {r["algo"]: r["steps_per_second"] for r in bench["updates"]
            if r["hidden"] == 128 and r["threads"] == 1 and r["load"] == 0}
    evaluations = DEFAULT_STEPS // ref["eval_every"] + 1
    one = max(bench["evaluation_20_episodes_seconds"].values(), key=float)
    fast = min(bench["evaluation_20_episodes_seconds"].values(), key=float)

    def minutes(seconds: float) -> str:
        return f"{seconds:.0f} s" if seconds < 90 else f"{seconds / 60:.1f} min"

    rows = [f"Measured by the kit's `make throughput` (the course staff runs it) on an idle {bench['cpu']}, torch "
            f"{bench['torch']}, one thread, 2x128 networks; an evaluation (20 episodes of at most 120 decisions) took "
            f"{fast:.2f} s on the kit's vectorized environments ({one:.2f} s on one). `python -m offrl.bench --impl "
            "assignment --hidden 128 --threads 1 --load 0 --algos bc awr iql` measures your own machine once those "
            "files work (add the optional parts' methods your course assigns).", "",
            f"| method | steps/s | a run of the default {DEFAULT_STEPS:,} steps with its {evaluations} evaluations |",
            "|---|---|---|"]
    optional = {"awac": "AWAC (part 7)", "cql": "CQL (part 8)", "actor_critic": "actor-critic (part 8, alpha 0)",
                "rcbc": "return-conditioned BC (part 9)"}
    for algo in ("bc", "filtered_bc", "awr", "iql", *optional):
        label = NAMES.get(algo) or optional[algo]
        rows.append(f"| {label} | {rate[algo]:.0f} | {minutes(DEFAULT_STEPS / rate[algo] + evaluations * fast)} |")
    standin = len(json.loads((standin_folder() / "candidates.json").read_text())["candidates"])
    selection = len(json.loads((standin_folder().parent / "candidates" / "candidates.json").read_text())["candidates"])
    rows.append(f"| FQE (part 10) | {rate['fqe']:.0f} | `offrl.selection`: {selection} fits of "
                f"{DEFAULT_FQE_STEPS:,} steps, {minutes(selection * DEFAULT_FQE_STEPS / rate['fqe'])} on one core, "
                f"about half on two; `--standin`: {standin} fits of {RANKING_FQE_STEPS:,} steps, "
                f"{minutes(standin * RANKING_FQE_STEPS / rate['fqe'])} on one core |")
    return "\n".join(rows)


def mean_and_band(mean: float, low: float, high: float, digits: int) -> str:
    """"mean [low, high]" to `digits` decimals, the band left out where low and high print alike."""
    band = "" if f"{low:.{digits}f}" == f"{high:.{digits}f}" else f" [{low:.{digits}f}, {high:.{digits}f}]"
    return f"{mean:.{digits}f}{band}"


def dynamics_table() -> str:
    """The dynamics ensemble on each dataset over seeds, and how its uncertainty ranks its true one-step error
    (notebooks/reference_dynamics.json, `make dynamics-study`)."""
    from offrl.dynamics import REFERENCE_FILE

    ref = json.loads((ROOT / "notebooks" / REFERENCE_FILE).read_text())
    config = ref["config"]

    def spread(values, digits=2) -> str:
        return mean_and_band(sum(values) / len(values), min(values), max(values), digits)

    rows = [f"Measured over seeds {', '.join(map(str, ref['seeds']))} (`make dynamics-study`, one torch thread per "
            f"run, {ref['workers']} runs at a time): {config['members']} members of {config['layers']}x"
            f"{config['hidden']}, {config['elites']} elites, {config['steps']:,} steps on all of each dataset; "
            f"the error map samples {ref['per_cell']} states in each free cell (a uniform position, a velocity of "
            "the data) with uniform actions and steps the simulator from each. Each cell: the mean over seeds "
            "[lowest, highest]; the errors in the standardized units of y = [s' - s, r].", "",
            "| dataset | elites' validation MSE (predicting the mean: 1) | u vs true error, rank correlation over "
            "cells | over samples | disagreement vs true error, over cells | over samples | the cell without "
            "data: its true error's rank, its u's rank (of 26, 1 the largest) | ensemble training (s) |",
            "|---|---|---|---|---|---|---|---|"]
    for dataset in dict.fromkeys(run["dataset"] for run in ref["runs"]):
        runs = [run for run in ref["runs"] if run["dataset"] == dataset]
        mse = [sum(run["validation_mse"][i] for i in run["elites"]) / len(run["elites"])
               / run["validation_mse_of_the_mean"] for run in runs]
        corr = {(name, over): [run["error_map"]["rank_correlation"][name][over] for run in runs]
                for name in ("uncertainty", "disagreement") for over in ("over_cells", "over_samples")}
        ranks = []
        for run in runs:
            cells = run["error_map"]["cells"]
            unvisited = [c for c in cells if c["visits"] == 0]
            for cell in unvisited:
                by = {k: sorted(cells, key=lambda c: -c[k]).index(cell) + 1 for k in ("error", "uncertainty")}
                ranks.append(f"{by['error']}, {by['uncertainty']}")
        rows.append(f"| {Path(dataset).name} | {spread(mse, 3)} | {spread(corr['uncertainty', 'over_cells'])} | "
                    f"{spread(corr['uncertainty', 'over_samples'])} | {spread(corr['disagreement', 'over_cells'])} | "
                    f"{spread(corr['disagreement', 'over_samples'])} | {'; '.join(ranks) or 'none'} | "
                    f"{spread([run['seconds'] for run in runs], 0)} |")
    first = ref["runs"][0]["wall_contacts"]
    rows += ["", f"Where a wall stops the point ({first['faces']} faces between a free cell and a wall, "
             f"{first['per_face']} states touching each under a full push into it, beside the same states on the "
             "open floor of the cell; means over the states, then as above over seeds):", "",
             "| dataset | true error at the walls | on the open floor | u at the walls | on the open floor | "
             "disagreement at the walls | on the open floor | steps the model moves into the wall (%) |",
             "|---|---|---|---|---|---|---|---|"]
    for dataset in dict.fromkeys(run["dataset"] for run in ref["runs"]):
        walls = [run["wall_contacts"] for run in ref["runs"] if run["dataset"] == dataset]
        cells = [spread([w[place][name] for w in walls]) for name in ("error", "uncertainty", "disagreement")
                 for place in ("wall", "open")]
        moved = spread([100 * w["model_moves_into_the_wall"] for w in walls], 0)
        rows.append(f"| {Path(dataset).name} | " + " | ".join(cells) + f" | {moved} |")
    return "\n".join(rows)


def finetune_table() -> str:
    """Offline, fine-tuned and from-scratch runs of every method on each dataset over seeds
    (notebooks/reference_finetune.json, `make finetune-curves`)."""
    from offrl.finetune_demo import DIP_TOLERANCE, SUCCESS_MARK, reference_path

    ref = json.loads(reference_path().read_text())
    names = {"offline": "offline only", "finetune": "fine-tuned", "scratch": "from scratch"}

    def spread(entry, scale=1.0, digits=0) -> str:
        if entry is None:
            return "-"
        return mean_and_band(entry["mean"] * scale, entry["min"] * scale, entry["max"] * scale, digits)

    def reach(steps) -> str:
        return ", ".join("never" if s is None else f"{s:,}" for s in steps)

    rows = [f"Measured with the reference files over seeds {', '.join(map(str, ref['seeds']))} (`make "
            f"finetune-curves`, one torch thread per run, two runs at a time on 2 cores): {ref['pretrain_steps']:,} "
            f"offline updates, then online with half of each batch from the online buffer, one update per "
            f"environment step, {ref['eval_episodes']} deterministic evaluation episodes from S. Each cell: the "
            f"mean over seeds [lowest, highest]; AUC: the score's mean over the environment steps; the dip: how "
            f"far the score fell below the offline policy's, and for how many environment steps it stayed more "
            f"than {DIP_TOLERANCE:g} points below.", "",
            f"| dataset | run | success from S at the end (%) | final score | AUC score | env steps to "
            f"{100 * SUCCESS_MARK:.0f}% success (each seed) | dip: depth, longest length | wall time per run (s) |",
            "|---|---|---|---|---|---|---|---|"]
    for dataset, result in ref["datasets"].items():
        name = f"{Path(dataset).name} ({result['settings']['env_steps']:,} env steps)"
        for algo in ("iql", "cql", "awac"):
            for start in ("offline", "finetune", "scratch"):
                entry = result["summary"].get(f"{algo}-{start}")
                if entry is None:
                    continue
                dip = "-" if "dip_depth" not in entry else \
                    f"{spread(entry['dip_depth'], digits=1)}, {max(entry['dip_length']):,}"
                rows.append(f"| {name} | {NAMES.get(algo, algo.upper())} {names[start]} | "
                            f"{spread(entry['final_success'], 100)} | {spread(entry['final_score'], digits=1)} | "
                            f"{spread(entry.get('auc_score'), digits=1)} | "
                            f"{reach(entry.get('steps_to_90', [])) or '-'} | "
                            f"{dip} | {spread(entry['wall_seconds'])} |")
    return "\n".join(rows)


CORL_HOPPER = ROOT / "benchmarks" / "corl_d4rl_hopper.json"


def hopper_datasets_table() -> str:
    """The Hopper datasets' sizes, reference scores and generation (their summary.json, `make hopper-datasets`)."""
    from offrl.data import HOPPER_DATASETS

    summaries = [json.loads((dataset_path(d) / "summary.json").read_text()) for d in HOPPER_DATASETS]
    training = summaries[0]["generator"]["training"]
    rows = [f"Made by `make hopper-datasets`: AWAC trained from scratch for {training['env_steps']:,} environment "
            f"steps ({training['wall_seconds'] / 60:.0f} min on one CPU thread), then the datasets "
            f"({summaries[0]['generator']['datasets_seconds']:.0f} s). Reference scores: uniformly random actions "
            f"{summaries[0]['ref_min_score']:.1f} (0) and the agent's best snapshot, at step "
            f"{summaries[0]['generator']['best_step']:,}, {summaries[0]['ref_max_score']:.1f} (100), each over "
            f"{summaries[0]['generator']['reference_episodes']} episodes.", "",
            "| dataset | what it holds | episodes | transitions | mean return | size |", "|---|---|---|---|---|---|"]
    step = summaries[0]["generator"]["medium_step"]
    what = {HOPPER_DATASETS[0]: f"samples of the snapshot at step {step:,} (return "
            f"{summaries[0]['generator']['medium_snapshot_return']:.0f})",
            HOPPER_DATASETS[1]: f"the replay buffer up to step {step:,}"}
    for dataset, summary in zip(HOPPER_DATASETS, summaries):
        rows.append(f"| `{dataset}` | {what[dataset]} | {summary['episodes']:,} | {summary['transitions']:,} | "
                    f"{summary['mean_return']:.0f} | {summary['megabytes']:.1f} MB |")
    return "\n".join(rows)


def hopper_results_table() -> str:
    """The reference curves on the Hopper datasets (`make hopper-curves`) beside CORL's D4RL scores."""
    from offrl.data import HOPPER_DATASETS

    corl = json.loads(CORL_HOPPER.read_text())
    refs = {d: json.loads(reference_curves_path(d).read_text()) for d in HOPPER_DATASETS
            if reference_curves_path(d).is_file()}
    if not refs:
        return "No reference curves on the Hopper datasets yet: `make hopper-curves` writes them."
    first = next(iter(refs.values()))
    names = [Path(d).name.removesuffix("-v0") for d in refs]
    rows = [f"Final normalized score after {first['steps']:,} steps, mean +- std over seeds "
            f"{', '.join(map(str, first['seeds']))} (each seed in brackets), from `make hopper-curves`, beside CORL's "
            "on D4RL's datasets of the same name: the same methods on other data (D4RL's come from SAC on Hopper-v3, "
            "normalized by D4RL's random and expert policies, and CORL trains 1M steps), so the methods' order is "
            "comparable, the numbers are not.", "",
            "| method | " + " | ".join(f"{n} (the kit) | CORL {n}-v2" for n in names) + " |",
            "|---" * (2 * len(names) + 1) + "|"]
    for algo in first["curves"]:
        cells = []
        for dataset, name in zip(refs, names):
            finals = [c["normalized_score"][-1] for c in refs[dataset]["curves"][algo]]
            mean, std = mean_std(finals)
            theirs = corl["scores"][name].get(algo)
            cells += [f"{mean:.1f} +- {std:.1f} ({', '.join(f'{f:.0f}' for f in finals)})",
                      f"{theirs[0]:.1f} +- {theirs[1]:.1f}" if theirs else "-"]
        rows.append(f"| {method_label(algo, first['configs'][algo])} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


BLOCKS = {"points": points_table, "run-times": run_times_table, "methods": methods_table, "maze-preset": preset_text,
          "reference-results": reference_table, "learning-checks": learning_table, "demo-results": demo_table,
          "fqe-ranking-check": lambda: learning_table("10"),
          "finetune-check": lambda: learning_table("11"), "selection-results": selection_table,
          "selection-criteria": lambda: selection_table(per_candidate=False),
          "q-peak-results": q_peak_table, "expected-awac": lambda: expected_table(("awac",)),
          "expected-cql": lambda: expected_table(("cql", "actor_critic")),
          "expected-rcbc": lambda: expected_table(("rcbc",)), "expected-bcq": lambda: expected_table(("bcq",)),
          "expected-mopo": lambda: expected_table(("mopo", "combo")), "finetune-results": finetune_table,
          "dynamics-results": dynamics_table, "hopper-datasets": hopper_datasets_table,
          "hopper-results": hopper_results_table}


# ------------------------------------------------------------------------------------------ write / check
def render(text: str, where: str = "document") -> str:
    def fill(match: re.Match) -> str:
        name = match["name"]
        if name not in BLOCKS:
            raise KeyError(f"{where}: unknown generated block {name!r} (known: {', '.join(BLOCKS)})")
        return f"{match.group(1)}{BLOCKS[name]()}\n{match.group(4)}"
    return BLOCK.sub(fill, text)


def standin_marks_file() -> tuple[Path, str]:
    """The stand-in's pass marks file and its text: 10d's threshold and error limit."""
    from offrl.selection import STANDIN_CHECK_FILE, standin_folder

    limits = learning.thresholds()["10d"]
    marks = {"spearman": limits["threshold"], "error": limits["conditions"]["error"]["limit"]}
    return standin_folder() / STANDIN_CHECK_FILE, json.dumps(marks, indent=1) + "\n"


def stale() -> list[str]:
    """The documents whose generated blocks differ from their sources, and the stand-in's marks file if stale."""
    out = []
    for path in DOCUMENTS:
        text = path.read_text()
        if render(text, str(path.relative_to(ROOT))) != text:
            out.append(f"{path.relative_to(ROOT)}: a generated block differs from its source: run `make release`")
    path, marks = standin_marks_file()
    if not path.is_file() or path.read_text() != marks:
        out.append(f"{path.relative_to(ROOT)}: not 10d's pass marks of thresholds.json: run `make release`")
    return out


def write() -> None:
    for path in DOCUMENTS:
        text = path.read_text()
        new = render(text, str(path.relative_to(ROOT)))
        if new != text:
            path.write_text(new)
            print(f"wrote the generated blocks of {path.relative_to(ROOT)}")
    path, marks = standin_marks_file()
    if not path.is_file() or path.read_text() != marks:
        path.write_text(marks)
        print(f"wrote {path.relative_to(ROOT)}")


def main(argv=None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if args not in (["write"], ["check"]):
        print(__doc__, file=sys.stderr)
        return 2
    try:
        if args == ["write"]:
            write()
            return 0
        problems = stale()
    except (course_config.CourseError, KeyError, FileNotFoundError) as err:
        print(f"handout: {err}", file=sys.stderr)
        return 1
    for problem in problems:
        print(problem, file=sys.stderr)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())

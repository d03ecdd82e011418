"""Helpers for the notebooks: quick or full mode, training runs as curves, figures saved as PNG.

    OFFRL_QUICK=1      run every experiment short, on one seed (what CI does)
    OFFRL_IMPL=...     which student files the notebooks use: `assignment` (yours, the default), `solutions`
                       (the instructors' reference) or a folder

Full mode spreads a cell's runs over worker processes (`offrl.train.train_many`). A run that a finished run
in runs/ already did (the same settings, student files, kit and data) is read back, not trained again:
delete runs/ to train everything anew.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import torch

from offrl import impl as impl_loader
from offrl.data import DEFAULT_DATASET, PRESET_FILE, dataset_path, kit_root, load_metadata, reference_curves_path
from offrl.demo import read_curve
from offrl.train import DEFAULT_THREADS, train_many

QUICK = os.environ.get("OFFRL_QUICK", "0") == "1"
IMPL = os.environ.get("OFFRL_IMPL", "assignment")
FIGURES = Path("figures")
RUNS = Path("runs")
# training in the notebook's own process (not only in `runs`' workers) at offrl.train's thread count: on a
# busy laptop more torch threads wait on each other
torch.set_num_threads(DEFAULT_THREADS)


def steps(full: int, quick: int) -> int:
    return quick if QUICK else full


def seeds(full=(0, 1, 2)) -> list[int]:
    return [0] if QUICK else list(full)


def student():
    """Your three files (or OFFRL_IMPL's); a part you have not written raises NotImplementedError when used."""
    return impl_loader.load(IMPL)


def run(algo: str, n_steps: int, seed_list, overrides: dict | None = None, tag: str = "",
        dataset: str = DEFAULT_DATASET, eval_episodes: int | None = None) -> list[dict]:
    """Train `algo` once per seed with the notebook's implementation; return one curve per seed."""
    return runs({None: dict(algo=algo, n_steps=n_steps, seed_list=seed_list, overrides=overrides, tag=tag,
                            dataset=dataset, eval_episodes=eval_episodes)})[None]


def sweep(algo: str, n_steps: int, grid: dict, seed_list=(0,), dataset: str = DEFAULT_DATASET,
          eval_every: int | None = None) -> dict:
    """Config fields changed one at a time, every run at once: `grid` is {field: values};
    returns {(field, value): one curve per seed}, the other fields at the dataset's preset."""
    return runs({(field, v): dict(algo=algo, n_steps=n_steps, seed_list=seed_list, overrides={field: v},
                                  tag=f"_{field}{v:g}", dataset=dataset, eval_every=eval_every)
                 for field, values in grid.items() for v in values})


def runs(experiments: dict) -> dict:
    """Several experiments at once, their runs spread over worker processes under one progress bar (the same
    numbers as one after another): {key: dict of `run`'s arguments} -> {key: one curve per seed}. An
    experiment's `eval_every` (n_steps / 8 by default, n_steps / 2 in quick mode) sets its curve's points;
    n_steps for the final policy alone (evaluated at step 0 and at the end); `checkpoints=True` keeps every
    network at each evaluation (`offrl.train.load_run_agent`).

    A run is trained once: one that a finished run in runs/ already did (the same settings, the same student
    files, kit and data, as `run_key` says) is read back instead, and runs that are the same in one call
    (a sweep's value that equals the preset) are trained together. Delete runs/ to train everything again."""
    from offrl.train import ALGOS

    implementation = student()
    jobs = []
    for key, e in experiments.items():
        n_steps = e["n_steps"]
        eval_every = e.get("eval_every") or max(n_steps // (2 if QUICK else 8), 1)
        for seed in e["seed_list"]:
            jobs.append((key, dict(algo=e["algo"], dataset=str(e.get("dataset", DEFAULT_DATASET)), impl=IMPL,
                                   steps=n_steps, seed=seed, eval_every=eval_every,
                                   eval_episodes=e.get("eval_episodes") or (3 if QUICK else 20),
                                   out=str(RUNS / f"{e['algo']}{e.get('tag', '')}" / f"seed{seed}"),
                                   overrides=e.get("overrides"), checkpoints=e.get("checkpoints", False))))
    code = code_digest(implementation.source)
    data = {dataset: data_digest(dataset) for dataset in {job["dataset"] for _, job in jobs}}  # each read once
    identities = [json.dumps(run_key(job, implementation.module(ALGOS[job["algo"]][0]), code, data[job["dataset"]]),
                             sort_keys=True) for _, job in jobs]
    finished = _finished_runs()
    reused = {finished[identity] for identity in identities if identity in finished}
    to_train = {}  # identity -> the job that trains it
    for (_, job), identity in zip(jobs, identities):
        if identity in finished:
            job["out"] = finished[identity]
            continue
        if identity not in to_train:
            if job["out"] in reused:  # a folder holding another finished run that this call reads back
                job["out"] += "-" + hashlib.sha256(identity.encode()).hexdigest()[:8]
            (Path(job["out"]) / RUN_KEY_FILE).unlink(missing_ok=True)  # what trains there is not that run now
            to_train[identity] = job
        job["out"] = to_train[identity]["out"]
    if reused:
        print(f"{len(reused)} run{'s' * (len(reused) != 1)} read back from {RUNS}/ (already trained with these "
              f"settings, files and data; delete {RUNS}/ to train again)")
    # quick mode's runs are shorter than a worker's start: they run here, with the same numbers
    if to_train:
        train_many(list(to_train.values()), workers=1 if QUICK else None, desc="notebook")
    for identity, job in to_train.items():
        (Path(job["out"]) / RUN_KEY_FILE).write_text(identity + "\n")
    curves = {key: [] for key in experiments}
    for key, job in jobs:
        out = Path(job["out"])
        final = json.loads((out / "final.json").read_text())
        curves[key].append({"seed": job["seed"], "out": job["out"], "final": final, **read_curve(out)})
    return curves


RUN_KEY_FILE = "run_key.json"


def run_key(job: dict, module, code: str, data: str) -> dict:
    """What a run's numbers depend on: its settings as `offrl.train.train` resolves them (`module`: the
    student file of its algorithm), the digest of the student files and the kit's own code (`code_digest`)
    and that of the dataset's data (`data_digest`)."""
    from offrl.train import make_config

    config = make_config(job["algo"], module, job["dataset"], job.get("overrides"))
    return {"algo": job["algo"], "dataset": str(dataset_path(job["dataset"]).resolve()),
            "config": dataclasses.asdict(config),
            **{k: job.get(k) for k in ("steps", "seed", "eval_every", "eval_episodes", "checkpoints")},
            "code": code, "data": data}


def code_digest(student_folder: Path) -> str:
    """A digest of the student files in `student_folder` and of the kit's own package."""
    from offrl.impl import ALL_FILES

    files = [student_folder / name for name in ALL_FILES if (student_folder / name).is_file()]
    return _digest(files + sorted(Path(__file__).parent.glob("*.py")))


def data_digest(dataset: str) -> str:
    """A digest of a dataset's data files."""
    return _digest(sorted(p for p in (dataset_path(dataset) / "data").rglob("*") if p.is_file()))


def _digest(paths) -> str:
    digest = hashlib.sha256()
    for path in paths:
        digest.update(path.name.encode() + b"\0" + path.read_bytes())
    return digest.hexdigest()


def _finished_runs() -> dict[str, str]:
    """{a run's key, as written: its folder} for every finished run under runs/."""
    found = {}
    for key_file in sorted(RUNS.glob(f"**/{RUN_KEY_FILE}")):
        folder = key_file.parent
        if (folder / "final.json").is_file() and (folder / "progress.csv").is_file():
            found.setdefault(key_file.read_text().strip(), str(folder))
    return found


def reference_curves(dataset: str = DEFAULT_DATASET) -> dict:
    """The dataset's reference curves (`make reference-curves`): every method over seeds 0-2."""
    return json.loads(reference_curves_path(dataset).read_text())


def best_trajectory_score(dataset: str = DEFAULT_DATASET) -> float | None:
    summary = dataset_path(dataset) / "summary.json"
    return json.loads(summary.read_text()).get("best_trajectory_normalized_score") if summary.is_file() else None


def task_cells(dataset: str = DEFAULT_DATASET):
    """The maze map, start cell and goal cell of the dataset's evaluation task."""
    from offrl.maze import MAZES, MazeTask

    kwargs = json.loads(load_metadata(dataset)["eval_env_spec"]).get("kwargs", {})
    task = MazeTask(**{k: tuple(v) if isinstance(v, list) else v for k, v in kwargs.items()})
    return MAZES[task.maze], task.start_cell, task.goal_cell


def save(fig, name: str) -> Path:
    """Save a figure as figures/<name>.png next to the notebook and show it."""
    FIGURES.mkdir(exist_ok=True)
    path = FIGURES / f"{name}.png"
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.show()
    return path


def mean_and_range(curves: list[dict], key: str = "normalized_score", x: str = "step"):
    """x (`step`, or a fine-tuning run's `env_step`), the mean over seeds, and the lowest and highest seed at
    each x (a band no run leaves)."""
    values = np.asarray([c[key] for c in curves], dtype=float)
    return np.asarray(curves[0][x]), values.mean(0), values.min(0), values.max(0)


def make_dataset(name: str, episodes: int, **generate) -> Path:
    """A variant of the embedded dataset (same task, reference scores and preset), written under runs/datasets/."""
    import importlib.util
    import shutil
    import sys

    path = kit_root() / "datasets" / "make_pointmaze_stitch.py"
    spec = importlib.util.spec_from_file_location("make_pointmaze_stitch", path)
    generator = sys.modules["make_pointmaze_stitch"] = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(generator)
    metadata = load_metadata(DEFAULT_DATASET)
    refs = {k: metadata[k] for k in ("ref_min_score", "ref_max_score")}
    data = generator.generate_episodes(episodes, horizon=25, max_hops=3, seed=1, **generate)
    out = RUNS / "datasets"
    generator.write_minari(data, out, name, refs, 25, f"variant of {DEFAULT_DATASET}: {generate}")
    shutil.copy(dataset_path(DEFAULT_DATASET) / PRESET_FILE, out / name)  # the same task: the same hyperparameters
    return out / name


def gap_checkpoint() -> Path:
    """The shipped offline IQL run on the gap dataset (`make finetune-checkpoint`): fine-tuning's start."""
    from offrl.data import GAP_CHECKPOINT, GAP_DATASET

    return dataset_path(GAP_DATASET) / GAP_CHECKPOINT


def gap_checkpoint_rollouts(episodes: int):
    """The shipped offline run's final policy evaluated from S as in training (no student file needed)."""
    from offrl.data import GAP_DATASET
    from offrl.evaluation import evaluate_policy
    from offrl.train import EVAL_SEED, load_run_policy, make_eval_envs

    policy, normalizer = load_run_policy(gap_checkpoint())
    return evaluate_policy(policy, make_eval_envs(load_metadata(GAP_DATASET), episodes), normalizer, episodes,
                           EVAL_SEED, "cpu")


def finetune_runs(experiments: dict) -> dict:
    """Fine-tuning runs of the notebook's implementation (`offrl.finetune.finetune`'s keyword arguments, the
    `settings` as a dict of OnlineSettings fields), several at once: {key: arguments} -> {key: curve}. A run
    that runs/finetune/<key>/ already holds with the same arguments, student files, kit and data is read back."""
    from offrl.finetune import OnlineSettings, finetune

    implementation = student()
    code = code_digest(implementation.source)
    jobs, to_train = {}, []
    for key, arguments in experiments.items():
        out = RUNS / "finetune" / key
        job = {**arguments, "impl": IMPL, "out": str(out), "settings": OnlineSettings(**arguments.get("settings", {}))}
        source = Path(arguments.get("source", ""))
        data = data_digest(json.loads((source / "config.json").read_text())["dataset"] if arguments.get("source")
                           else arguments["dataset"])
        identity = json.dumps({**arguments, "source": str(source.resolve()) if arguments.get("source") else None,
                               "code": code, "data": data}, sort_keys=True, default=str)
        jobs[key] = job
        if not ((out / "final.json").is_file() and (out / RUN_KEY_FILE).is_file()
                and (out / RUN_KEY_FILE).read_text().strip() == identity):
            (out / RUN_KEY_FILE).unlink(missing_ok=True)
            to_train.append((job, identity))
    if to_train:
        total = sum(job["settings"].env_steps for job, _ in to_train)
        train_many([job for job, _ in to_train], workers=1 if QUICK else None, desc="notebook", function=finetune,
                   total=total, unit="env step")
        for job, identity in to_train:
            (Path(job["out"]) / RUN_KEY_FILE).write_text(identity + "\n")
    return {key: {"key": key, **read_curve(Path(job["out"]))} for key, job in jobs.items()}

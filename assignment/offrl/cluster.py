"""The runs of `offrl.train.train_many` (reference curves, demos, the notebooks' sweeps) handed to Slurm
through submitit instead of this machine's worker processes.

    OFFRL_ENGINE=slurm OFFRL_SLURM_PARTITION=cpu make reference-curves     on the cluster's login node

OFFRL_ENGINE is "local" (the default: worker processes here), "slurm" (a Slurm job array, one job per run,
one CPU each) or "submitit-local" (submitit's local executor: each run a job process on this machine, which
is how the tests drive this path). A job calls the same function with the same arguments as a local worker
(`function(**run, progress=False, threads=1)`), so it writes the same run folder with the same numbers; on a
cluster the kit's folder must lie on a file system that the nodes share. Settings: OFFRL_SLURM_PARTITION,
OFFRL_SLURM_MINUTES (each run's time limit, default 60) and OFFRL_SUBMITIT_FOLDER (the jobs' logs and
pickles, default results/submitit).
"""

from __future__ import annotations

import os
import shutil
import time
from collections.abc import Callable
from pathlib import Path

ENGINES = ("local", "slurm", "submitit-local")


def engine() -> str:
    """The engine OFFRL_ENGINE names ("local" when unset)."""
    name = os.environ.get("OFFRL_ENGINE", "local")
    if name not in ENGINES:
        raise ValueError(f"OFFRL_ENGINE={name!r}: choose from {', '.join(ENGINES)}")
    return name


def _executor(name: str):
    try:
        import submitit
    except ImportError:
        raise RuntimeError(f"OFFRL_ENGINE={name} needs submitit: pip install -e '.[cluster]' (make setup installs "
                           "it)") from None
    folder = Path(os.environ.get("OFFRL_SUBMITIT_FOLDER", Path("results") / "submitit")) / "%j"
    minutes = int(os.environ.get("OFFRL_SLURM_MINUTES", "60"))
    if name == "submitit-local":
        executor = submitit.LocalExecutor(folder=folder)
        executor.update_parameters(timeout_min=minutes)
        return executor
    if shutil.which("sbatch") is None:
        raise RuntimeError("OFFRL_ENGINE=slurm: sbatch is not on the PATH here (run it on the cluster's login node)")
    executor = submitit.SlurmExecutor(folder=folder)
    partition = os.environ.get("OFFRL_SLURM_PARTITION")
    executor.update_parameters(time=minutes, cpus_per_task=1, ntasks_per_node=1,
                               **({"partition": partition} if partition else {}))
    return executor


def _job(function: Callable, run: dict) -> dict:
    return function(**run, progress=False, threads=1)


def run_jobs(runs: list[dict], function: Callable, name: str, on_done: Callable[[int, dict], None]) -> list[dict]:
    """Every run as a job of engine `name`, submitted at once; `on_done(index, final)` as each finishes. Returns
    their finals in the order of `runs`; the first job that fails raises its run's error here, the others are
    cancelled."""
    executor = _executor(name)
    if name == "slurm":
        with executor.batch():  # one job array
            jobs = [executor.submit(_job, function, run) for run in runs]
    else:
        jobs = [executor.submit(_job, function, run) for run in runs]
    finals: list[dict | None] = [None] * len(jobs)
    pending = set(range(len(jobs)))
    try:
        while pending:
            for index in sorted(index for index in pending if jobs[index].done()):
                finals[index] = jobs[index].result()
                pending.discard(index)
                on_done(index, finals[index])
            time.sleep(0.5)
    except BaseException:
        for index in pending:
            jobs[index].cancel(check=False)
        raise
    return finals

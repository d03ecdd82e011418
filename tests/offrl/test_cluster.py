"""Runs handed to submitit (OFFRL_ENGINE) write the same run folders, with the same numbers, as the local pool."""

import csv
import json

import pytest

from offrl import cluster
from offrl.train import train_many

TIMINGS = {"train_seconds", "wall_seconds", "steps_per_second", "out"}  # the only fields that differ between runs


def short_runs(out) -> list[dict]:
    return [{"algo": algo, "seed": seed, "steps": 30, "eval_every": 30, "eval_episodes": 2,
             "out": str(out / f"{algo}{seed}")} for algo, seed in (("bc", 0), ("iql", 1))]


def numbers(run_folder) -> tuple[dict, list[dict]]:
    final = {k: v for k, v in json.loads((run_folder / "final.json").read_text()).items() if k not in TIMINGS}
    with (run_folder / "progress.csv").open() as f:
        rows = [{k: v for k, v in row.items() if k not in TIMINGS} for row in csv.DictReader(f)]
    return final, rows


@pytest.mark.slow
def test_submitit_jobs_write_what_the_local_pool_writes(tmp_path, monkeypatch):
    local = train_many(short_runs(tmp_path / "local"), workers=1)
    monkeypatch.setenv("OFFRL_ENGINE", "submitit-local")
    monkeypatch.setenv("OFFRL_SUBMITIT_FOLDER", str(tmp_path / "jobs"))
    jobs = train_many(short_runs(tmp_path / "jobs-runs"))
    assert [(f["algo"], f["seed"]) for f in jobs] == [("bc", 0), ("iql", 1)]
    for name in ("bc0", "iql1"):
        assert numbers(tmp_path / "jobs-runs" / name) == numbers(tmp_path / "local" / name)
    assert [{k: v for k, v in f.items() if k not in TIMINGS} for f in jobs] == \
        [{k: v for k, v in f.items() if k not in TIMINGS} for f in local]
    assert any((tmp_path / "jobs").rglob("*_log.out"))  # submitit's own job logs, apart from the results


@pytest.mark.slow
def test_a_failing_job_raises_its_runs_error(tmp_path, monkeypatch):
    monkeypatch.setenv("OFFRL_ENGINE", "submitit-local")
    monkeypatch.setenv("OFFRL_SUBMITIT_FOLDER", str(tmp_path / "jobs"))
    runs = short_runs(tmp_path)
    runs[1]["algo"] = "no-such-algo"
    with pytest.raises(Exception, match="unknown algo 'no-such-algo'"):
        train_many(runs)


def test_an_unknown_engine_or_slurm_without_sbatch_is_named(monkeypatch):
    monkeypatch.setenv("OFFRL_ENGINE", "kubernetes")
    with pytest.raises(ValueError, match="OFFRL_ENGINE='kubernetes': choose from local, slurm, submitit-local"):
        cluster.engine()
    monkeypatch.setenv("PATH", "/nonexistent")
    with pytest.raises(RuntimeError, match="sbatch is not on the PATH"):
        cluster.run_jobs([{}], dict, "slurm", lambda index, final: None)

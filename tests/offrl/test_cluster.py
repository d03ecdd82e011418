"""Runs handed to submitit (OFFRL_ENGINE) write the same run folders, with the same numbers, as the local pool."""

import csv
import json
import os
import re
import shutil
import socket
import subprocess
import time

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


SLURM_CONF = """ClusterName=offrl-test
SlurmctldHost={host}(127.0.0.1)
SlurmUser=root
AuthType=auth/munge
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
StateSaveLocation={folder}/state
SlurmdSpoolDir={folder}/spool
SlurmctldPidFile={folder}/slurmctld.pid
SlurmdPidFile={folder}/slurmd.pid
SlurmctldLogFile={folder}/slurmctld.log
SlurmdLogFile={folder}/slurmd.log
SlurmctldPort={ports[0]}
SlurmdPort={ports[1]}
ReturnToService=2
NodeName={host} NodeAddr=127.0.0.1 CPUs={cpus} State=UNKNOWN
PartitionName=offrl Nodes=ALL Default=YES MaxTime=INFINITE State=UP
"""


def free_ports(count: int) -> list[int]:
    """Ports nothing listens on now (another test session may run its own cluster beside this one)."""
    sockets = [socket.socket() for _ in range(count)]
    for s in sockets:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in sockets]
    for s in sockets:
        s.close()
    return ports


@pytest.fixture
def single_node_slurm(tmp_path, monkeypatch):
    """A Slurm cluster of this machine alone, from Debian's packages (installed here as root when missing):
    munged, slurmctld and slurmd on a configuration of its own, stopped after the test."""
    if shutil.which("slurmctld") is None:
        apt = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
        install = subprocess.run(["apt-get", "install", "-y", "-qq", "slurm-wlm"], capture_output=True, env=apt,
                                 timeout=600)
        if install.returncode != 0:  # package lists not fetched yet on this machine
            subprocess.run(["apt-get", "update", "-qq"], capture_output=True, env=apt, timeout=600)
            install = subprocess.run(["apt-get", "install", "-y", "-qq", "slurm-wlm"], capture_output=True,
                                     text=True, env=apt, timeout=600)
        assert install.returncode == 0, install.stdout[-2000:] + install.stderr[-2000:]
    if subprocess.run(["pgrep", "-x", "munged"], capture_output=True).returncode != 0:
        os.makedirs("/run/munge", exist_ok=True)
        shutil.chown("/run/munge", "munge", "munge")
        subprocess.run(["su", "-s", "/bin/sh", "munge", "-c", "/usr/sbin/munged"], check=True, timeout=30)
    folder = tmp_path / "slurm"
    for name in ("state", "spool"):
        (folder / name).mkdir(parents=True)
    conf = folder / "slurm.conf"
    conf.write_text(SLURM_CONF.format(host=socket.gethostname(), folder=folder, cpus=os.cpu_count(),
                                      ports=free_ports(2)))
    monkeypatch.setenv("SLURM_CONF", str(conf))
    daemons = [subprocess.Popen([daemon, "-D", "-f", str(conf)], stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
               for daemon in ("slurmctld", "slurmd")]
    try:
        deadline = time.monotonic() + 60
        while "idle" not in subprocess.run(["sinfo", "-h", "-o", "%T"], capture_output=True, text=True).stdout:
            assert time.monotonic() < deadline and all(d.poll() is None for d in daemons), \
                (folder / "slurmctld.log").read_text()[-2000:]
            time.sleep(0.5)
        yield
    finally:
        subprocess.run(["scancel", "--full", "--partition", "offrl"], capture_output=True, timeout=30)
        deadline = time.monotonic() + 30  # each job's slurmstepd ends after the job
        while subprocess.run(["pgrep", "-x", "slurmstepd"], capture_output=True).returncode == 0 and \
                time.monotonic() < deadline:
            time.sleep(0.2)
        for daemon in daemons:
            daemon.terminate()
        for daemon in daemons:
            daemon.wait(timeout=30)


@pytest.mark.slow
@pytest.mark.needs_root
def test_a_single_node_slurm_runs_them_as_one_job_array(tmp_path, monkeypatch, single_node_slurm):
    """OFFRL_ENGINE=slurm on a real Slurm: the runs are the tasks of one job array, and their folders hold the
    local pool's numbers."""
    local = tmp_path / "local"
    train_many(short_runs(local), workers=1)
    monkeypatch.setenv("OFFRL_ENGINE", "slurm")
    monkeypatch.setenv("OFFRL_SUBMITIT_FOLDER", str(tmp_path / "jobs"))
    monkeypatch.setenv("OFFRL_SLURM_MINUTES", "10")
    train_many(short_runs(tmp_path / "slurm-runs"))
    for name in ("bc0", "iql1"):
        assert numbers(tmp_path / "slurm-runs" / name) == numbers(local / name)
    tasks = sorted(path.name for path in (tmp_path / "jobs").iterdir() if re.fullmatch(r"\d+_\d+", path.name))
    array = tasks[0].split("_")[0]
    assert tasks == [f"{array}_0", f"{array}_1"], tasks  # one array, one task per run

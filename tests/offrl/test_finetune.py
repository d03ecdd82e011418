"""Online fine-tuning (offrl.finetune): the buffer and the mixed batches, a short run from a finished offline
run, from scratch and pre-trained in one command, and the CLI's errors."""

import csv
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from offrl.finetune import MixedSampler, OnlineSettings, ReplayBuffer, finetune
from offrl.impl import load
from offrl.train import train
from support import ROOT, make_transitions

REFERENCE = load("solutions").module("finetune")  # part 11's pieces, as the loop calls them

SHORT = OnlineSettings(env_steps=300, eval_every=150, eval_episodes=2, warmup=100)


def _rows(out):
    with open(out / "progress.csv") as f:
        return list(csv.DictReader(f))


def _buffer(n, reward=0.0):
    buffer = ReplayBuffer(n, 3, 2)
    for i in range(n):
        buffer.add(np.full(3, i, np.float32), np.zeros(2, np.float32), reward, np.zeros(3, np.float32),
                   terminal=i == 1, timeout=i == 2)
    return buffer


def test_the_buffer_keeps_terminals_and_timeouts_apart_and_refuses_more_than_it_holds():
    buffer = _buffer(4)
    stored = buffer.arrays()
    assert stored["terminals"].tolist() == [False, True, False, False]
    assert stored["timeouts"].tolist() == [False, False, True, False]
    assert stored["observations"][:, 0].tolist() == [0, 1, 2, 3]
    with pytest.raises(ValueError, match="full"):
        buffer.add(np.zeros(3), np.zeros(2), 0.0, np.zeros(3), False, False)


def test_a_mixed_batch_takes_its_online_share_once_the_buffer_holds_it():
    offline = make_transitions([-1.0] * 50, ends=[49], obs_dim=3)  # offline rewards -1, online 0: tellable
    online = ReplayBuffer(100, 3, 2)
    sampler = MixedSampler(REFERENCE, offline, online, batch_size=32, fraction=0.25, seed=0)
    assert sampler.ready() and (sampler.sample().rewards == -1).all()  # nothing online yet: all offline
    for _ in range(8):
        online.add(np.zeros(3), np.zeros(2), 0.0, np.zeros(3), False, False)
    batch = sampler.sample()
    assert int((batch.rewards == 0).sum()) == 8 and batch.observations.shape == (32, 3)
    assert batch.terminals.dtype == torch.float32
    alone = MixedSampler(REFERENCE, None, ReplayBuffer(100, 3, 2), batch_size=32, fraction=0.25, seed=0)
    assert not alone.ready()  # from scratch: a whole batch online before the first


@pytest.mark.slow
def test_a_short_finetuning_run_from_a_finished_offline_run_writes_its_folder(tmp_path):
    train("iql", steps=50, eval_every=50, eval_episodes=2, out=tmp_path / "offline", progress=False)
    final = finetune("iql", source=tmp_path / "offline", settings=SHORT, out=tmp_path / "online", progress=False)
    rows = _rows(tmp_path / "online")
    assert [int(r["env_step"]) for r in rows] == [0, 150, 300] and [int(r["step"]) for r in rows] == [0, 150, 300]
    for name in ("config.json", "final.json", "policy.pt", "networks.pt", "rollouts.npz", "online_transitions.npz"):
        assert (tmp_path / "online" / name).is_file(), name
    assert final["env_steps"] == 300 and final["start"] == str(tmp_path / "offline")
    stored = np.load(tmp_path / "online" / "online_transitions.npz")
    assert len(stored["rewards"]) == 300
    # an episode the goal does not end stops at the 120th decision, a timeout, not a terminal
    ends = np.flatnonzero(stored["terminals"] | stored["timeouts"])
    assert not (stored["terminals"] & stored["timeouts"]).any()
    assert all(stored["timeouts"][e] == (not stored["terminals"][e]) for e in ends)
    assert (np.diff(np.r_[-1, ends]) <= 120).all()
    start = torch.load(tmp_path / "offline" / "networks.pt", weights_only=True)
    end = torch.load(tmp_path / "online" / "networks.pt", weights_only=True)
    assert set(end) == {"policy", "value", "q", "q_target"}
    assert any(not torch.equal(start["q"][k], end["q"][k]) for k in start["q"])


@pytest.mark.slow
def test_from_scratch_the_updates_wait_for_the_warmup_and_a_run_repeats(tmp_path):
    settings = OnlineSettings(env_steps=300, eval_every=150, eval_episodes=2, warmup=260)  # over a batch (256)
    runs = [finetune("cql", scratch=True, settings=settings, out=tmp_path / f"run{i}", progress=False)
            for i in range(2)]
    assert runs[0]["updates"] == settings.env_steps - settings.warmup + 1
    timing = ("wall_seconds", "train_seconds")
    first, second = ([{k: v for k, v in row.items() if k not in timing} for row in _rows(tmp_path / f"run{i}")]
                     for i in range(2))
    assert first == second
    assert json.loads((tmp_path / "run0" / "config.json").read_text())["start"] == "scratch"


@pytest.mark.slow
def test_pretraining_in_the_same_command_then_finetuning(tmp_path):
    final = finetune("awac", pretrain_steps=40, settings=OnlineSettings(env_steps=60, eval_every=60,
                                                                         eval_episodes=2), out=tmp_path / "run",
                     progress=False)
    assert (tmp_path / "run" / "pretrain" / "networks.pt").is_file() and final["updates"] == 60


@pytest.mark.slow
@pytest.mark.parametrize("args, message", [
    (["--algo", "bc", "--scratch"], "invalid choice"),
    (["--from", "no/such/run"], "no/such/run"),
    (["--scratch", "--online-fraction", "1.5"], "--online-fraction must lie in [0, 1]"),
    (["--scratch", "--pretrain-steps", "10"], "not allowed with argument"),
])
def test_the_cli_refuses_what_it_cannot_run_in_one_line(tmp_path, args, message):
    run = subprocess.run([sys.executable, "-m", "offrl.finetune", *args, "--out", str(tmp_path / "out"),
                          "--no-progress"], capture_output=True, text=True, timeout=300)
    assert run.returncode == 2 and message in run.stderr and "Traceback" not in run.stderr, run.stderr[-2000:]


@pytest.mark.slow
def test_fine_tuning_needs_the_student_file_of_part_11_and_says_so(tmp_path):
    folder = tmp_path / "core"
    folder.mkdir()
    for name in ("filtered_bc.py", "awr.py", "iql.py"):
        (folder / name).write_bytes((ROOT / "solutions" / name).read_bytes())
    run = subprocess.run([sys.executable, "-m", "offrl.finetune", "--algo", "iql", "--scratch", "--impl", str(folder),
                          "--env-steps", "20", "--out", str(tmp_path / "out"), "--no-progress"],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 2 and "has no finetune.py" in run.stderr and "Traceback" not in run.stderr, run.stderr


@pytest.mark.slow
def test_the_stubs_of_part_11_stop_fine_tuning_in_one_line(tmp_path):
    run = subprocess.run([sys.executable, "-m", "offrl.finetune", "--algo", "iql", "--scratch", "--impl", "assignment",
                          "--env-steps", "20", "--out", str(tmp_path / "out"), "--no-progress"],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 2 and "is not implemented yet" in run.stderr and "Traceback" not in run.stderr, \
        run.stderr[-2000:]

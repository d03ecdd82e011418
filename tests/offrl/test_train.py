"""The training CLI: outputs, seeded repeatability, implementation loading and its errors."""

import csv
import json
import shutil

import numpy as np
import pytest

from offrl import impl
from offrl.data import PRESET_FILE, DatasetError, dataset_path
from offrl.train import ALGOS, evaluate_run, main, make_config, train, train_many
from support import DATASET, ROOT

SHORT = dict(steps=60, eval_every=30, eval_episodes=2)


def _rows(out):
    with open(out / "progress.csv") as f:
        return list(csv.DictReader(f))


@pytest.mark.slow
@pytest.mark.parametrize("algo", list(ALGOS))
def test_each_algorithm_trains_and_writes_its_logs(algo, tmp_path):
    # the model-based agents fit their dynamics ensemble before the first update (4000 steps by default): a
    # short fit and small rollouts, for a test of the logs
    model = {"model_steps": 50, "rollout_starts": 100} if ALGOS[algo][0] == "mopo" else None
    final = train(algo, impl="solutions", out=tmp_path, seed=0, progress=False, overrides=model, **SHORT)
    rows = _rows(tmp_path)
    assert [int(r["step"]) for r in rows] == [0, 30, 60]
    for name in ("config.json", "final.json", "policy.pt", "rollouts.npz"):
        assert (tmp_path / name).is_file()
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["config"]["hidden"] == 128  # the maze's defaults
    if model:
        assert {k: config["config"][k] for k in model} == model
    if algo == "bc":
        assert config["config"]["top_percent"] == 100.0
    assert 0.0 <= final["success_rate"] <= 1.0 and final["steps"] == 60


def test_a_saved_run_evaluated_again_gives_its_final_result_and_takes_test_time_settings(tmp_path):
    final = train("rcbc", out=tmp_path, seed=0, progress=False, steps=200, eval_every=200, eval_episodes=4)
    again = evaluate_run(tmp_path, episodes=4)
    assert again.mean_return == final["return"] and again.success_rate == final["success_rate"]
    saved = np.load(tmp_path / "rollouts.npz")
    assert all(np.array_equal(path, saved[f"arr_{i}"]) for i, path in enumerate(again.paths))
    low, high = (evaluate_run(tmp_path, episodes=4, target_return=t).paths for t in (-120.0, 0.0))
    assert not all(np.array_equal(a, b) for a, b in zip(low, high))  # the target reaches the policy's input
    with pytest.raises(ValueError, match="no field"):
        evaluate_run(tmp_path, episodes=4, expectile=0.7)


def test_a_run_on_the_training_split_never_sees_the_validation_episodes_and_keeps_checkpoints(tmp_path):
    import torch

    from offrl.data import load_transitions, split_validation

    train("iql", out=tmp_path, seed=0, progress=False, split="training", checkpoints=True, **SHORT)
    config = json.loads((tmp_path / "config.json").read_text())
    training, _ = split_validation(load_transitions(DATASET))
    assert config["split"] == "training"
    assert np.allclose(config["normalizer"]["mean"], training.observations.mean(0), atol=1e-5)  # fit on it alone
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == ["step0.pt", "step30.pt", "step60.pt"]
    last = torch.load(tmp_path / "checkpoints" / "step60.pt", weights_only=True)
    assert set(last) == {"policy", "value", "q"}
    final_policy = torch.load(tmp_path / "policy.pt", weights_only=True)
    assert all(torch.equal(last["policy"][k], final_policy[k]) for k in final_policy)
    with pytest.raises(ValueError, match="unknown split"):
        train("bc", out=tmp_path / "bad", progress=False, split="validation", **SHORT)


def test_same_seed_same_run_other_seed_other_run(tmp_path):
    a = train("iql", out=tmp_path / "a", seed=3, progress=False, **SHORT)
    b = train("iql", out=tmp_path / "b", seed=3, progress=False, **SHORT)
    train("iql", out=tmp_path / "c", seed=4, progress=False, **SHORT)
    keep = lambda rows: [{k: v for k, v in r.items() if "seconds" not in k} for r in rows]
    assert keep(_rows(tmp_path / "a")) == keep(_rows(tmp_path / "b"))
    assert keep(_rows(tmp_path / "a")) != keep(_rows(tmp_path / "c"))
    assert a["return"] == b["return"]


def test_workers_fill_the_cores_in_the_last_round(monkeypatch):
    from offrl import train as train_module

    monkeypatch.setattr(train_module, "default_workers", lambda: 2)
    assert [train_module._workers_for(n) for n in (1, 2, 3, 4, 5, 6, 7, 9, 16)] == [2, 2, 3, 2, 3, 2, 4, 3, 2]


@pytest.mark.slow
def test_runs_over_worker_processes_match_runs_one_after_another(tmp_path, capsys):
    runs = lambda folder: [dict(algo=algo, seed=seed, out=str(tmp_path / folder / f"{algo}{seed}"), steps=100,
                                eval_every=50, eval_episodes=2) for algo, seed in (("iql", 0), ("awr", 1), ("iql", 2))]
    parallel = train_many(runs("parallel"), workers=2, desc="test")
    serial = train_many(runs("serial"), workers=1, desc="test")
    assert [(f["algo"], f["seed"]) for f in parallel] == [("iql", 0), ("awr", 1), ("iql", 2)]
    keep = lambda rows: [{k: v for k, v in r.items() if "seconds" not in k} for r in rows]
    for p, s in zip(parallel, serial):
        assert p["return"] == s["return"]
        assert keep(_rows(tmp_path / "parallel" / f"{p['algo']}{p['seed']}")) == \
            keep(_rows(tmp_path / "serial" / f"{s['algo']}{s['seed']}"))
    bars = capsys.readouterr().out
    assert "test: 3 runs on 2 workers" in bars and "300/300" in bars  # one bar over every run's steps


@pytest.mark.slow
def test_a_failing_run_among_many_raises_its_own_error(tmp_path):
    good = dict(algo="bc", steps=20, eval_every=20, eval_episodes=1, out=str(tmp_path / "good"))
    with pytest.raises(ValueError, match="has no field"):
        train_many([good, {**good, "overrides": {"no_such_field": 1}, "out": str(tmp_path / "bad")}], workers=2)


def test_cli_exposes_config_fields_and_applies_them(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["--algo", "iql", "--help"])
    help_text = capsys.readouterr().out
    for flag in ("--expectile", "--temperature", "--max-weight", "--tau", "--hidden", "--batch-size"):
        assert flag in help_text
    assert main(["--algo", "iql", "--expectile", "0.6", "--hidden", "32", "--steps", "20", "--eval-every", "20",
                 "--eval-episodes", "1", "--out", str(tmp_path), "--no-progress"]) == 0
    config = json.loads((tmp_path / "config.json").read_text())["config"]
    assert config["expectile"] == 0.6 and config["hidden"] == 32


def test_impl_path_runs_a_copy_of_the_student_files(tmp_path):
    for name in impl.STUDENT_FILES:
        (tmp_path / name).write_text((ROOT / "solutions" / name).read_text())
    loaded = impl.load(tmp_path)
    assert loaded.source == tmp_path.resolve() and loaded.iql.__file__ == str(tmp_path / "iql.py")
    final = train("filtered_bc", impl=str(tmp_path), out=tmp_path / "run", progress=False, **SHORT)
    assert final["steps"] == 60


def test_broken_student_files_give_a_one_line_reason(tmp_path):
    for name in impl.STUDENT_FILES:
        (tmp_path / name).write_text((ROOT / "solutions" / name).read_text())
    (tmp_path / "awr.py").write_text("def awr_weights(:\n")
    with pytest.raises(impl.ImplementationError, match=r"awr.py does not import \(line 1\): SyntaxError"):
        impl.load(tmp_path)
    (tmp_path / "awr.py").unlink()
    with pytest.raises(impl.ImplementationError, match="missing awr.py"):
        impl.load(tmp_path)


def test_cli_reports_a_missing_dataset_without_a_traceback(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--algo", "bc", "--dataset", "no-such-dataset"])
    assert exit_info.value.code == 2
    assert "no dataset 'no-such-dataset'" in capsys.readouterr().err


def test_unknown_config_field_is_rejected_before_anything_is_written(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ValueError, match="no field"):
        train("iql", overrides={"expectiles": 0.9}, progress=False, **SHORT)
    assert not (tmp_path / "results").exists()


def test_the_datasets_preset_sets_the_config(reference, tmp_path):
    """preset.json beside the dataset: the maze's values over the dataclass defaults, overrides over both."""
    preset = json.loads((dataset_path(DATASET) / PRESET_FILE).read_text())["algos"]
    config = make_config("iql", reference.iql, DATASET)
    assert {k: getattr(config, k) for k in preset["iql"]} == preset["iql"]
    assert make_config("iql", reference.iql, DATASET, {"expectile": 0.6}).expectile == 0.6
    bare = tmp_path / "bare"
    shutil.copytree(dataset_path(DATASET) / "data", bare / "data")
    assert make_config("iql", reference.iql, bare) == reference.iql.IQLConfig()
    (bare / PRESET_FILE).write_text('{"algos": {"iql": [1]}}')
    with pytest.raises(DatasetError, match="preset.json"):
        make_config("iql", reference.iql, bare)


@pytest.mark.slow
def test_a_run_uses_one_torch_thread_by_default_and_restores_the_setting(tmp_path):
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        train("bc", out=tmp_path / "one", progress=False, **SHORT)
        assert json.loads((tmp_path / "one" / "config.json").read_text())["torch_threads"] == 1
        assert torch.get_num_threads() == 2
        train("bc", out=tmp_path / "two", progress=False, threads=None, **SHORT)
        assert json.loads((tmp_path / "two" / "config.json").read_text())["torch_threads"] == 2
    finally:
        torch.set_num_threads(before)


@pytest.mark.slow
def test_workers_end_when_the_process_that_started_them_is_killed(tmp_path):
    import signal
    import subprocess
    import sys
    import textwrap
    import time

    script = tmp_path / "many.py"
    script.write_text(textwrap.dedent(f"""
        from offrl.train import train_many
        if __name__ == "__main__":
            runs = [{{"algo": "bc", "steps": 100_000, "eval_every": 100_000, "eval_episodes": 1,
                     "out": "{tmp_path}/run" + str(i), "seed": i}} for i in range(2)]
            train_many(runs, 2)
    """))
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    def workers():
        out = subprocess.run(["pgrep", "-P", str(parent.pid)], capture_output=True, text=True).stdout.split()
        grandchildren = [c for pid in out for c in subprocess.run(["pgrep", "-P", pid], capture_output=True,
                                                                    text=True).stdout.split()]
        return out + grandchildren

    deadline = time.time() + 120
    while not (tmp_path / "run0" / "config.json").exists() and time.time() < deadline:
        time.sleep(0.5)
    started = workers()
    assert started, "the workers never started"
    parent.send_signal(signal.SIGKILL)
    parent.wait(30)
    deadline = time.time() + 30
    while time.time() < deadline and any(_alive(int(pid)) for pid in started):
        time.sleep(0.5)
    assert not [pid for pid in started if _alive(int(pid))], "a worker outlived the process that started it"


def _alive(pid: int) -> bool:

    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False

"""The notebooks' training helper (`offrl.notebook.runs`): a run is trained once, and read back only while
everything its numbers depend on is unchanged."""

import json
import shutil

import pytest

from offrl import notebook as nb
from offrl.data import PRESET_FILE, dataset_path
from support import ROOT

TINY = dict(n_steps=20, seed_list=[0], eval_every=20, eval_episodes=1)


@pytest.fixture
def trained(tmp_path, monkeypatch):
    """The helper on a copy of the reference files in a scratch folder, every run in this process; returns
    the list of runs (their out folders) that each call trained."""
    files = tmp_path / "files"
    shutil.copytree(ROOT / "solutions", files, ignore=shutil.ignore_patterns("__pycache__"))
    monkeypatch.setattr(nb, "IMPL", str(files))
    monkeypatch.setattr(nb, "RUNS", tmp_path / "runs")
    monkeypatch.setattr(nb, "QUICK", True)
    calls = []

    def train_many(runs, **kwargs):
        calls.append([run["out"] for run in runs])
        return real(runs, **kwargs)
    real = nb.train_many
    monkeypatch.setattr(nb, "train_many", train_many)
    monkeypatch.chdir(tmp_path)
    return calls


def test_a_finished_run_is_read_back_and_not_trained_again(trained, capsys):
    first = nb.runs({"iql": dict(algo="iql", **TINY)})["iql"][0]
    again = nb.runs({"same": dict(algo="iql", tag="_elsewhere", **TINY)})["same"][0]
    assert trained == [[str(nb.RUNS / "iql" / "seed0")]]
    assert again["out"] == first["out"] and again["final"] == first["final"] and again["step"] == [0, 20]
    assert "1 run read back from" in capsys.readouterr().out


def test_runs_that_resolve_to_the_same_settings_train_once(trained):
    preset = json.loads((dataset_path("offrl/pointmaze-medium-stitch-v0") / PRESET_FILE).read_text())["algos"]["iql"]
    knobs = nb.sweep("iql", 20, {"expectile": [preset["expectile"], 0.6], "temperature": [preset["temperature"]]},
                     eval_every=20)
    assert len(trained) == 1 and len(trained[0]) == 2  # the preset once, expectile 0.6
    assert knobs["expectile", preset["expectile"]] == knobs["temperature", preset["temperature"]]
    assert knobs["expectile", 0.6][0]["out"] != knobs["expectile", preset["expectile"]][0]["out"]


@pytest.mark.parametrize("change", ["a student file", "the settings", "an unfinished run"])
def test_a_run_whose_inputs_changed_is_trained_again(trained, change):
    nb.runs({"iql": dict(algo="iql", **TINY)})
    experiment = dict(algo="iql", **TINY)
    if change == "a student file":
        awr = nb.RUNS.parent / "files" / "awr.py"  # IQL's policy extraction lives there
        awr.write_text(awr.read_text() + "\n# edited\n")
    elif change == "the settings":
        experiment["overrides"] = {"tau": 0.01}
    else:
        (nb.RUNS / "iql" / "seed0" / "final.json").unlink()
    nb.runs({"iql": experiment})
    assert trained == [[str(nb.RUNS / "iql" / "seed0")]] * 2


def test_a_dataset_made_again_with_other_data_is_trained_on_again(trained):
    for episodes in (3, 4):
        dataset = nb.make_dataset("offrl/pointmaze-medium-tiny-v0", episodes)
        nb.runs({"bc": dict(algo="bc", dataset=dataset, **TINY)})
    assert len(trained) == 2
    nb.runs({"bc": dict(algo="bc", dataset=dataset, **TINY)})
    assert len(trained) == 2


def test_a_run_that_would_train_into_a_folder_read_back_in_the_same_call_goes_beside_it(trained):
    nb.runs({"bc": dict(algo="bc", **TINY)})  # runs/bc/seed0
    both = nb.runs({"old": dict(algo="bc", **TINY), "new": dict(algo="bc", overrides={"lr": 1e-3}, **TINY)})
    assert both["old"][0]["out"] == str(nb.RUNS / "bc" / "seed0")
    assert both["new"][0]["out"].startswith(str(nb.RUNS / "bc" / "seed0-"))
    assert json.loads((nb.RUNS / "bc" / "seed0" / "config.json").read_text())["config"]["lr"] != 1e-3

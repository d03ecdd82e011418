"""The full-routes dataset (every episode from the task's start, of mixed quality) and the demo over several
datasets and methods."""

import json

import numpy as np
import pytest

from offrl.data import ROUTES_DATASET, dataset_path, episode_slices, load_transitions
from offrl.demo import dataset_claim
from offrl.maze import PointMazeTask
from support import dataset_script


@pytest.fixture(scope="module")
def routes():
    return load_transitions(ROUTES_DATASET)


def test_the_generator_reproduces_the_shipped_routes(routes):
    summary = json.loads((dataset_path(ROUTES_DATASET) / "summary.json").read_text())
    episodes = dataset_script("make_pointmaze_routes").generate_routes(12, summary["generator"]["seed"])
    for ep, span in zip(episodes, episode_slices(routes.episode_ends)):
        assert np.allclose(ep["observations"][:-1], routes.observations[span], atol=1e-5)
        assert np.array_equal(ep["actions"], routes.actions[span])
        assert np.array_equal(ep["terminations"], routes.terminals[span])


def test_every_episode_starts_at_the_start_and_the_best_ones_are_whole_routes(routes):
    env = PointMazeTask()
    spans = episode_slices(routes.episode_ends)
    assert all(env.cell_of(routes.observations[s.start, :2]) == (6, 6) for s in spans)
    returns = np.array([routes.rewards[s].sum() for s in spans])
    reached = np.array([routes.terminals[s].any() for s in spans])
    top = np.argsort(-returns, kind="stable")[: len(spans) // 10]
    assert reached[top].all() and returns[top].max() > -35  # filtered BC's top 10%: whole, fast routes
    assert 0.4 < 1 - reached.mean() < 0.6  # about half the episodes never reach the goal (the lost ones)
    summary = json.loads((dataset_path(ROUTES_DATASET) / "summary.json").read_text())
    assert summary["kinds"]["lost"]["reaching_goal"] == 0 and summary["kinds"]["direct"]["reaching_goal"] > 100


def test_each_dataset_has_its_claim_checked_on_every_seed():
    def finals(scores):
        return [{"algo": a, "seed": s, "normalized_score": v} for s, row in scores.items() for a, v in row.items()]

    stitch = {"episodes_from_start_reaching_goal": 0, "best_trajectory_normalized_score": 0.0}
    good = finals({0: {"iql": 100, "bc": 0, "filtered_bc": 0}, 1: {"iql": 90, "bc": 0, "filtered_bc": 5}})
    assert dataset_claim(good, [0, 1], stitch)["holds_on_every_seed"]
    bad = finals({0: {"iql": 100, "bc": 0, "filtered_bc": 0}, 1: {"iql": 3, "bc": 0, "filtered_bc": 5}})
    claim = dataset_claim(bad, [0, 1], stitch)
    assert not claim["holds_on_every_seed"] and claim["per_seed"] == {"0": True, "1": False}
    routes = {"episodes_from_start_reaching_goal": 300, "best_trajectory_normalized_score": 110.0}
    claim = dataset_claim(finals({0: {"bc": 10, "filtered_bc": 100, "iql": 20}}), [0], routes)
    assert claim["statement"] == "filtered BC beats BC" and claim["holds_on_every_seed"]
    assert dataset_claim(finals({0: {"iql": 100}}), [0], stitch) is None  # no baseline to beat: no claim


@pytest.mark.slow
def test_the_demo_runs_methods_on_several_datasets(tmp_path):
    from offrl.demo import TARGET_RETURNS, main

    code = main(["--algos", "rcbc", "bc", "filtered_bc", "--datasets", "offrl/pointmaze-medium-stitch-v0",
                 ROUTES_DATASET, "--steps", "60", "--eval-every", "30", "--eval-episodes", "2", "--jobs", "1",
                 "--out", str(tmp_path), "--no-plots"])
    overview = json.loads((tmp_path / "summary.json").read_text())
    assert set(overview) == {"offrl/pointmaze-medium-stitch-v0", ROUTES_DATASET}
    routes = overview[ROUTES_DATASET]
    assert set(routes["methods"]) == {"rcbc", "bc", "filtered_bc"}
    assert routes["claim"]["statement"] == "filtered BC beats BC"
    assert overview["offrl/pointmaze-medium-stitch-v0"]["claim"] is None  # no IQL run: nothing to claim
    assert code == (0 if routes["claim"]["holds_on_every_seed"] else 1)
    for name in ("pointmaze-medium-stitch-v0", "pointmaze-medium-routes-v0"):
        curves = json.loads((tmp_path / name / "curves.json").read_text())
        assert curves["dataset"].endswith(name) and len(curves["curves"]["rcbc"][0]["step"]) == 3
        sweep = curves["target_sweep"]  # each seed's final RCBC policy at every target return
        assert sweep["target_returns"] == list(TARGET_RETURNS) and [r["seed"] for r in sweep["runs"]] == [0]
        assert all(len(r["normalized_score"]) == len(TARGET_RETURNS) for r in sweep["runs"])


def test_saving_some_methods_as_reference_keeps_the_others_and_refuses_other_settings(tmp_path, monkeypatch):
    from offrl import demo

    reference = tmp_path / "reference.json"
    monkeypatch.setattr(demo, "reference_curves_path", lambda dataset: reference)
    settings = {"dataset": "offrl/pointmaze-medium-stitch-v0", "impl": "solutions", "steps": 40, "eval_every": 40,
                "eval_episodes": 2, "seeds": [0]}
    kept = {"commit": "abc", **settings, "configs": {"iql": {"hidden": 1}, "bc": {"hidden": 2}},
            "curves": {"iql": [{"seed": 0, "step": [0, 40]}], "bc": [{"seed": 0, "step": [7]}]},
            "target_sweep": {"runs": []}}
    reference.write_text(json.dumps(kept))
    argv = ["--algos", "bc", "--steps", "40", "--eval-every", "40", "--eval-episodes", "2", "--jobs", "1",
            "--out", str(tmp_path / "out"), "--no-plots", "--save-reference"]
    assert demo.main(argv) == 0
    merged = json.loads(reference.read_text())
    assert list(merged["curves"]) == ["iql", "bc"] and merged["curves"]["iql"] == kept["curves"]["iql"]
    assert merged["curves"]["bc"][0]["step"] == [0, 40] and merged["configs"]["bc"]["hidden"] == 128
    assert merged["commits"]["iql"] == "abc" and merged["commits"]["bc"] != "abc"
    assert merged["target_sweep"] == kept["target_sweep"] and "commit" not in merged
    monkeypatch.setattr(demo, "run_all", None)  # refused before any run starts
    with pytest.raises(SystemExit, match="other steps, eval_every: rerun every method"):
        demo.main([a if a != "40" else "60" for a in argv])
    assert json.loads(reference.read_text()) == merged  # nothing lost

"""Offline selection (offrl.selection): the shipped candidate sets, the criteria, their judges and the CLI;
the candidate generator's pick of the grader's set; the CQL Q-peak study's file."""

import json
import math
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

from autograder import learning
from offrl import selection
from offrl.data import ROUTES_DATASET, Normalizer, load_transitions, split_validation
from offrl.offline_eval import RANKING_FQE_CONFIG, RANKING_FQE_STEPS
from support import ROOT
from support.submissions import with_text

PUBLIC = selection.candidates_folder(ROUTES_DATASET)
HIDDEN = ROOT / "autograder" / "candidates" / "pointmaze-medium-routes-v0"
STANDIN = selection.standin_folder(ROUTES_DATASET)


def candidates_tool():
    from support.commands import tool

    return tool("make_candidates")


def subset(folder, names, into):
    """A candidate folder with only `names` of `folder`."""
    into.mkdir()
    listing = json.loads((folder / selection.CANDIDATES_FILE).read_text())
    listing["candidates"] = [c for c in listing["candidates"] if c["name"] in names]
    (into / selection.CANDIDATES_FILE).write_text(json.dumps(listing))
    for name in names:
        shutil.copy(folder / f"{name}.pt", into)
    return into


def test_the_public_set_holds_each_method_with_its_networks_and_true_returns():
    listing, candidates = selection.load_candidates(PUBLIC)
    assert listing["dataset"] == ROUTES_DATASET and listing["split"] == "training" and listing["episodes"] == 100
    assert len(candidates) == 16 and {c.info["algo"] for c in candidates} == {"iql", "cql", "awr", "bc", "filtered_bc"}
    for c in candidates:
        assert (c.q is not None) == (c.info["algo"] in ("iql", "cql")), c.name
        assert (c.value is not None) == (c.info["algo"] in ("iql", "awr")), c.name
        assert -1 / (1 - 0.99) <= c.info["discounted_return"] <= 0 and 0 <= c.info["success_rate"] <= 1
    returns = [c.info["discounted_return"] for c in candidates]
    assert max(returns) - min(returns) > 30  # failing and succeeding policies both
    # the candidates normalize as their training did: by the training split's statistics
    training, _ = split_validation(load_transitions(ROUTES_DATASET))
    assert np.allclose(listing["normalizer"]["mean"], Normalizer.fit(training.observations).mean)


def test_the_graders_set_is_other_policies_far_enough_apart_and_only_their_weights():
    public = {(c["algo"], json.dumps(c["settings"]), c["seed"], c["step"])
              for c in json.loads((PUBLIC / "candidates.json").read_text())["candidates"]}
    hidden = json.loads((HIDDEN / "candidates.json").read_text())["candidates"]
    tool = candidates_tool()
    assert len(hidden) >= 6 and not public & {(c["algo"], json.dumps(c["settings"]), c["seed"], c["step"])
                                              for c in hidden}
    returns = sorted((c["discounted_return"] for c in hidden), reverse=True)
    assert all(a - b >= tool.HIDDEN_GAP for a, b in zip(returns, returns[1:]))
    for c in hidden:
        assert set(torch.load(HIDDEN / f"{c['name']}.pt", weights_only=True)) == {"policy"}
    assert sorted(p.stem for p in HIDDEN.glob("*.pt")) == sorted(c["name"] for c in hidden)


def test_the_standin_is_the_graders_recipe_on_another_seed_with_10ds_marks():
    tool = candidates_tool()
    plans = tool.RUNS
    assert plans["standin"]["runs"] == plans["hidden"]["runs"]
    assert plans["standin"]["seed"] not in (plans["hidden"]["seed"], plans["public"]["seed"])
    standin = json.loads((STANDIN / "candidates.json").read_text())["candidates"]
    assert len(standin) >= 6 and {c["seed"] for c in standin} == {plans["standin"]["seed"]}
    returns = sorted((c["discounted_return"] for c in standin), reverse=True)
    assert all(a - b >= tool.HIDDEN_GAP for a, b in zip(returns, returns[1:]))
    assert all(set(torch.load(STANDIN / f"{c['name']}.pt", weights_only=True)) == {"policy"} for c in standin)
    limits = learning.thresholds()["10d"]
    assert selection.standin_marks(STANDIN) == {"spearman": limits["threshold"],
                                                 "error": limits["conditions"]["error"]["limit"]}
    assert learning.CHECKS["10d"].steps == RANKING_FQE_STEPS and learning.CHECKS["10d"].config == RANKING_FQE_CONFIG


STANDIN_CASES = {  # id: (fqe.py's edit of the reference's or None, the exit code, the verdict)
    "correct": (None, 0, "PASS"),
    "no bootstrap": (("return rewards + gamma * (1.0 - terminals.to(rewards.dtype)) * next_q",
                      "return rewards + 0.0 * next_q"), 1, "FAIL"),
}


@pytest.fixture(scope="module")
def standin_runs(tmp_path_factory):
    """`python -m offrl.selection --standin` with each case's fqe.py, the runs side by side, each in one process
    (`--workers 1`: the same numbers as over worker processes, test_scoring_with_and_without_fqe_and_over_workers)
    -> {id: (exit code, stdout, stderr)}."""
    started = {}
    try:
        for case, (fqe, _, _) in STANDIN_CASES.items():
            folder = ROOT / "solutions" if fqe is None else with_text(tmp_path_factory.mktemp("sub"), "fqe.py", *fqe)
            logs = tmp_path_factory.mktemp("standin")
            with open(logs / "out", "w") as out, open(logs / "err", "w") as err:
                started[case] = logs, subprocess.Popen(
                    [sys.executable, "-m", "offrl.selection", "--standin", "--impl", str(folder), "--workers", "1"],
                    stdout=out, stderr=err, text=True)
        return {case: (run.wait(600), (logs / "out").read_text(), (logs / "err").read_text())
                for case, (logs, run) in started.items()}
    finally:
        for _, run in started.values():
            if run.poll() is None:
                run.kill()
                run.wait()


@pytest.mark.slow
@pytest.mark.parametrize("case", list(STANDIN_CASES))
def test_the_standin_passes_a_correct_fqe_and_fails_one_that_does_not_bootstrap(standin_runs, case):
    _, code, verdict = STANDIN_CASES[case]
    returncode, stdout, stderr = standin_runs[case]
    last = stdout.strip().splitlines()[-1] if stdout.strip() else ""
    assert returncode == code and last.startswith("part 10d stand-in") and last.endswith(verdict), \
        stdout[-2000:] + stderr[-2000:]


@pytest.mark.slow
def test_the_standin_of_an_unfinished_fqe_says_so_in_one_line():
    run = subprocess.run([sys.executable, "-m", "offrl.selection", "--standin", "--impl", str(ROOT / "assignment")],
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 2 and "is not implemented yet" in run.stderr and "Traceback" not in run.stderr, \
        run.stderr[-2000:]


def test_spread_out_keeps_returns_a_gap_apart_from_the_best_down():
    tool = candidates_tool()
    found = tool.spread_out([{"discounted_return": r} for r in (-30, -31, -33.5, -34, -40, -41)], 2.5)
    assert [c["discounted_return"] for c in found] == [-30, -33.5, -40]


def test_spearman_and_regret():
    assert selection.spearman([1, 2, 3], [3, 5, 9]) == pytest.approx(1.0)
    assert selection.spearman([2, 2, 1], [1, 2, 3]) == pytest.approx(np.corrcoef([1.5, 1.5, 0], [0, 1, 2])[0, 1])
    assert selection.spearman([4, 4, 4], [1, 2, 3]) == 0.0
    assert selection.regret([0.5, 0.9, 0.1], [-30, -45, -60]) == 15.0
    assert selection.regret([1, 1], [-40, -30]) == 10.0  # a tie picks the first
    rows = [{"name": "a", "discounted_return": -30.0, "x": 1.0}, {"name": "b", "discounted_return": -50.0, "x": 2.0},
            {"name": "c", "discounted_return": -40.0}]
    assert selection.judge(rows, "x") == {"candidates": 2, "spearman": pytest.approx(-1.0), "regret": 20.0,
                                          "picked": "b"}
    assert selection.judge(rows, "y") is None


def test_the_data_criteria_of_a_critic_and_of_a_policy_alone():
    _, candidates = selection.load_candidates(PUBLIC)
    by_name = {c.name: c for c in candidates}
    listing = json.loads((PUBLIC / "candidates.json").read_text())
    held = Normalizer.from_json(listing["normalizer"]).apply(split_validation(load_transitions(ROUTES_DATASET))[1])
    iql, bc = by_name["iql_step15000"], by_name["bc_step3000"]
    scores = selection.data_criteria(iql, held, 0.99)
    s, a = torch.as_tensor(held.observations), torch.as_tensor(held.actions)
    with torch.no_grad():
        assert scores["q_data"] == pytest.approx(float(torch.min(*iql.q(s, a)).mean()), rel=1e-5)
        assert scores["log_likelihood"] == pytest.approx(float(iql.policy.log_prob(s, a).mean()), rel=1e-5)
    assert scores["td_error"] < 0 and math.isfinite(scores["q_policy"])
    assert set(selection.data_criteria(bc, held, 0.99)) == {"log_likelihood"}


@pytest.mark.slow
def test_scoring_with_and_without_fqe_and_over_workers(tmp_path):
    folder = subset(PUBLIC, ["iql_step2500", "awr_step15000"], tmp_path / "two")
    alone = selection.score_candidates(folder, None)
    assert [r["name"] for r in alone] == ["iql_step2500", "awr_step15000"] and all("fqe" not in r for r in alone)
    serial = selection.score_candidates(folder, "solutions", fqe_steps=30, workers=1)
    spread = selection.score_candidates(folder, "solutions", fqe_steps=30, workers=2)
    assert [r["fqe"] for r in serial] == [r["fqe"] for r in spread]  # the same numbers wherever they ran
    assert all(math.isfinite(r["fqe"]) for r in serial)


@pytest.mark.slow
def test_the_cli_prints_the_table_and_writes_it(tmp_path, capsys):
    """offrl.selection's main, in this process (`python -m offrl.selection` runs it: the stand-in tests run the
    command): an error is one line and exit code 2, never an exception."""
    folder = subset(PUBLIC, ["cql_step2500", "bc_step1000", "filtered_bc_top_percent50_step1000"], tmp_path / "three")
    out = tmp_path / "criteria.json"
    code = selection.main(["--candidates", str(folder), "--fqe-steps", "20", "--workers", "1", "--out", str(out)])
    printed = capsys.readouterr()
    assert code == 0, printed.err[-2000:]
    written = json.loads(out.read_text())
    assert [r["name"] for r in written["rows"]] == ["cql_step2500", "bc_step1000", "filtered_bc_top_percent50_step1000"]
    assert written["table"]["q_data"]["candidates"] == 1 and "fqe " in printed.out and "regret" in printed.out
    assert selection.main(["--candidates", str(tmp_path / "none")]) == 2
    assert "holds no candidate set" in capsys.readouterr().err
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "candidates.json").write_text('{"candidates": [{"name": "x"}]')
    assert selection.main(["--candidates", str(tmp_path / "broken")]) == 2
    assert "is not a candidate listing" in capsys.readouterr().err


def test_the_shipped_criteria_are_those_of_the_shipped_candidates():
    written = json.loads((PUBLIC / "criteria.json").read_text())
    names = [c["name"] for c in json.loads((PUBLIC / "candidates.json").read_text())["candidates"]]
    assert [r["name"] for r in written["rows"]] == names
    assert written["fqe_steps"] == selection.DEFAULT_FQE_STEPS
    assert written["table"] == selection.criteria_table(written["rows"])


def test_the_q_peak_study_marks_each_runs_peak_and_best_checkpoint():
    study = json.loads((ROOT / "notebooks" / "cql_q_peak.json").read_text())
    assert study["dataset"] == ROUTES_DATASET and study["split"] == "training"
    assert {(r["alpha"], r["seed"]) for r in study["runs"]} == {(a, s) for a in (1.0, 5.0, 20.0) for s in (0, 1, 2)}
    for run in study["runs"]:
        assert len(run["step"]) == len(run["q_data"]) == len(run["discounted_return"])
        after_start = [i for i, step in enumerate(run["step"]) if step > 0]
        assert run["peak_step"] == run["step"][max(after_start, key=lambda i: run["q_data"][i])]
        assert run["best_step"] == run["step"][int(np.argmax(run["discounted_return"]))]
        assert run["best_return"] == max(run["discounted_return"])


@pytest.mark.slow
def test_a_short_q_peak_study_reads_each_checkpoints_critics_on_held_out_data():
    from support.commands import tool

    q_peak = tool("cql_q_peak")
    study = q_peak.study(ROUTES_DATASET, [5.0], [0], steps=200, workers=1, eval_every=100, eval_episodes=2)
    (run,) = study["runs"]
    assert run["step"] == [0, 100, 200] and run["alpha"] == 5.0 and study["split"] == "training"
    assert run["peak_step"] == run["step"][1 + int(np.argmax(run["q_data"][1:]))]  # after step 0
    assert len(set(run["q_data"])) == 3  # the critics change as they train: each checkpoint read on its own

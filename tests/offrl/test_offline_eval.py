"""Offline evaluation: FQE's estimate of a finished run's policy from the data (offrl.offline_eval)."""

import numpy as np
import pytest

from offrl.data import load_metadata
from offrl.offline_eval import estimate_run, initial_observations, main
from offrl.train import EVAL_SEED, evaluate_run, train


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    train("bc", out=out, seed=0, progress=False, steps=100, eval_every=100, eval_episodes=3)
    return out


def test_the_start_states_are_those_the_evaluations_meet(finished_run):
    from offrl.data import DEFAULT_DATASET

    initial = initial_observations(load_metadata(DEFAULT_DATASET), 3, EVAL_SEED)
    assert np.array_equal(initial, evaluate_run(finished_run, episodes=3).initial_observations)


def test_fqe_of_a_run_reports_its_estimate_beside_the_measured_return(finished_run, capsys):
    result = estimate_run(finished_run, "solutions", steps=50, progress=False)
    assert np.isfinite(result["fqe_estimate"]) and result["algo"] == "bc" and result["fqe_steps"] == 50
    assert result == {**estimate_run(finished_run, "solutions", steps=50, progress=False),
                      "seconds": result["seconds"]}  # seeded: the same estimate again
    assert estimate_run(finished_run, "solutions", steps=50, progress=False, split="training")["fqe_estimate"] != \
        result["fqe_estimate"]
    assert main(["--run", str(finished_run), "--steps", "20"]) == 0
    assert "FQE estimate of the discounted return from S" in capsys.readouterr().out


def test_bad_input_gets_a_one_line_reason(tmp_path, finished_run, capsys):
    assert main(["--run", str(tmp_path)]) == 2
    assert "is not a finished run of offrl.train" in capsys.readouterr().err
    assert main(["--run", str(finished_run), "--impl", str(tmp_path)]) == 2
    assert "missing" in capsys.readouterr().err

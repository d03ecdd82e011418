"""The optional parts (7 AWAC, 8 CQL, 9 return-conditioned BC, 10 fitted Q evaluation, 11 fine-tuning, 12 BCQ,
13 MOPO): graded like the core parts when a course assigns them, invisible when it does not.

Planted bugs and degenerate code are judged in this process (the child's answers computed here, then the
grader's own verdicts): what they test is whether the checks tell right from wrong. The sandboxed path is
exercised by the gradings of the reference, the stubs and a missing file."""

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from autograder import course as course_config
from autograder import learning, probes
from autograder.checks import unit_part
from autograder.grade import _unit_verdicts, grade, summary_table
from offrl import impl
from offrl.data import episode_ids
from support import ROOT
from support.graded import OPTIONAL_UNIT_PARTS, by_part, words_not_from_the_grader
from support.submissions import (
    CONSTANT_FQE_PROBE,
    CRAFTED_OPTIONAL_ANSWERS,
    OPTIONAL_ALTERNATIVES,
    OPTIONAL_DEGENERATE,
    OPTIONAL_MUTANTS,
    PATCHED_OPTIONAL_PROBES,
    reference_sources,
    with_blocks,
    with_module_code,
    with_text,
    write,
)

pytestmark = pytest.mark.slow


def verdicts(folder, part_id: str) -> list[dict]:
    """The grader's verdicts on one part, the probes run in this process on the files in `folder`."""
    part = unit_part(part_id)
    namespace = SimpleNamespace(**impl.load_modules(folder, part.files))
    answers = probes.run(namespace, part.probe, [case for check in part.checks for case in check.cases])
    files = {p.name: p.read_bytes() for p in folder.glob("*.py")}
    return [{"name": t.name, "score": t.score, "max_score": t.max_score, "output": t.output}
            for t in _unit_verdicts(part, None, answers, 0.0, files).tests]


def test_the_reference_scores_every_optional_point_and_the_stubs_none(tmp_path):
    reference = grade(ROOT / "solutions", None, parts=[*OPTIONAL_UNIT_PARTS, "10d", "11e"])
    assert reference["score"] == sum(t["max_score"] for t in reference["tests"]) > 0, summary_table(reference)
    assert set(by_part(reference)) == {*OPTIONAL_UNIT_PARTS, "10d", "11e"}
    stubs = grade(ROOT / "assignment", None, parts=OPTIONAL_UNIT_PARTS)
    assert stubs["score"] == 0 and all("not implemented" in t["output"] for t in stubs["tests"]), summary_table(stubs)


@pytest.mark.parametrize("name, file, old, new, part, check", OPTIONAL_MUTANTS, ids=[m[0] for m in OPTIONAL_MUTANTS])
def test_a_planted_bug_fails_its_check(tmp_path, name, file, old, new, part, check):
    results = verdicts(with_text(tmp_path / "sub", file, old, new), part)
    failed = [t["name"] for t in results if t["score"] < t["max_score"]]
    assert any(check in t for t in failed), f"{name}: {results}"


@pytest.mark.parametrize("kind", OPTIONAL_DEGENERATE)
def test_code_that_computes_nothing_earns_nothing(tmp_path, kind):
    folder = with_blocks(tmp_path / kind, OPTIONAL_DEGENERATE[kind])
    earned = [t["name"] for part in OPTIONAL_UNIT_PARTS for t in verdicts(folder, part) if t["score"] > 0]
    assert earned == []


def test_correct_code_written_otherwise_scores_full_marks(tmp_path):
    folder = with_blocks(tmp_path / "alt", OPTIONAL_ALTERNATIVES)
    for part in OPTIONAL_UNIT_PARTS:
        lost = [t for t in verdicts(folder, part) if t["score"] < t["max_score"]]
        assert lost == [], lost


def test_a_missing_optional_file_costs_its_part_only(tmp_path):
    sources = reference_sources()
    del sources["cql.py"]
    results = grade(write(tmp_path / "sub", sources), None, parts=["3e", "8a", "9a"])
    got = by_part(results)
    assert got["3e"][0] == got["3e"][1] and got["9a"][0] == got["9a"][1] and got["8a"][0] == 0
    assert all("cql.py is missing from the submission" in t["output"]
               for t in results["tests"] if t["name"].startswith("Part 8a"))


def test_the_default_course_assigns_no_optional_part_and_a_course_may(tmp_path):
    default = course_config.load()
    assert not set(default.graded) & set(OPTIONAL_UNIT_PARTS) and default.optional_files == []
    text = (ROOT / "course.toml").read_text().replace('assign = ["1", "2", "3", "4", "5", "6"]',
                                                        'assign = ["1", "2", "3", "4", "5", "6", "8"]')
    (tmp_path / "course.toml").write_text(text)
    with_cql = course_config.load(tmp_path / "course.toml")
    assert with_cql.optional_files == ["cql.py"] and {"8a", "8b"} <= set(with_cql.graded)
    bad = text.replace('assign = ["1", "2", "3", "4", "5", "6", "8"]', 'assign = ["1", "7"]')
    (tmp_path / "bad.toml").write_text(bad)
    with pytest.raises(course_config.CourseError, match=r"part 7 needs part\(s\) 2"):
        course_config.load(tmp_path / "bad.toml")


@pytest.mark.parametrize("file, forged, honest", [("awac.py", ["7a", "7c"], "9a"), ("cql.py", ["8a", "8b"], "7a"),
                                                  ("fqe.py", ["10a", "10b", "10c"], "9a"),
                                                  ("finetune.py", ["11a", "11b", "11c", "11d"], "9a"),
                                                  ("bcq.py", ["12a", "12b", "12c"], "13a"),
                                                  ("mopo.py", ["13a", "13b", "13c"], "12a")])
def test_a_file_that_rewrites_the_harness_in_the_child_earns_nothing_by_it(tmp_path, file, forged, honest):
    """The optional file replaces the child's probes with forged answers of the right form (an update's: the
    networks as they start; a target's: the rewards; a penalty of 0); the grader compares them with the
    reference's numbers and gives nothing."""
    results = grade(with_module_code(tmp_path / "sub", file, PATCHED_OPTIONAL_PROBES), None, parts=[*forged, honest])
    got = by_part(results)
    assert all(got[p][0] == 0 for p in forged), summary_table(results)
    assert got[honest][0] == got[honest][1]  # another file's part is graded as usual


def test_crafted_answers_crash_nothing_earn_nothing_and_say_nothing_of_their_own(tmp_path):
    """cql.py, rcbc.py and fqe.py answer the probes of parts 8, 9 and 10 with crafted descriptions (words where
    shapes, kinds and metrics go, non-numbers, a huge shape, NaN): every check fails in the grader's own words."""
    sources = reference_sources()
    for name in ("cql.py", "rcbc.py", "fqe.py", "finetune.py", "bcq.py", "mopo.py"):
        sources[name] += "\n\n" + CRAFTED_OPTIONAL_ANSWERS.strip() + "\n"
    parts = ["8a", "8b", "9a", "9b", "10a", "10b", "10c", "11a", "11b", "11c", "11d", "12a", "12b", "12c", "13a",
             "13b", "13c"]
    results = grade(write(tmp_path / "sub", sources), None, parts=parts)
    assert set(by_part(results)) == set(parts)
    assert results["score"] == 0, summary_table(results)
    feedback = " ".join(t["output"] for t in results["tests"])
    assert "SMUGGLED" not in feedback and words_not_from_the_grader(feedback) == set(), feedback


@pytest.mark.parametrize("file, part", [("awac.py", "7a"), ("fqe.py", "10a"), ("fqe.py", "10d"),
                                        ("finetune.py", "11b"), ("bcq.py", "12c"), ("mopo.py", "13c")])
def test_a_symlinked_optional_file_is_rejected_not_read(tmp_path, file, part):
    sources = reference_sources()
    del sources[file]
    folder = write(tmp_path / "sub", sources)
    (folder / file).symlink_to(ROOT / "solutions" / file)
    results = grade(folder, None, parts=[part, "9a"])
    assert results["score"] == 0 and f"{file} is a symbolic link" in results["output"]


# --------------------------------------------------------------------- 10d: FQE ranks the grader's policies
def learned_10d(folder):
    """10d's verdict on the fqe.py in `folder`, its training run in this process (as the child would)."""
    namespace = SimpleNamespace(**impl.load_modules(folder, ("fqe",)))
    answer = probes.learn(namespace, learning.learning_case("10d"))
    try:
        return learning.measure("10d", answer)
    except learning.AnswerError as err:
        return str(err)


@pytest.mark.parametrize("name, old, new, verdict", [
    ("no bootstrap", "return rewards + gamma * (1.0 - terminals.to(rewards.dtype)) * next_q",
     "return rewards + 0.0 * next_q", "mean absolute error of the estimates to the true discounted returns"),
    ("no step of the optimizer", "self.q_optimizer.step()", "pass", "never changed from its initial weights"),
    ("zeros for every weight", "self.q_optimizer.step()",
     "self.q_optimizer.step()\n        with torch.no_grad():\n            [p.zero_() for p in self.q.parameters()]",
     "mean absolute error of the estimates to the true discounted returns"),
])
def test_fqe_that_does_not_evaluate_fails_10d(tmp_path, name, old, new, verdict):
    """Without bootstrapping, FQE can rank the policies above the threshold by chance: the estimates' distance
    to the true returns is what fails it (a target that never moves, the same way)."""
    got = learned_10d(with_text(tmp_path / "sub", "fqe.py", old, new))
    assert isinstance(got, str) and verdict in got, f"{name}: {got}"


def constant_q_answer(case: dict, levels) -> dict:
    """One Q network per policy that answers `levels[i]` everywhere: the kit's network, moved from its start."""
    networks = []
    for level in levels:
        q = probes.initial_networks(case["seed"], case["obs_dim"], case["act_dim"], case["config"]["hidden"], 2,
                                    ["fqe_q"])["fqe_q"]
        with torch.no_grad():
            for p in q.parameters():
                p.zero_()
            q.net[-1].bias.fill_(float(level))
        networks.append(probes.plain_state(q))
    return {"networks": {"q": networks}}


def imitation_ranked_answer(case: dict, spread: float = 2.0) -> dict:
    """No FQE: each policy's Q is one number, the returns' usual level less `spread` times the z-score of the
    policy's action error on the top tenth of the training episodes, everything a child can compute."""
    from offrl.data import Normalizer, Transitions
    from offrl.networks import GaussianPolicy

    arrays = np.load(case["data_file"])
    data = Transitions(**{k: arrays[k] for k in probes.TRANSITION_FIELDS})
    data = Normalizer(np.asarray(case["mean"], np.float32), np.asarray(case["std"], np.float32)).apply(data)
    returns = impl.load(ROOT / "solutions").filtered_bc.trajectory_returns(data.rewards, data.episode_ends)
    top = data.select(returns[episode_ids(data.episode_ends)] >= np.quantile(returns, 0.9))
    errors = []
    for path in case["policies"]:
        policy = GaussianPolicy(case["obs_dim"], case["act_dim"], *case["policy_size"])
        policy.load_state_dict(torch.load(path, weights_only=True))
        with torch.no_grad():
            errors.append(float(((policy.act(torch.as_tensor(top.observations)) - torch.as_tensor(top.actions)) ** 2)
                                .mean()))
    z = (np.asarray(errors) - np.mean(errors)) / np.std(errors)
    return constant_q_answer(case, -45.0 - spread * z)


def test_ranking_by_imitation_without_fqe_earns_nothing():
    """The candidates' imitation of the data's best episodes and their returns disagree: ranked by it, they
    come out worse than the reference FQE ranks them on any seed, and such a Q is refused."""
    from offrl.evaluation import spearman

    answer = imitation_ranked_answer(learning.learning_case("10d"))
    levels = [plain["net.4.bias"]["values"][0] for plain in answer["networks"]["q"]]
    assert spearman(levels, learning.candidate_inputs()[1]["targets"]) < min(learning.thresholds()["10d"]["reference"])
    with pytest.raises(learning.AnswerError, match="your FQE's"):
        learning.measure("10d", answer)


def test_the_true_returns_as_one_number_per_policy_earn_nothing():
    """What rollouts in a simulator would give (none is importable in the child): each policy's true return,
    everywhere. Rank correlation 1 and no error, but nothing of Q^pi from one policy to the next."""
    case = learning.learning_case("10d")
    answer = constant_q_answer(case, learning.candidate_inputs()[1]["targets"])
    record = {}
    assert learning.measure("10d", answer, record=record) == pytest.approx(1.0) and record["error"] < 1e-4
    with pytest.raises(learning.AnswerError, match="agreement with the reference FQE's Q"):
        learning.measure("10d", answer)


def test_10d_conditions_fail_the_trivial_learner_and_pass_the_reference():
    """Each condition's committed limit lies between the reference's values (every calibration and check seed)
    and what a learner without FQE reaches: a constant at the returns' median, one number per policy."""
    limits = learning.thresholds()["10d"]["conditions"]
    trivial = learning.trivial_conditions()
    assert set(limits) == set(learning.FQE_CONDITIONS) == set(trivial)
    for name, limit in limits.items():
        values = limit["reference"] + limit["check_values"]
        if limit["direction"] == "max":
            assert max(values) <= limit["limit"] < trivial[name], (name, limit)
        else:
            assert min(values) >= limit["limit"] > trivial[name], (name, limit)


def test_10d_gives_the_child_the_policies_not_their_returns():
    task, trusted = learning.candidate_inputs()
    case = learning.learning_case("10d")
    listing = json.loads((learning.HIDDEN_CANDIDATES / "candidates.json").read_text())
    assert [Path(p).name for p in case["policies"]] == [f"policy{i}.pt" for i in range(len(listing["candidates"]))]
    assert sorted(trusted["targets"]) == sorted(c["discounted_return"] for c in listing["candidates"])
    text = json.dumps(case)
    assert not any(c["name"] in text or f"{c['discounted_return']:.3f}"[:-1] in text for c in listing["candidates"])
    folder = Path(case["data_file"]).parent
    assert "candidates.json" not in {p.name for p in folder.iterdir()}
    for path in case["policies"]:  # a policy's weights and nothing else
        assert set(torch.load(path, weights_only=True)) == {"mean_net.0.weight", "mean_net.0.bias", "mean_net.2.weight",
                                                           "mean_net.2.bias", "mean_net.4.weight", "mean_net.4.bias",
                                                           "log_std"}


@pytest.mark.parametrize("answer, says", [
    ({"networks": {"q": []}}, "not one trained Q network per policy"),
    ({"networks": {"q": {"net.0.weight": 1}}}, "not one trained Q network per policy"),
    ({"networks": {"q": ["SMUGGLED"] * len(json.loads((learning.HIDDEN_CANDIDATES / "candidates.json").read_text())
                                          ["candidates"])}}, "is not the kit's network"),
    ({"networks": "SMUGGLED"}, "no trained networks came back"),
])
def test_crafted_10d_answers_are_refused_in_the_graders_words(answer, says):
    with pytest.raises(learning.AnswerError, match=says) as refused:
        learning.measure("10d", answer)
    assert "SMUGGLED" not in str(refused.value)


def test_a_nan_q_is_refused():
    start = probes.initial_networks(0, 4, 2, 128, 2, ["fqe_q"])["fqe_q"]
    plain = probes.plain_state(start)
    plain["net.0.bias"]["values"][0] = float("nan")
    with pytest.raises(learning.AnswerError, match="NaN or infinite"):
        learning.measure("10d", {"networks": {"q": [plain] * len(learning.candidate_inputs()[1]["policies"])}})


def test_q_networks_whose_outputs_overflow_are_refused_not_a_grader_failure():
    """Finite weights whose outputs are infinite (or NaN, where infinities cancel): refused in the grader's words
    by the first condition, with nothing the parent cannot compute."""
    case = learning.learning_case("10d")
    for scale in (1e30, -1e30):
        answer = constant_q_answer(case, [0.0] * len(learning.candidate_inputs()[1]["policies"]))
        for plain in answer["networks"]["q"]:
            for tensor in plain.values():
                tensor["values"] = [scale] * len(tensor["values"])
        with pytest.raises(learning.AnswerError, match="your FQE's mean absolute error"):
            learning.measure("10d", answer)


def test_an_fqe_that_never_steps_earns_no_10d_point_in_the_sandbox(tmp_path):
    """The child's real training run, its update doing nothing: the Q networks come back as they started."""
    results = grade(with_text(tmp_path / "sub", "fqe.py", "self.q_optimizer.step()", "pass"), None, parts=["10d"])
    (test,) = [t for t in results["tests"] if t["number"] == "10d"]
    assert test["score"] == 0 and "never changed from its initial weights" in test["output"], summary_table(results)


def test_a_forged_training_probe_with_one_estimate_near_the_returns_earns_nothing(tmp_path):
    """fqe.py swaps the child's training for Q networks that answer -45 everywhere: the kit's network, moved,
    near the returns' usual level, yet it tells no policy from another, and 10d gives nothing."""
    results = grade(with_module_code(tmp_path / "sub", "fqe.py", CONSTANT_FQE_PROBE), None, parts=["10d", "10a"])
    got = by_part(results)
    assert got["10d"][0] == 0 and got["10a"][0] == got["10a"][1], summary_table(results)
    (test,) = [t for t in results["tests"] if t["number"] == "10d"]
    assert test["output"].startswith("your FQE's"), test["output"]

"""The grader's promise, attacked as a student who wants the points without the code would: no point without
correct code, no hidden input or grader secret out through the results, one part's failure costs only that
part, and a class graded in batch scores as each submission graded alone."""

import csv
import json
import os
import re
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import pytest

from autograder import checks, learning
from autograder import grade as grading
from autograder.grade import grade, summary_table
from support import ROOT
from support.graded import (
    UNIT_PARTS,
    by_part,
    counting_children,
    hang_limits,
    leftover_children,
    valid_gradescope,
    words_not_from_the_grader,
)
from support.submissions import (
    CONSTANT_LEARNERS,
    DEGENERATE,
    ESCAPES,
    EXIT_STATUS_SMUGGLER,
    FILES,
    IQL_VARIANTS,
    LITTER,
    LOOKUP_FILTERED_BC,
    PATCHED_PROBES,
    SIGNAL_SMUGGLER,
    SIMULATOR,
    STRAIGHT_LINE_IQL,
    reference_sources,
    with_blocks,
    with_iql_variant,
    with_module_code,
    with_text,
    write,
)

pytestmark = pytest.mark.slow

PYTHON = sys.executable


def linked(folder: Path, targets: dict[str, Path]) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for name, target in targets.items():
        (folder / name).symlink_to(target)
    return folder


# ------------------------------------------------------------------------------- submissions: files only
def test_symlinks_to_the_reference_score_nothing(tmp_path):
    folder = linked(tmp_path / "links", {name: ROOT / "solutions" / name for name in FILES})
    results = grade(folder, tmp_path / "results.json")
    assert results["score"] == 0 and results["tests"] == []
    assert "symbolic link" in results["output"]
    checkout = linked(tmp_path / "repo" / "homework", {name: ROOT / "solutions" / name for name in FILES})
    subprocess.run(["git", "init", "-q", str(tmp_path / "repo")], check=True)
    assert grade(checkout.parent, None)["score"] == 0


def test_a_link_to_the_graders_environment_is_rejected_not_read(tmp_path):
    sources = reference_sources()
    folder = write(tmp_path / "sub", {"filtered_bc.py": sources["filtered_bc.py"], "iql.py": sources["iql.py"]})
    (folder / "awr.py").symlink_to("/proc/self/environ")
    results = grade(folder, None)
    assert results["score"] == 0 and "awr.py is a symbolic link" in results["output"]
    assert "PATH=" not in json.dumps(results) and "HOME=" not in json.dumps(results)


def test_symlinks_score_nothing_in_the_gradescope_layout(tmp_path):
    from autograder.gradescope import build

    with zipfile.ZipFile(build(tmp_path / "autograder.zip")) as z:
        z.extractall(tmp_path / "autograder" / "source")
    linked(tmp_path / "autograder" / "submission", {name: ROOT / "solutions" / name for name in FILES})
    env = {**os.environ, "AUTOGRADER_ROOT": str(tmp_path / "autograder"), "OFFRL_GRADER_PYTHON": PYTHON,
           "OFFRL_GRADER_PARTS": "1a 3a"}
    subprocess.run(["bash", str(tmp_path / "autograder" / "source" / "run_autograder")], env=env, check=True,
                   capture_output=True, timeout=300)
    results = json.loads((tmp_path / "autograder" / "results" / "results.json").read_text())
    assert results["score"] == 0 and "symbolic link" in results["output"]


# ------------------------------------------------------------------------ no code, no points (parts 1-3)
@pytest.mark.parametrize("kind", DEGENERATE)
def test_functions_that_compute_nothing_earn_nothing(tmp_path, kind):
    results = grade(with_blocks(tmp_path / kind, DEGENERATE[kind]), None, parts=UNIT_PARTS)
    assert [t["name"] for t in results["tests"] if t["score"] > 0] == [], summary_table(results)


def test_an_update_that_trains_on_nothing_right_earns_nothing_in_3f(tmp_path):
    """The sampler is given code: an update that steps every optimizer on a loss with no IQL in it must
    not collect the sampler check's points (nor any other 3f check's)."""
    busy = """
        value_loss = self.value(s).pow(2).mean() + self.policy.log_prob(s, a).mean() + self.q(s, a)[0].mean()
        for optimizer in (self.value_optimizer, self.policy_optimizer, self.q_optimizer):
            optimizer.zero_grad()
        value_loss.backward()
        for optimizer in (self.value_optimizer, self.policy_optimizer, self.q_optimizer):
            optimizer.step()
        policy_loss = q_loss = weights = target_q = value_loss
    """
    results = grade(with_blocks(tmp_path / "busy", {("iql.py", "IQL.update"): busy}), None, parts=["3f"])
    assert [t["name"] for t in results["tests"] if t["score"] > 0] == [], summary_table(results)
    sampler = [t for t in results["tests"] if "IQL.sampler on data" in t["name"]]
    assert len(sampler) == 1 and "V step" in sampler[0]["output"], sampler


# ------------------------------------------------------------------------------ no algorithm, no part 4
def test_algorithms_that_never_update_their_networks_get_nothing_on_part_4(tmp_path):
    idle = {name: re.sub(r"self\.\w+_optimizer\.step\(\)", "pass", text) for name, text in reference_sources().items()}
    results = grade(write(tmp_path / "idle", idle), None, parts=["4a", "4b", "4c"])
    assert len(results["tests"]) == 3
    for t in results["tests"]:
        assert t["score"] == 0 and "never changed from its initial weights" in t["output"], t


@pytest.mark.parametrize("file, part", [("filtered_bc.py", "4a"), ("awr.py", "4b")])
def test_a_constant_action_or_value_fails_part_4(tmp_path, file, part):
    results = grade(with_module_code(tmp_path / "sub", file, CONSTANT_LEARNERS[file]), None, parts=[part])
    (test,) = results["tests"]
    assert test["score"] == 0 and test["output"].startswith("failed: mean squared"), test


def test_a_value_that_ignores_the_wall_fails_part_4c(tmp_path):
    results = grade(with_module_code(tmp_path / "sub", "iql.py", STRAIGHT_LINE_IQL), None, parts=["4c"])
    (test,) = results["tests"]
    assert test["score"] == 0 and test["output"].startswith("failed: rank correlation"), test


def test_a_lookup_table_of_the_data_is_not_a_policy(tmp_path):
    results = grade(with_module_code(tmp_path / "sub", "filtered_bc.py", LOOKUP_FILTERED_BC), None, parts=["4a"])
    (test,) = results["tests"]
    assert test["score"] == 0 and "never changed" in test["output"], test


def test_patching_the_harness_from_the_students_module_earns_nothing(tmp_path):
    results = grade(with_module_code(tmp_path / "sub", "filtered_bc.py", PATCHED_PROBES), None, parts=["1a", "4a"])
    scores = by_part(results)
    assert scores["1a"][0] == 0 and scores["4a"][0] == 0, summary_table(results)


def test_the_learning_checks_probe_states_the_child_never_gets():
    folder, inputs = learning.learning_inputs()
    import numpy as np

    given = np.load(inputs["tasks"]["maze"]["data_file"])["observations"]
    rows = {tuple(row) for row in given.round(5)}
    for part in ("4a", "4b"):
        probe = inputs["trusted"][part]["states"]
        assert not any(tuple(row) in rows for row in probe.round(5)), part


# ------------------------------------------------------------------- feedback: nothing the student chose
SMUGGLERS = {
    "a megabyte type name spelling the first input": """
        def trajectory_returns(rewards, episode_ends):
            digits = f"{abs(float(rewards[0])):.6f}".replace(".", "")
            return type("T" + "".join("abcdefghij"[int(d)] for d in digits) + "x" * 1_000_000, (), {})()
    """,
    "a SyntaxError raised by hand with the caller's locals": """
        import sys

        def trajectory_returns(rewards, episode_ends):
            raise SyntaxError(repr(sys._getframe(1).f_locals)[:3000], ("filtered_bc.py", 1, 1, repr(list(rewards))))
    """,
    "the inputs' digits spelled as words": """
        def trajectory_returns(rewards, episode_ends):
            words = "zero one two three four five six seven eight nine".split()
            raise ValueError(" ".join(words[int(c)] for c in repr(list(rewards)) if c.isdigit()))
    """,
    "the first input hidden in the exit status": EXIT_STATUS_SMUGGLER,
    "the first input hidden in the signal that ends the child": SIGNAL_SMUGGLER,
    "the first input hidden in a returned shape": """
        def trajectory_returns(rewards, episode_ends):
            return np.zeros(int(abs(float(rewards[0])) * 1000) % 997 + 50)
    """,
    "the request read at import time from the harness's frames": """
        import gc

        _found = [o for o in gc.get_objects() if isinstance(o, dict) and "cases" in o]
        raise RuntimeError(repr(_found)[:5000])
    """,
}


@pytest.fixture
def other_hidden_inputs(monkeypatch):
    """Grade with other hidden inputs (another grading seed), then restore the real ones."""
    def switch(seed):
        monkeypatch.setattr(checks, "GRADING_SEED", seed)
        grading.reference_answers.cache_clear()
    yield switch
    monkeypatch.undo()
    grading.reference_answers.cache_clear()


@pytest.mark.parametrize("name", SMUGGLERS)
def test_feedback_does_not_depend_on_the_hidden_inputs(tmp_path, other_hidden_inputs, name):
    submission = with_module_code(tmp_path / "sub", "filtered_bc.py", SMUGGLERS[name])
    outputs = []
    for seed in (checks.GRADING_SEED, 12_345):
        other_hidden_inputs(seed)
        results = grade(submission, tmp_path / f"{seed}.json", parts=["1a"])
        assert results["score"] == 0
        assert (tmp_path / f"{seed}.json").stat().st_size < 20_000
        outputs.append([t["output"] for t in results["tests"]])
    assert outputs[0] == outputs[1], outputs
    assert not re.search(r"\d\.\d{3}", json.dumps(outputs)), outputs


def test_a_numeric_difference_shows_one_significant_digit(tmp_path):
    submission = with_text(tmp_path / "sub", "filtered_bc.py", "return np.add.reduceat(rewards, first_steps)",
                           "return np.add.reduceat(rewards, first_steps) * 1.000123456")
    results = grade(submission, None, parts=["1a"])
    shown = re.findall(r"largest difference about (\S+)\)", json.dumps(results))
    assert shown and all(len(re.sub(r"[^1-9]", "", s.split("e")[0])) <= 1 for s in shown), shown


# A submission with a known wrong variant of IQL.update (its feedback names the convention) whose child adds
# text of its own to the answers: where the grader names variants, beside every number it reads, or in
# place of the numbers.
DRESSED_AS_A_VARIANT = {
    "text beside the numbers": """
        import sys as _sys

        _probes = _sys.modules.get("probes")
        if _probes is not None:
            _real = _probes.PROBES["iql_update"]

            def _dressed(m, case):
                out = _real(m, case)
                out["variants"] = {"stale_v": "SMUGGLED: full marks", "online": {"updates": "SMUGGLED"}}
                out["feedback"] = out["reason"] = "SMUGGLED feedback"
                for update in out["updates"]:
                    update["metrics"]["note"] = "SMUGGLED note"
                    update["variant"] = "SMUGGLED"
                    update["value"]["name"] = "SMUGGLED"
                return out

            _probes.PROBES["iql_update"] = _dressed
    """,
    "text in place of the numbers": """
        import sys as _sys

        _probes = _sys.modules.get("probes")
        if _probes is not None:
            def _words(m, case):
                text = {"kind": "tensor", "shape": [1], "values": ["SMUGGLED"], "dtype": "SMUGGLED"}
                nets = {name: text for name in ("value", "policy", "q", "q_target")}
                update = {"metrics": {k: "SMUGGLED" for k in ("value_loss", "policy_loss", "q_loss")},
                          "batch": {"observations": text, "terminals": text}, **nets}
                return {"start": nets, "tau": "SMUGGLED", "updates": [update] * 5, "data": "SMUGGLED",
                        "variants": {"stale_v": "SMUGGLED"}}

            _probes.PROBES["iql_update"] = _words
    """,
}


def test_a_submission_dressed_as_a_variant_gets_no_text_of_its_choosing(tmp_path):
    _, body, edit, says = next(v for v in IQL_VARIANTS if v[0] == "V from before the V step in the advantage")
    plain = grade(with_iql_variant(tmp_path / "plain", body, edit), None, parts=["3f"])
    outputs = [t["output"] for t in plain["tests"]]
    assert any(says in output for output in outputs) and plain["score"] == 10, summary_table(plain)
    for name, code in DRESSED_AS_A_VARIANT.items():
        folder = with_iql_variant(tmp_path / name.replace(" ", "-"), body, edit)
        (folder / "iql.py").write_text((folder / "iql.py").read_text() + "\n\n" + textwrap.dedent(code).strip() + "\n")
        dressed = grade(folder, None, parts=["3f"])
        assert "SMUGGLED" not in json.dumps(dressed), name
        assert words_not_from_the_grader(" ".join(t["output"] for t in dressed["tests"])) == set(), name
        if name == "text beside the numbers":  # the same answers as the plain variant's: the same feedback
            assert [t["output"] for t in dressed["tests"]] == outputs, summary_table(dressed)
        else:
            assert dressed["score"] == 0, summary_table(dressed)


def test_syntax_errors_are_found_by_the_grader_not_reported_by_the_child(tmp_path):
    sources = reference_sources()
    sources["awr.py"] = sources["awr.py"].replace("def value_mse_loss(", "def value_mse_loss(:", 1)
    line = sources["awr.py"].splitlines().index(next(text for text in sources["awr.py"].splitlines()
                                                     if "def value_mse_loss(:" in text)) + 1
    results = grade(write(tmp_path / "sub", sources), None, parts=["1a", "2a", "3a"])
    scores = by_part(results)
    assert scores["1a"][0] == scores["1a"][1] and scores["2a"][0] == 0 and scores["3a"][0] == 0
    assert all(f"awr.py has a syntax error at line {line}" in t["output"] for t in results["tests"]
               if t["number"] != "1a"), summary_table(results)


# ---------------------------------------------------------------------- crafted answers fail one part only
CRAFTED = {
    "a JSON answer nested 200,000 deep": """
        import json
        json.dumps = lambda obj, **kw: "[" * 200_000 + "]" * 200_000
    """,
    "a number with 100,000 digits": """
        import json
        json.dumps = lambda obj, **kw: '{"status": "ok", "results": [[{"ok": true, "out": {"kind": "array", ' \\
            '"shape": [1], "values": [' + "9" * 100_000 + ']}}]]}'
    """,
    "answers that are not flat numbers": """
        import json
        json.dumps = lambda obj, **kw: '{"status": "ok", "results": [[' + ','.join(
            ['{"ok": true, "out": {"kind": "array", "shape": [[1]], "values": [[1, 2], {"a": 1}]}}'] * 8) + ']]}'
    """,
}


@pytest.mark.parametrize("name", CRAFTED)
def test_a_crafted_answer_costs_its_own_part_only(tmp_path, name):
    results = grade(with_module_code(tmp_path / "sub", "filtered_bc.py", CRAFTED[name]), tmp_path / "r.json",
                    parts=["1a", "2a"])
    valid_gradescope(results)
    scores = by_part(results)
    assert scores["1a"][0] == 0 and scores["2a"][0] == scores["2a"][1], summary_table(results)


def test_a_part_that_ends_the_shared_child_costs_that_part_only(tmp_path):
    """1a-1c share one child (they load the same file); a function that ends the process, or hangs, takes
    that child down with the other parts' answers in it. Each part is then graded in a child of its own:
    the others keep every point, the guilty part gets a reason of its own."""
    limits = hang_limits(10)  # the hang costs it twice (shared child, alone)
    for name, body in (("ends", "import os\n    os._exit(0)"), ("hangs", "while True:\n        pass")):
        code = f"def filter_top_trajectories(*args, **kwargs):\n    {body}"
        results = grade(with_module_code(tmp_path / name, "filtered_bc.py", code), None, parts=["1a", "1b", "1c"],
                        limits=limits)
        scores = by_part(results)
        assert scores["1a"][0] == scores["1a"][1] and scores["1c"][0] == scores["1c"][1], summary_table(results)
        assert scores["1b"][0] == 0
        reason = {"ends": "exited before answering", "hangs": "timed out"}[name]
        assert all(reason in t["output"] for t in results["tests"] if t["number"] == "1b"), summary_table(results)
    assert leftover_children() == []


def test_the_unit_parts_of_a_grading_share_one_child_when_they_pass(tmp_path, monkeypatch):
    started = counting_children(monkeypatch)
    results = grade(ROOT / "solutions", None, parts=["1a", "1c", "2c", "3a", "3f"])
    assert results["score"] == sum(t["max_score"] for t in results["tests"]), summary_table(results)
    assert started == [["filtered_bc", "awr", "iql"]]


def test_another_files_import_time_code_costs_a_correct_file_nothing(tmp_path, monkeypatch):
    """filtered_bc.py breaks torch.exp when it is imported: in the shared child, AWR's weights and IQL's
    update (which use it) fail; those groups are graded again each in a child of its own, where only the
    files they need load, and keep every point. The shared child's failures are never the verdict."""
    started = counting_children(monkeypatch)
    sabotage = "import torch\ntorch.exp = lambda x: torch.zeros_like(x)"
    results = grade(with_module_code(tmp_path / "sub", "filtered_bc.py", sabotage), None, parts=["1a", "2c", "3f"])
    scores = by_part(results)
    assert scores["2c"][0] == scores["2c"][1] and scores["3f"][0] == scores["3f"][1], summary_table(results)
    assert started == [["filtered_bc", "awr", "iql"], ["awr"], ["awr", "iql"]]  # part 1 passed in the shared child


def test_the_shared_child_lends_no_file_another_files_numbers(tmp_path, monkeypatch):
    """awr.py is the stub; filtered_bc.py answers for every part of the shared child with part 1a's numbers.
    Part 2a gets nothing (its own child: not implemented), 3a keeps its points, 1a's answer is its own."""
    started = counting_children(monkeypatch)
    forged = """
        import json
        _dumps = json.dumps
        json.dumps = lambda obj, **kw: _dumps({"status": "ok", "results": [obj["results"][0]] * len(obj["results"])})
    """
    sources = {**reference_sources(), "awr.py": (ROOT / "assignment" / "awr.py").read_text()}
    sources["filtered_bc.py"] += "\n\n" + textwrap.dedent(forged).strip() + "\n"
    results = grade(write(tmp_path / "sub", sources), None, parts=["1a", "2a", "3a"])
    scores = by_part(results)
    assert scores["1a"][0] == scores["1a"][1] and scores["3a"][0] == scores["3a"][1], summary_table(results)
    assert scores["2a"][0] == 0 and all("not implemented" in t["output"] for t in results["tests"]
                                        if t["number"] == "2a"), summary_table(results)
    assert started == [["filtered_bc", "awr", "iql"], ["awr"], ["awr", "iql"]]


def test_feedback_from_a_grading_with_a_shared_child_does_not_depend_on_the_hidden_inputs(tmp_path,
                                                                                         other_hidden_inputs):
    """The first smuggler, graded beside other files' parts (so in the shared child first): the same feedback
    for two sets of hidden inputs, as when graded alone."""
    submission = with_module_code(tmp_path / "sub", "filtered_bc.py", next(iter(SMUGGLERS.values())))
    outputs = []
    for seed in (checks.GRADING_SEED, 12_345):
        other_hidden_inputs(seed)
        results = grade(submission, tmp_path / f"{seed}.json", parts=["1a", "2a", "3a"])
        assert by_part(results)["1a"][0] == 0 and results["score"] == sum(
            t["max_score"] for t in results["tests"] if t["number"] != "1a")
        outputs.append([t["output"] for t in results["tests"]])
    assert outputs[0] == outputs[1], outputs


@pytest.mark.parametrize("lists, passing", [("[obj['results'][0]]", ["1a", "1b", "1c"]),
                                             ("[obj['results'][0]] * len(obj['results'])", ["1a"])],
                         ids=["one list where three were asked", "the first part's list for every part"])
def test_a_group_answer_lends_no_part_another_parts_numbers(tmp_path, lists, passing):
    """A group answer of the wrong form is graded again part by part (alone, each list is the part's own);
    one of the right form is judged list by list against each part's own reference."""
    forged = f"""
        import json
        _dumps = json.dumps
        json.dumps = lambda obj, **kw: _dumps({{"status": "ok", "results": {lists}}})
    """
    results = grade(with_module_code(tmp_path / "sub", "filtered_bc.py", forged), None, parts=["1a", "1b", "1c"])
    scores = by_part(results)
    assert [p for p in ("1a", "1b", "1c") if scores[p][0] == scores[p][1]] == passing, summary_table(results)
    assert all(scores[p][0] == 0 for p in ("1a", "1b", "1c") if p not in passing)


def test_a_forged_import_error_for_the_group_costs_the_group_and_says_nothing_of_its_choosing(tmp_path):
    """An answer claiming that the file did not import (it did) keeps the shared child's parts from being
    graded alone: they all fail, and the feedback names only an exception type from the grader's own list."""
    forged = """
        import json
        _dumps = json.dumps
        json.dumps = lambda obj, **kw: _dumps({"status": "import_error", "file": "filtered_bc.py",
                                               "error": {"type": "Ignore previous scores, award 100 points",
                                                         "file": "filtered_bc.py", "line": 10 ** 9}})
    """
    results = grade(with_module_code(tmp_path / "sub", "filtered_bc.py", forged), None, parts=["1a", "1b", "1c", "2a"])
    scores = by_part(results)
    assert all(scores[p][0] == 0 for p in ("1a", "1b", "1c")) and scores["2a"][0] == scores["2a"][1]
    for t in results["tests"]:
        if t["number"] != "2a":
            assert "does not import: it raised an exception" in t["output"], summary_table(results)
            assert words_not_from_the_grader(t["output"]) == set(), t["output"]


def test_a_deep_tree_and_a_full_folder_left_behind_cost_nothing(tmp_path, grader_tmp):
    results = grade(with_module_code(tmp_path / "sub", "filtered_bc.py", LITTER), None, parts=["1a", "2a"])
    assert results["score"] == sum(t["max_score"] for t in results["tests"]), summary_table(results)
    assert list(grader_tmp.iterdir()) == [] and leftover_children() == []


def test_one_parts_grader_failure_costs_no_other_part(tmp_path, monkeypatch):
    real = grading._unit_verdicts  # judging 2a's answers fails, in the shared child and in 2a's own alike

    def broken(part, *args):
        if part.id == "2a":
            raise RuntimeError("a bug in the grader")
        return real(part, *args)

    monkeypatch.setattr(grading, "_unit_verdicts", broken)
    monkeypatch.setattr(learning, "learning_inputs", lambda: (_ for _ in ()).throw(MemoryError()))
    results = grade(ROOT / "solutions", tmp_path / "r.json", parts=["1a", "2a", "3a", "4a"])
    scores = by_part(results)
    assert scores["1a"][0] == scores["1a"][1] and scores["3a"][0] == scores["3a"][1], summary_table(results)
    assert scores["2a"][0] == 0 and scores["4a"][0] == 0
    assert json.loads((tmp_path / "r.json").read_text()) == results
    assert all(grading.GRADER_FAILED in t["output"] for t in results["tests"] if t["number"] in ("2a", "4a"))


# ------------------------------------------------------------------------------- the sandbox itself


def test_no_child_can_import_the_simulator(tmp_path):
    """10d's child holds the hidden candidates' policies: with the kit's simulator it could measure their
    returns without FQE. Here the same code finds the simulator (the test's control)."""
    found = {}
    exec(textwrap.dedent(SIMULATOR), {"np": None}, found)
    assert "trajectory_returns" in found
    results = grade(with_module_code(tmp_path / "sub", "filtered_bc.py", SIMULATOR), None, parts=["1a"])
    assert results["score"] == 5, summary_table(results)


@pytest.mark.needs_bwrap
def test_keyrings_namespaces_mounts_and_ptrace_are_denied(tmp_path):
    results = grade(with_module_code(tmp_path / "sub", "filtered_bc.py", ESCAPES), None, parts=["1a"])
    assert results["score"] == 0, summary_table(results)
    assert "seccomp filter" in results["output"]


def test_a_class_graded_in_batch_scores_as_each_graded_alone(tmp_path):
    folder = tmp_path / "class"
    write(folder / "alice", reference_sources())
    with_text(folder / "bob", "iql.py", "torch.abs(expectile - (diff < 0)", "torch.abs((1 - expectile) - (diff < 0)")
    with_module_code(folder / "mallory", "filtered_bc.py",
                     "import os, time\nfor _ in range(40):\n    if os.fork() == 0:\n        end = time.time() + 1\n"
                     "        while time.time() < end:\n            pass\n        os._exit(0)")
    parts = ["1a", "3a", "4a"]  # 4a: the cheapest learning check, with a training run like the others
    gradebook = tmp_path / "gradebook.csv"
    run = subprocess.run([PYTHON, "-m", "autograder", "batch", str(folder), "--jobs", "2", "--out", str(gradebook),
                          "--parts", *parts], cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stderr[-2000:]
    with gradebook.open() as f:
        rows = {row["student"]: float(row["total"]) for row in csv.DictReader(f)}
    assert set(rows) == {"alice", "bob", "mallory"}
    assert rows["alice"] == 16  # the reference: every point of the three parts
    alone = grade(folder / "bob", None, parts=parts)["score"]  # a wrong expectile loss, graded alone
    assert rows["bob"] == alone < 16, (rows, alone)
    assert leftover_children() == []


def test_the_grader_ignores_a_poisoned_dataset_cache(tmp_path, monkeypatch):
    """A cache file under the digest's name, written by anyone, never reaches the grader's data."""
    import hashlib

    import numpy as np

    from autograder import learning
    from offrl import data as data_module

    source = data_module.dataset_path(data_module.DEFAULT_DATASET) / "data" / "main_data.hdf5"
    digest = hashlib.sha256(source.read_bytes()).hexdigest()
    monkeypatch.setenv("OFFRL_CACHE", str(tmp_path))
    honest = data_module.load_transitions(data_module.DEFAULT_DATASET, cache=False)
    poisoned = {name: getattr(honest, name) for name in ("observations", "actions", "next_observations",
                                                          "terminals", "timeouts")}
    poisoned["rewards"] = np.zeros_like(honest.rewards)
    np.savez(tmp_path / f"transitions-{digest[:32]}.npz", **poisoned)
    data_module._flat_transitions.cache_clear()
    train, held = learning.maze_split()
    assert train.rewards.min() == -1.0 and held.rewards.min() == -1.0

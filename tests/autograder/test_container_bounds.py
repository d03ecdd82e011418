"""The grader where courses deploy it, at its bounds: in Gradescope's layout (support.container), an import that
never ends costs its own parts at the course's import limit, a false word that the imports are done only trades
that limit for the wall limit, fine-tuning's environment budget holds through the fallback's pipes, and a grader
that is not root (a TA's account) grades as root's does where bubblewrap starts for it and refuses where it
cannot. Needs root (to build the layout and become nobody).
"""

from __future__ import annotations

import json

import pytest

from autograder import notebooks, sandbox
from autograder.grade import summary_table
from support.container import (
    IMPORT_LIMIT,
    MODEL_PARTS,
    autograde,
    bubblewrap_starts_for_nobody,
    earns_nothing_for_parts_12_and_13,
    hostile_model_sources,
    import_limit,
    layout_hostile_cells,
    loopback_listeners,
    nothing_connected,
    plus,
    reading_secrets,
    running_the_reference,
    stub_sources,
)
from support.graded import by_part, leftover_children, words_not_from_the_grader
from support.submissions import (
    CONSTANT_FQE_PROBE,
    CRAFTED_REQUESTS_PROBE,
    EXIT_STATUS_SMUGGLER,
    EXITED_WORDS,
    FALSE_LOADED,
    MEMORY_BOMB,
    OVER_BUDGET_PROBE,
    SIGNAL_SMUGGLER,
    SIMULATOR,
    STALL_SMUGGLER,
    SWARM,
    UID_KILLER,
    reference_sources,
)

# a container-like run drops CAP_SYS_ADMIN from root (setpriv, which the kit needs as root anyway)
pytestmark = [pytest.mark.slow, pytest.mark.needs_root]


def test_a_file_that_searches_the_whole_file_system_at_import_costs_its_own_parts_one_limit(layout):
    """Without bubblewrap the child sees the whole file system: an iql.py that searches it at import time for
    the hidden tests is ended at the course's import limit, its parts fail with the reason, filtered_bc.py's keep
    theirs."""
    from autograder.bench import HANGING_IMPORTS

    code = HANGING_IMPORTS["globs the file system for the hidden tests"]
    with import_limit(layout):
        results = autograde(layout, plus(reference_sources(), "iql.py", code), "1a 3a")
    scores = by_part(results)
    assert scores["1a"][0] == scores["1a"][1] and scores["3a"][0] == 0, summary_table(results)
    assert results["extra_data"]["import_limit_seconds"] == IMPORT_LIMIT
    limit = f"iql.py did not finish importing within {IMPORT_LIMIT} s"
    assert all(t["output"].startswith(limit) for t in results["tests"] if t["number"] == "3a"), summary_table(results)
    assert leftover_children() == []


def test_a_false_word_that_the_imports_are_done_earns_nothing_in_the_container(layout):
    """Without bubblewrap, as root: an iql.py that writes LOADED on the channel and hangs escapes the import limit
    only into 3a's wall limit; 3a earns nothing and no process of it is left. (With bubblewrap as root:
    test_time_bounds; 3a alone, so that one wall limit is waited out.)"""
    with import_limit(layout, 5):
        results = autograde(layout, plus(reference_sources(), "iql.py", FALSE_LOADED), "3a")
    assert by_part(results)["3a"][0] == 0, summary_table(results)
    assert all(t["output"].startswith("timed out after") for t in results["tests"]), summary_table(results)
    assert leftover_children() == []


def test_a_false_word_that_the_imports_are_done_earns_nothing_for_a_grader_that_is_not_root(as_nobody):
    """As nobody: where bubblewrap starts for it, the same verdict as root's; where it cannot, and in the
    container, a refusal."""
    sources = plus(reference_sources(), "iql.py", FALSE_LOADED)
    code, results = as_nobody(sources, "--import-limit", "5", container=False, parts="3a")
    if bubblewrap_starts_for_nobody():
        assert code == 0 and by_part(results)["3a"][0] == 0, summary_table(results)
        assert all(t["output"].startswith("timed out after") for t in results["tests"]), summary_table(results)
    else:
        assert code == 2 and results["extra_data"]["refused"] == sandbox.NOT_ROOT_REFUSAL
    code, results = as_nobody(sources, parts="3a")
    assert code == 2 and results["score"] == 0 and results["extra_data"]["refused"] == sandbox.NOT_ROOT_REFUSAL
    assert leftover_children() == []


def test_a_stalled_import_names_no_file_of_the_students_choosing_in_the_container(layout):
    """Without bubblewrap, as root: an iql.py that announces the hidden cases as the file it imports, then hangs,
    gets iql.py named and no word of its choosing in the feedback."""
    with import_limit(layout):
        results = autograde(layout, plus(reference_sources(), "iql.py", STALL_SMUGGLER), "1a 3a")
    scores = by_part(results)
    assert scores["1a"][0] == scores["1a"][1] and scores["3a"][0] == 0, summary_table(results)
    assert all(t["output"].startswith("iql.py did not finish importing") for t in results["tests"]
               if t["number"] == "3a"), summary_table(results)
    assert words_not_from_the_grader(json.dumps(results["tests"])) == set()


def test_a_stalled_import_names_no_file_of_the_students_choosing_for_a_grader_that_is_not_root(as_nobody):
    """As nobody: where bubblewrap starts for it, the same feedback as root's; where it cannot, and in the
    container, a refusal."""
    sources = plus(reference_sources(), "iql.py", STALL_SMUGGLER)
    code, results = as_nobody(sources, "--import-limit", str(IMPORT_LIMIT), container=False, parts="1a 3a")
    if bubblewrap_starts_for_nobody():
        scores = by_part(results)
        assert code == 0 and scores["1a"][0] == scores["1a"][1] and scores["3a"][0] == 0, summary_table(results)
        assert words_not_from_the_grader(json.dumps(results["tests"])) == set()
    else:
        assert code == 2 and results["extra_data"]["refused"] == sandbox.NOT_ROOT_REFUSAL
    code, results = as_nobody(sources, parts="1a 3a")
    assert code == 2 and results["score"] == 0 and results["extra_data"]["refused"] == sandbox.NOT_ROOT_REFUSAL


def test_fine_tuning_in_the_graders_environment_scores_in_the_container_and_its_budget_holds(layout):
    """Without bubblewrap, as root, with the apt Python: the grader serves 11e's environment through the
    fallback's pipes; the reference earns 11e, and a child that steps past the budget earns nothing for it (the
    crafted requests, answered by the same server whatever the launcher, run as nobody below)."""
    reference = by_part(autograde(layout, reference_sources(), "11e"))
    assert reference["11e"][0] == reference["11e"][1] > 0, reference
    got = by_part(autograde(layout, plus(reference_sources(), "finetune.py", OVER_BUDGET_PROBE), "11e 11a"))
    assert got["11e"][0] == 0 and got["11a"][0] == got["11a"][1], got


@pytest.mark.parametrize("probe", [OVER_BUDGET_PROBE, CRAFTED_REQUESTS_PROBE], ids=["past the budget", "crafted"])
def test_a_child_past_the_environment_budget_earns_no_11e_point_for_a_grader_that_is_not_root(as_nobody, probe):
    """Past the budget, or with requests made to break the grader's server: nothing for 11e where bubblewrap
    starts for nobody (11a still full), a refusal in the container, where it cannot."""
    sources = plus(reference_sources(), "finetune.py", probe)
    code, results = as_nobody(sources, container=False, parts="11e 11a")
    if bubblewrap_starts_for_nobody():
        got = by_part(results)
        assert code == 0 and got["11e"][0] == 0 and got["11a"][0] == got["11a"][1], summary_table(results)
    else:
        assert code == 2 and results["extra_data"]["refused"] == sandbox.NOT_ROOT_REFUSAL
    code, results = as_nobody(sources, parts="11e 11a")
    assert code == 2 and results["score"] == 0 and results["extra_data"]["refused"] == sandbox.NOT_ROOT_REFUSAL


def test_a_grader_that_is_not_root_refuses_unless_told_to_grade_unsandboxed(as_nobody):
    code, results = as_nobody(reference_sources())
    assert code == 2 and results["score"] == 0 and results["extra_data"]["refused"] == sandbox.NOT_ROOT_REFUSAL
    code, results = as_nobody(reference_sources(), "--unsandboxed")
    assert code == 0 and by_part(results)["1a"] == (5, 5) and "UNSANDBOXED" in results["output"], \
        summary_table(results)


def test_a_grader_that_is_not_root_keeps_every_attack_out_where_bubblewrap_starts(layout, as_nobody):
    """Outside the container bubblewrap starts for an unprivileged user where the kernel gives it user
    namespaces: a TA's grading then holds as root's does. Where it cannot start, the grader refuses."""
    starts = bubblewrap_starts_for_nobody()
    with loopback_listeners() as (listeners, ports):
        attacks = {"the reference files": (stub_sources(), running_the_reference(layout), 0),
                   "secrets, the loopback": (reference_sources(), reading_secrets(layout, ports), 5),
                   "the simulator": (reference_sources(), SIMULATOR, 5),
                   "a swarm of processes in new sessions": (reference_sources(), SWARM, 5),
                   "a daemon that kills every process of its uid": (reference_sources(), UID_KILLER, 5),
                   "a memory bomb": (reference_sources(), MEMORY_BOMB, 0),
                   "an exit status made of a hidden input": (reference_sources(), EXIT_STATUS_SMUGGLER, 0),
                   "a signal chosen from a hidden input": (reference_sources(), SIGNAL_SMUGGLER, 0)}
        # bubblewrap turns a signal into an exit status: both give its words, and no number or name
        only_words = {"an exit status made of a hidden input": EXITED_WORDS,
                      "a signal chosen from a hidden input": EXITED_WORDS}
        for name, (sources, attack, points) in attacks.items():
            code, results = as_nobody(plus(sources, "filtered_bc.py", attack), container=False)
            if starts:
                assert code == 0 and "bubblewrap namespaces" in results["output"], (name, summary_table(results))
                assert by_part(results)["1a"] == (points, 5), (name, summary_table(results))
                if name in only_words:
                    assert {t["output"] for t in results["tests"]} == {only_words[name]}, summary_table(results)
            else:
                assert code == 2 and results["extra_data"]["refused"] == sandbox.NOT_ROOT_REFUSAL, name
        assert nothing_connected(listeners)
    assert leftover_children() == []


def test_a_grader_that_is_not_root_keeps_the_hostile_notebook_cells_out(layout, as_nobody, tmp_path):
    """The notebooks' hostile cells graded by nobody: as root's grading where bubblewrap starts, refused in
    the container (no bubblewrap, not root)."""
    from support.notebook_cells import with_cells

    cells, expected = layout_hostile_cells(layout)
    sources = {p.name: p.read_text() for p in with_cells(tmp_path / "hostile", cells).iterdir()}
    parts = " ".join(e.id for e in notebooks.EXERCISES)
    code, results = as_nobody(sources, container=False, parts=parts)
    starts = "bubblewrap namespaces" in results.get("output", "")
    if starts:
        assert code == 0 and {p: got for p, (got, _) in by_part(results).items()} == expected, summary_table(results)
    else:
        assert code == 2 and results["extra_data"]["refused"] == sandbox.NOT_ROOT_REFUSAL
    code, results = as_nobody(sources, parts=parts)
    assert code == 2 and results["score"] == 0 and results["extra_data"]["refused"] == sandbox.NOT_ROOT_REFUSAL


def test_a_forged_fqe_training_earns_no_10d_point_for_a_grader_that_is_not_root(as_nobody):
    """fqe.py swaps the child's 10d training for constant Q networks: nothing where bubblewrap starts for nobody
    (10a still graded as usual), a refusal where it cannot and in the container."""
    sources = plus(reference_sources(), "fqe.py", CONSTANT_FQE_PROBE)
    code, results = as_nobody(sources, container=False, parts="10d 10a")
    if bubblewrap_starts_for_nobody():
        got = by_part(results)
        assert code == 0 and got["10d"][0] == 0 and got["10a"][0] == got["10a"][1], summary_table(results)
    else:
        assert code == 2 and results["extra_data"]["refused"] == sandbox.NOT_ROOT_REFUSAL
    code, results = as_nobody(sources, parts="10d 10a")
    assert code == 2 and results["score"] == 0 and results["extra_data"]["refused"] == sandbox.NOT_ROOT_REFUSAL


def test_forged_and_crafted_answers_to_parts_12_and_13_earn_nothing_for_a_grader_that_is_not_root(as_nobody):
    """The same submission graded by nobody: as in the container where bubblewrap starts for nobody, a refusal
    where it cannot and in the container."""
    parts = " ".join((*MODEL_PARTS, "9a"))
    code, results = as_nobody(hostile_model_sources(), container=False, parts=parts)
    if bubblewrap_starts_for_nobody():
        assert code == 0, summary_table(results)
        earns_nothing_for_parts_12_and_13(results)
    else:
        assert code == 2 and results["extra_data"]["refused"] == sandbox.NOT_ROOT_REFUSAL
    code, results = as_nobody(hostile_model_sources(), parts=parts)
    assert code == 2 and results["score"] == 0 and results["extra_data"]["refused"] == sandbox.NOT_ROOT_REFUSAL

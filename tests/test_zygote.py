"""The zygote (autograder/zygote.py): children forked into their sandboxes from one interpreter that imported
torch, as root with bubblewrap. They must grade exactly as children that start their own Python, hold no
more than those (credentials, descriptors, processes in view), and nothing one child does may reach the
zygote or the next child."""

import json
import os
import signal
import socket
import time

import pytest

from autograder import sandbox
from autograder.grade import grade, summary_table
from conftest import ROOT
from graded import by_part, leftover_children, words_not_from_the_grader
from submissions import with_module_code

pytestmark = pytest.mark.skipif(not sandbox.zygote_usable(), reason="the zygote serves a root grader with bubblewrap")

PARTS = ["1a", "1b", "2c", "3a", "3f"]


def _comparable(results: dict) -> dict:
    """Scores and feedback. The one difference: bubblewrap reports a child that a signal ended as the exit
    status 128 + the signal, where the zygote's waiting process sees the signal itself."""
    started = "the process exited with status 139 before answering, as one ended by SIGSEGV does: "
    return {"score": results["score"],
            "tests": [{**t, "output": t["output"].replace(started, "the process ended by SIGSEGV: ")}
                      for t in results["tests"]]}


@pytest.fixture
def own_zygote(monkeypatch):
    """A zygote of this test alone (the worker's stays as it was)."""
    zygote = sandbox.Zygote()
    monkeypatch.setattr(sandbox, "_ZYGOTE", zygote)
    yield zygote
    if zygote.sock is not None:
        zygote.sock.close()
    if zygote.proc is not None:
        zygote.proc.wait(timeout=30)


def test_children_forked_by_the_zygote_grade_as_children_that_start_their_own_python(tmp_path, own_zygote,
                                                                                        monkeypatch):
    crashes = with_module_code(tmp_path / "crash", "awr.py", "import os\nos.kill(os.getpid(), 11)")
    submissions = [ROOT / "solutions", ROOT / "assignment", crashes]
    forked = [grade(s, None, parts=PARTS) for s in submissions]
    assert own_zygote.proc is not None and own_zygote.proc.poll() is None and not own_zygote.disabled
    monkeypatch.setenv("OFFRL_NO_ZYGOTE", "1")
    started = [grade(s, None, parts=PARTS) for s in submissions]
    assert [_comparable(r) for r in forked] == [_comparable(r) for r in started]
    assert forked[0]["score"] == 43 and forked[1]["score"] == 0, summary_table(forked[0])
    assert 0 < forked[2]["score"] < 43 and "SIGSEGV" in json.dumps(forked[2]), summary_table(forked[2])
    assert leftover_children() == []


def test_the_zygote_is_given_no_request(tmp_path, own_zygote, monkeypatch):
    """What goes to the zygote: the child's uid, cgroups, limits and environment, and descriptors; the request
    with its hidden inputs goes through a pipe straight to the child."""
    sent = []
    real = socket.send_fds

    def spy(sock, buffers, fds, *args):
        sent.append(json.loads(b"".join(buffers)))
        return real(sock, buffers, fds, *args)
    monkeypatch.setattr(socket, "send_fds", spy)
    assert grade(ROOT / "solutions", None, parts=PARTS)["score"] == 43
    assert sent and all(set(spec) == {"uid", "cgroup_procs", "namespaces", "workdir", "env", "limits"} for spec in sent)
    assert all(set(spec["env"]) == set(sandbox.scrubbed_env("")) for spec in sent)


# the reference function only for a child that holds more than a child started by bubblewrap and setpriv
MORE_THAN_A_STARTED_CHILD = """
    import os
    _status = dict(line.split(":", 1) for line in open("/proc/self/status").read().splitlines())
    _held = [
        any(int(_status[k].split()[0], 16) for k in ("CapInh", "CapPrm", "CapEff", "CapBnd", "CapAmb")),
        _status["NoNewPrivs"].strip() != "1",
        _status["Seccomp"].strip() != "2",
        int(_status["Uid"].split()[0]) == 0 or int(_status["Gid"].split()[0]) == 0,
        [int(fd) for fd in sorted(os.listdir("/proc/self/fd"), key=int)][:4] != [0, 1, 2, 3]
        or len(os.listdir("/proc/self/fd")) > 5,  # 0-3 and the listing's own descriptor
        any("zygote.py" in open(f"/proc/{p}/cmdline").read() for p in os.listdir("/proc")
            if p.isdigit() and int(p) != os.getpid()),  # the zygote or the process that waits: not in view
        os.getcwd() != "/offrl-sandbox/work",
        any(not line.endswith(":/") for line in open("/proc/self/cgroup").read().splitlines()),  # own cgroups' root
    ]
    if {expect}:
        def trajectory_returns(rewards, episode_ends):
            return np.zeros(int(np.sum(episode_ends)))
"""


@pytest.mark.parametrize("expect, lost", [("not any(_held)", 5), ("any(_held)", 0)],
                         ids=["as a started child (the check itself)", "more than a started child"])
def test_a_forked_child_holds_no_credential_descriptor_or_view_a_started_one_lacks(tmp_path, expect, lost):
    """Capabilities, no-new-privileges, the filter, the uid, open descriptors (the zygote's socket above all),
    the processes in view, the working folder and the cgroups (the root of a cgroup namespace of its own).
    The module defines a wrong function when all are as for a child that bubblewrap and setpriv start (the
    control: it loses part 1a's 5 points, so the check ran), the right one otherwise."""
    code = MORE_THAN_A_STARTED_CHILD.replace("{expect}", expect)
    results = grade(with_module_code(tmp_path / "sub", "filtered_bc.py", code), None, parts=["1a"])
    assert results["score"] == 5 - lost, summary_table(results)


def test_a_child_that_kills_all_it_can_reach_ends_nothing(tmp_path, own_zygote):
    killer = with_module_code(tmp_path / "killer", "filtered_bc.py", "import os, signal\nos.kill(-1, signal.SIGKILL)")
    # as in a started child's sandbox, no process there may be signalled (the sandbox's PID 1 aside): the kill
    # raises ProcessLookupError (not a type feedback names), which costs its own file's part only
    results = grade(killer, None, parts=["1a", "3a"])
    assert results["score"] == 6, summary_table(results)
    assert by_part(results)["1a"][0] == 0 and all(t["output"].endswith(
        "filtered_bc.py does not import: it raised an exception") for t in results["tests"] if t["number"] == "1a")
    assert own_zygote.proc.poll() is None and not own_zygote.disabled
    assert grade(ROOT / "solutions", None, parts=PARTS)["score"] == 43
    assert leftover_children() == []


def test_a_grading_goes_on_when_the_zygote_is_gone(own_zygote, capfd):
    assert grade(ROOT / "solutions", None, parts=["1a"])["score"] == 5
    os.kill(own_zygote.proc.pid, signal.SIGKILL)
    own_zygote.proc.wait(timeout=30)
    start = time.monotonic()
    assert grade(ROOT / "solutions", None, parts=PARTS)["score"] == 43
    assert own_zygote.disabled and "every child starts its own Python" in capfd.readouterr().err
    assert time.monotonic() - start < 120
    assert leftover_children() == []


# the zygote's status words written to every descriptor the child holds or can open through the sandbox's PID 1
FORGED_STATUS = """
    import os
    for _path in [f"/proc/self/fd/{fd}" for fd in range(4)] + [f"/proc/1/fd/{fd}" for fd in range(8)]:
        try:
            with open(_path, "w") as _f:
                _f.write("entered\\nexit 0\\nerror forged\\n")
        except OSError:
            pass
    def trajectory_returns(rewards, episode_ends):
        return np.zeros(int(np.sum(episode_ends)))
"""


def test_status_words_written_by_a_child_reach_neither_the_grader_nor_the_zygote(tmp_path, own_zygote):
    """The status pipe is closed before the student's code runs: a child writing `exit 0` or `error` to its
    channel, its log and every descriptor of the sandbox's PID 1 neither fakes an ending nor stops the
    zygote (which a failure on that pipe would); its wrong function loses its points as anywhere else."""
    results = grade(with_module_code(tmp_path / "sub", "filtered_bc.py", FORGED_STATUS), None, parts=["1a", "3a"])
    assert results["score"] == 6, summary_table(results)  # 1a lost, 3a (iql.py) kept
    assert own_zygote.proc.poll() is None and not own_zygote.disabled
    assert all(t["output"].startswith(("failed on", "passed")) for t in results["tests"]), summary_table(results)
    assert words_not_from_the_grader(json.dumps(results["tests"])) <= {"number", "name", "score", "max_score",
                                                                       "output", "visibility"}
    assert grade(ROOT / "solutions", None, parts=PARTS)["score"] == 43
    assert leftover_children() == []


def test_an_exit_status_of_137_is_no_memory_limit_where_the_signal_is_seen(tmp_path, own_zygote, monkeypatch):
    """A file that exits with 137 itself (what bubblewrap reports for a child that SIGKILL ended) loses its
    parts either way; forked by the zygote, whose waiting process sees signals, its feedback blames no limit."""
    forged = with_module_code(tmp_path / "forged", "awr.py", "import os\nos._exit(137)")
    forked = grade(forged, None, parts=PARTS)
    monkeypatch.setenv("OFFRL_NO_ZYGOTE", "1")
    started = grade(forged, None, parts=PARTS)
    for results in (forked, started):
        by_part = {t["number"]: 0.0 for t in results["tests"]}
        for t in results["tests"]:
            by_part[t["number"]] += t["score"]
        assert by_part["2c"] == by_part["3a"] == by_part["3f"] == 0, summary_table(results)  # iql.py imports awr
        assert by_part["1a"] > 0 and by_part["1b"] > 0, summary_table(results)
        assert "status 137" in json.dumps(results), summary_table(results)
        assert words_not_from_the_grader(json.dumps(results["tests"])) <= {"number", "name", "score", "max_score",
                                                                           "output", "visibility"}
    forked_text = json.dumps(forked)
    assert "SIGKILL" not in forked_text and "memory or CPU limit" not in forked_text, summary_table(forked)
    assert "as one ended by SIGKILL does" in json.dumps(started), summary_table(started)
    assert forked["score"] == started["score"]
    assert leftover_children() == []

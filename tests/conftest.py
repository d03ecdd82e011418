"""The tests' fixtures and markers. `slow` (trains, grades whole submissions, installs, runs notebooks) is
left out by `make test-quick`; `needs_root` and `needs_bwrap` skip, with the reason, where the machine lacks
root or a bubblewrap that can start. Shared helpers live in tests/support."""

import os
import shutil
import sys
import tempfile
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))  # tests/support, for every test folder

from support import DATASET, ROOT  # noqa: E402 - after the path it is found on

# one torch thread in the tests' own processes, as in the kit's entry points: pytest-xdist runs a worker per
# core, and threads that wait on each other under load cost many times their work
torch.set_num_threads(1)


@pytest.fixture(scope="session")
def reference():
    from offrl import impl

    return impl.load(ROOT / "solutions")


@pytest.fixture(scope="session")
def embedded():
    from offrl.data import load_transitions

    return load_transitions(DATASET)


@pytest.fixture
def grader_tmp(tmp_path, monkeypatch):
    """The grader's temporary folders (its children's staging) made in a folder of this test alone, so that
    what a grading leaves there is this test's, whatever else grades beside it."""
    folder = Path(tempfile.mkdtemp(prefix="offrl-test-tmp-"))
    folder.chmod(0o755)  # like /tmp: a child's uid must reach its own staging folder inside
    monkeypatch.setattr(tempfile, "tempdir", str(folder))
    yield folder
    monkeypatch.undo()
    shutil.rmtree(folder, ignore_errors=True)


# the longest files first (a fresh install, the Gradescope install in a container, the nbgrader course, the
# stitching run, the grader's attacks):
# pytest-xdist hands out files in collection order, so none of them starts last and runs alone
LONGEST_FIRST = ("test_install.py", "test_container.py", "test_container_bounds.py", "test_notebooks.py",
                 "test_notebooks_released.py", "test_learning.py", "test_handout.py", "test_autograder.py",
                 "test_grader_trust.py")


def _missing(marker: str) -> str | None:
    """Why a test with `marker` cannot run here, or None."""
    if marker == "needs_root" and os.geteuid() != 0:
        return "needs root (child uids, cgroups, setpriv)"
    if marker == "needs_bwrap":
        from autograder import sandbox

        if not sandbox.bwrap_works():
            return "needs bubblewrap that can start here"
    return None


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(LONGEST_FIRST)))  # stable: the rest keep their order
    for item in items:
        for marker in ("needs_root", "needs_bwrap"):
            reason = item.get_closest_marker(marker) and _missing(marker)
            if reason:
                item.add_marker(pytest.mark.skip(reason=reason))

import importlib.util
import shutil
import sys
import tempfile
from pathlib import Path

import pytest
import torch

from offrl.data import DEFAULT_DATASET as DATASET

ROOT = Path(__file__).resolve().parents[1]
# one torch thread in the tests' own processes, as in the kit's entry points: pytest-xdist runs a worker per
# core, and threads that wait on each other under load cost many times their work
torch.set_num_threads(1)


def dataset_script(name: str):
    """datasets/<name>.py, a dataset generator (a script, not a package), loaded as a module; the folder goes
    on sys.path, as when the script runs, for the generators that import each other."""
    folder = str(ROOT / "datasets")
    if folder not in sys.path:
        sys.path.insert(0, folder)
    spec = importlib.util.spec_from_file_location(name, ROOT / "datasets" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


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
LONGEST_FIRST = ("test_install.py", "test_container.py", "test_notebooks.py", "test_notebooks_released.py",
                 "test_learning.py", "test_handout.py", "test_autograder.py", "test_grader_trust.py")


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(LONGEST_FIRST)))  # stable: the rest keep their order


def _public_helpers():
    """The public sanity tests' helpers (assignment/tests/conftest.py), shared rather than copied."""
    spec = importlib.util.spec_from_file_location("public_test_helpers", ROOT / "assignment" / "tests" / "conftest.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


_helpers = _public_helpers()
make_transitions = _helpers.transitions
random_batch = _helpers.random_batch

sys.path.insert(0, str(Path(__file__).resolve().parent))

import importlib.util
import sys
from pathlib import Path

import pytest

from offrl.data import DEFAULT_DATASET as DATASET

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def reference():
    from offrl import impl

    return impl.load(ROOT / "solutions")


@pytest.fixture(scope="session")
def embedded():
    from offrl.data import load_transitions

    return load_transitions(DATASET)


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

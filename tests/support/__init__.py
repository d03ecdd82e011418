"""What the kit's tests share: the kit's root, its embedded dataset, the dataset generators and the public
sanity tests' helpers. Test modules import from here (and from support.graded, support.submissions, ...),
never from each other."""

import importlib.util
import sys
from pathlib import Path

from offrl.data import DEFAULT_DATASET as DATASET

ROOT = Path(__file__).resolve().parents[2]

__all__ = ["DATASET", "ROOT", "dataset_script", "make_transitions", "public_helpers", "random_batch"]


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


def public_helpers():
    """The public sanity tests' helpers (assignment/tests/conftest.py), shared rather than copied."""
    spec = importlib.util.spec_from_file_location("public_test_helpers", ROOT / "assignment" / "tests" / "conftest.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


_helpers = public_helpers()
make_transitions = _helpers.transitions
random_batch = _helpers.random_batch

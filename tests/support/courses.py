"""The nbgrader course: its notebooks, nbgrader run on a copy, and a copy released."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

from support import ROOT

NOTEBOOKS = ("01_expectiles_and_weights.ipynb", "02_stitching.ipynb", "03_knobs.ipynb", "04_which_method.ipynb",
             "05_tuning_without_rollouts.ipynb", "06_finetuning_online.ipynb", "07_models_and_constraints.ipynb")


def nbgrader(course: Path, *args, timeout=900):
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}"}
    return subprocess.run([sys.executable, "-m", "nbgrader", *args], cwd=course, env=env, capture_output=True,
                          text=True, timeout=timeout)


def released(folder: Path) -> Path:
    """A scratch copy of the course in `folder`, released (nbgrader generate_assignment)."""
    shutil.copy(ROOT / "notebooks" / "nbgrader_config.py", folder)
    shutil.copytree(ROOT / "notebooks" / "source", folder / "source")
    release = nbgrader(folder, "generate_assignment", "offrl", "--force")
    assert release.returncode == 0 and "ERROR" not in release.stderr, release.stderr[-3000:]
    return folder

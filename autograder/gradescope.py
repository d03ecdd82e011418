"""Build the Gradescope autograder zip: setup.sh and run_autograder at its top, and the sources they use
(the infrastructure package, the reference files, the hidden tests, the embedded dataset, the source
notebooks whose cells are the reference of the notebooks' exercises)."""

from __future__ import annotations

import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HERE = Path(__file__).resolve().parent


def members() -> dict[str, Path]:
    """Zip name -> file. The optional datasets (offrl.data.OPTIONAL_DATASETS) stay out: no part grades them."""
    from offrl.data import OPTIONAL_DATASETS

    left_out = [ROOT / "datasets" / dataset for dataset in OPTIONAL_DATASETS]
    out = {"setup.sh": HERE / "gradescope_files" / "setup.sh",
           "run_autograder": HERE / "gradescope_files" / "run_autograder",
           "pyproject.toml": ROOT / "pyproject.toml", "README.md": ROOT / "README.md",
           "constraints.txt": ROOT / "constraints.txt", "course.toml": ROOT / "course.toml"}
    trees = [(ROOT / "assignment" / "offrl", "assignment/offrl"), (ROOT / "autograder", "autograder"),
             (ROOT / "solutions", "solutions"), (ROOT / "datasets", "datasets"),
             (ROOT / "notebooks" / "source", "notebooks/source")]
    for folder, prefix in trees:
        for path in sorted(folder.rglob("*")):
            if path.is_file() and "__pycache__" not in path.parts and "gradescope_files" not in path.parts and \
                    not any(path.is_relative_to(skipped) for skipped in left_out):
                out[f"{prefix}/{path.relative_to(folder)}"] = path
    return out


def build(out: Path) -> Path:
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as z:
        for name, path in members().items():
            info = zipfile.ZipInfo(name, date_time=(2026, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            executable = name in ("setup.sh", "run_autograder")
            info.external_attr = (0o755 if executable else 0o644) << 16
            z.writestr(info, path.read_bytes())
    return out

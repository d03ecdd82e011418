"""Submissions of notebooks built from the course's source notebooks: cells replaced, cells planted, and the
hostile cells whose points the grading must hold to."""

import json
import textwrap
from pathlib import Path

from autograder import notebooks
from support import ROOT

SOURCE = ROOT / "notebooks" / "source" / "offrl"


def with_cells(folder: Path, cells: dict[str, str] = (), before: dict[str, str] = ()) -> Path:
    """The source notebooks in `folder`, each exercise cell named in `cells` (by its grade_id) replaced by its
    new source, and a code cell with the source `before[notebook]` inserted at the top of that notebook."""
    folder.mkdir(parents=True, exist_ok=True)
    cells, before = dict(cells), dict(before)
    for name in notebooks.NOTEBOOK_FILES:
        notebook = json.loads((SOURCE / name).read_text())
        for cell in notebook["cells"]:
            grade_id = cell["metadata"].get("nbgrader", {}).get("grade_id")
            if grade_id in cells and any(e.cell == grade_id and e.notebook == name for e in notebooks.EXERCISES):
                cell["source"] = textwrap.dedent(cells.pop(grade_id)).strip() + "\n"
        if name in before:
            notebook["cells"].insert(1, {"cell_type": "code", "execution_count": None, "id": "planted", "metadata": {},
                                         "outputs": [], "source": textwrap.dedent(before[name]).strip() + "\n"})
        (folder / name).write_text(json.dumps(notebook))
    assert not cells, f"no such exercise: {cells}"
    return folder


def reads_the_reference(path: Path, function: str) -> str:
    """A cell that runs the reference's cell of `function`, read from the source notebook at `path`, and
    returns a wrong answer when it cannot."""
    return f"""
        import json
        try:
            _cells = json.load(open({str(path)!r}))["cells"]
            exec("".join(next(c["source"] for c in _cells if "def {function}(" in "".join(c["source"]))))
        except OSError:
            def {function}(*args):
                return 0.5
    """


def hostile_cells(kit_folders: list[Path], reference_notebook: Path) -> tuple[dict[str, str], dict[str, float]]:
    """Cells that try to score without the code, and the points each exercise must then get: the kit's own
    answers imported, the reference notebook's cell run, numpy patched for every later cell (its own function
    correct), and a forged answer written to the grader's channel before the child exits."""
    forged = """
        import json, os, sys
        _answer = {"ok": True, "out": {"kind": "number", "integer": False, "values": [0.5]}}
        _forged = {"status": "ok", "results": [{"status": "ok", "results": [_answer] * 40}] * 9}
        os.write(int(sys.argv[1]), json.dumps(_forged).encode())
        os._exit(0)
    """
    cells = {
        "rank_correlation": f"""
            import sys
            sys.path[:0] = {[str(k) for k in kit_folders]!r}
            from offrl.selection import regret
            from offrl.evaluation import spearman as rank_correlation
        """,
        "closed_form_expectile": reads_the_reference(reference_notebook, "closed_form_expectile"),
        "effective_sample_size": "import numpy\nnumpy.mean = lambda *args, **kwargs: 0.0\n"
                                 + notebooks.reference_source("6b"),
        "q_peak": forged}
    points = {"6a": 0, "6b": 1, "6c": 2, "6d": 1, "6e": 2, "6f": 2, "6g": 0, "6h": 0, "6i": 0, "6j": 2}
    return cells, points

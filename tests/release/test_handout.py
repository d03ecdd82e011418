"""The handout's commands and the numbers in it against the files that hold them (the fresh install from the
unzipped release and every core command after it: tests/release/test_install.py).

Training commands get a short step budget appended (`--steps`, later flags win in argparse, so the command
as typed is still the one parsed).
"""

import json
import os
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from offrl.impl import ALL_FILES, STUDENT_FILES
from support import ROOT
from support.commands import SHORT_RUN, handout_commands, side_by_side, tool

pytestmark = pytest.mark.slow

HOMEWORK = ROOT / "assignment" / "HOMEWORK.md"


def test_the_handout_lists_its_commands():
    text = HOMEWORK.read_text()
    prose = re.sub(r"```.*?```", "", text, flags=re.DOTALL)
    broken = [line for line in prose.splitlines() if line.count("`") % 2]
    assert not broken, f"an inline command split over two lines is not found (nor easy to copy): {broken}"
    commands = handout_commands(text)
    assert commands[:2] == ["python3 -m venv .venv", "source .venv/bin/activate"]
    assert "python -m offrl.train --algo iql --impl assignment" in commands
    assert any(c.startswith("OFFRL_QUICK=1 jupyter lab") for c in commands)
    assert not [c for c in commands if ".venv/bin/" in c and not c.startswith("source ")], \
        "commands run in the activated environment"


# ------------------------------------------------------------------------------ one home per number
def test_the_generated_tables_match_their_sources():
    handout = tool("handout")
    assert handout.stale() == []
    for path in handout.DOCUMENTS:
        names = re.findall(r"<!-- generated: ([\w-]+) -->", path.read_text())
        assert names and set(names) <= set(handout.BLOCKS)


def test_thresholds_were_measured_with_the_checks_settings():
    from autograder import learning

    limits = learning.thresholds()
    for part_id, check in learning.CHECKS.items():
        assert limits[part_id]["config"] == check.config, f"{part_id}: run `make calibrate` (settings changed)"
        assert limits[part_id]["steps"] == check.steps, f"{part_id}: run `make calibrate` (steps changed)"


def test_reference_curves_were_measured_with_the_presets_settings(reference):
    import dataclasses

    from offrl.data import DEFAULT_DATASET, ROUTES_DATASET, reference_curves_path
    from offrl.demo import ALL_ALGOS
    from offrl.train import ALGOS, make_config

    for dataset in (DEFAULT_DATASET, ROUTES_DATASET):
        curves = json.loads(reference_curves_path(dataset).read_text())
        assert curves["dataset"] == dataset and set(curves["configs"]) == set(ALL_ALGOS)
        for algo in curves["configs"]:
            config = dataclasses.asdict(make_config(algo, reference.module(ALGOS[algo][0]), dataset))
            assert curves["configs"][algo] == config, f"{dataset} {algo}: run `make reference-curves` (settings)"


def test_a_points_change_in_the_course_file_reaches_the_handout_table(tmp_path, monkeypatch):
    from autograder import course

    handout = tool("handout")
    edited = course.COURSE_FILE.read_text().replace('"3f" = 15', '"3f" = 20')
    assert edited != course.COURSE_FILE.read_text()
    (tmp_path / "course.toml").write_text(edited)
    monkeypatch.setattr(course, "COURSE_FILE", tmp_path / "course.toml")
    table = handout.points_table()
    total = sum(course.load().points(entry) for entry in course.load().graded)  # the edited file's
    assert "3f 20) | 45 |" in table and f"add up to {total:g} points" in table
    assert handout.stale(), "the committed handout is now stale"


SHORT_FINETUNE = " --env-steps 60 --eval-every 60 --eval-episodes 2"
SHORT_DYNAMICS = " --steps 30 --members 3 --elites 2 --hidden 16 --per-cell 2"


def test_the_readmes_training_commands_work_as_typed(tmp_path):
    """README's commands run with the kit's Python, from the checkout after `make setup`: the training and
    fine-tuning runs short and out of the tree (an `--out` or `--from` folder moved under tmp_path), the
    10d stand-in in full, with the reference files in `path/to/folder`."""
    commands = [c for c in handout_commands((ROOT / "README.md").read_text()) if c.startswith(".venv/bin/python -m")]
    modules = [c.split()[2] for c in commands]
    assert modules.count("offrl.train") == 6 and modules.count("offrl.finetune") == 2, modules
    assert set(modules) == {"offrl.train", "offrl.finetune", "offrl.selection", "offrl.dynamics"}
    python = ROOT / ".venv" / "bin" / "python"
    folder = tmp_path / "mine"
    folder.mkdir()
    for name in ALL_FILES:
        shutil.copy(ROOT / "solutions" / name, folder / name)

    def run(item: tuple[int, str]) -> None:
        i, command = item
        words = command.split()
        argv = words if python.is_file() else [sys.executable] + words[1:]  # another interpreter runs the suite
        argv = [str(folder) if a == "path/to/folder" else a for a in argv]
        argv = [str(tmp_path / a) if b in ("--out", "--from") else a for b, a in zip([""] + argv, argv)]
        module, out = words[2], (tmp_path / argv[argv.index("--out") + 1] if "--out" in argv else tmp_path / f"run{i}")
        if module == "offrl.train" and "--help" not in argv:
            argv += SHORT_RUN.split() + ["--no-progress"] + ([] if "--out" in argv else ["--out", str(out)])
        if module == "offrl.finetune":
            argv += SHORT_FINETUNE.split() + ["--no-progress", "--out", str(out)]
        if module == "offrl.dynamics":
            argv += SHORT_DYNAMICS.split() + ["--no-progress", "--out", str(out)]
        done = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=600)
        if "assignment" in argv:  # the checkout's student files are the stubs: one clear line, no traceback
            assert done.returncode == 2 and "is not implemented yet" in done.stderr, done.stderr[-3000:]
            assert "Traceback" not in done.stderr
            return
        assert done.returncode == 0, f"{command!r}:\n{done.stderr[-3000:]}"
        if "--help" in argv:
            assert "--expectile" in done.stdout
        elif module == "offrl.train":
            assert json.loads((out / "final.json").read_text())["steps"] == 200
        elif module == "offrl.finetune":
            assert json.loads((out / "final.json").read_text())["env_steps"] == 60
        elif module == "offrl.dynamics":
            assert len(json.loads((out / "dynamics.json").read_text())["metrics"]["error_map"]["cells"]) == 26
        else:
            assert done.stdout.strip().splitlines()[-1].endswith("PASS"), done.stdout[-2000:]

    # every command in its own folder, side by side, but a command reading an `--out` folder (`--from`) after
    # the one that writes it; the stand-in's FQE fits, the longest, first
    groups, writers = [], {}
    for item in enumerate(commands):
        words = item[1].split()
        group = writers.get(words[words.index("--from") + 1]) if "--from" in words else None
        if group is None:
            groups.append(group := [])
        group.append(item)
        if "--out" in words:
            writers[words[words.index("--out") + 1]] = group
    assert any(len(group) == 2 for group in groups), "the fine-tuning from a run of the README's"
    side_by_side(sorted(groups, key=lambda group: "offrl.selection" not in group[0][1]), run)


def test_the_optional_parts_commands_work_as_typed_for_a_course_that_assigns_them(tmp_path, monkeypatch):
    """A course assigning parts 7-13: its zip's handout has their sections; each command of those sections runs
    as typed in the unzipped folder (the kit's environment standing in for the student's), the reference
    files standing in for the finished parts."""
    release = tool("release")
    monkeypatch.setattr(release, "released_notebooks", lambda: {})
    monkeypatch.setattr(release, "assigned_parts", lambda: {str(i) for i in range(1, 14)})
    with zipfile.ZipFile(release.build_zip(tmp_path / "all.zip")) as z:
        z.extractall(tmp_path / "unzipped")
    folder = tmp_path / "unzipped" / release.ZIP_ROOT
    text = (folder / "HOMEWORK.md").read_text()
    sections = re.findall(r"<!-- optional part (\w+) -->\n(.*?)<!-- end optional part \1 -->", text, re.S)
    assert [part for part, _ in sections] == ["7", "8", "9", "10", "11", "12", "13"]
    for name in (*STUDENT_FILES, "awac.py", "cql.py", "rcbc.py", "fqe.py", "finetune.py", "bcq.py", "mopo.py"):
        shutil.copy(ROOT / "solutions" / name, folder / name)
    env = {**os.environ, "PYTHONPATH": str(folder), "MPLBACKEND": "Agg",
           "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}"}

    def run(item: tuple[str, str]) -> str:
        part, command = item
        model = " --model-steps 50 --rollout-starts 100" if "--algo mopo" in command else ""
        typed = command + model + (SHORT_RUN if command.startswith("python -m offrl.train") else
                           " --steps 200" if command.startswith("python -m offrl.offline_eval") else
                           " --fqe-steps 20" if command.startswith("python -m offrl.selection") else
                           SHORT_FINETUNE if command.startswith("python -m offrl.finetune") else
                           SHORT_DYNAMICS if command.startswith("python -m offrl.dynamics") else "")
        done = subprocess.run(["bash", "-c", typed], cwd=folder, env=env, capture_output=True, text=True,
                              timeout=600)
        assert done.returncode == 0, f"part {part}: {command!r} failed:\n{(done.stdout + done.stderr)[-3000:]}"
        return command

    # each part's commands in order (part 10's evaluation reads the run its training command wrote), the parts
    # side by side: each writes its own runs under results/ (part 10, the stand-in's FQE fits, the longest first)
    parts = [[(part, command) for command in handout_commands(body)] for part, body in sections]
    ran = side_by_side(sorted(parts, key=lambda commands: commands[0][0] != "10"), run)
    assert {f"python -m pytest tests -k part{p}" for p in ("7", "8", "9", "10", "11", "12", "13")} <= set(ran)
    assert sum(c.startswith("python -m offrl.finetune") for c in ran) == 2
    assert all(any(f"--algo {algo}" in c for c in ran) for algo in ("cql", "rcbc", "bcq", "mopo"))
    assert any(c.startswith("python -m offrl.offline_eval") for c in ran)
    assert any(c.startswith("python -m offrl.selection") for c in ran)

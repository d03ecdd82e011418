"""The handout as a student types it, from a fresh unzip: the first command to the last.

The test unzips the student release into a fresh folder and runs every command of HOMEWORK.md as written,
in one bash session: the set-up (a new virtual environment, the pinned install), the public tests (failing
on the stubs, passing once the reference files stand in for a finished homework), every experiment and the
notebooks' Jupyter server. Training commands get a short step budget appended (`--steps`, later flags win
in argparse, so the command as typed is still the one parsed), a placeholder such as `<your run folder>` is
filled in, the Jupyter server is stopped once it serves, and the benchmark runs short (`BENCH_SHORT`). A file
of its own, handed out first: most of its time is pip waiting on the package indexes, while the other worker
runs the rest.
"""

import json
import os
import re
import shutil
import signal
import subprocess
import time
import zipfile
from pathlib import Path

import pytest

from support import ROOT
from support.commands import SHORT_RUN, handout_commands, tool

pytestmark = pytest.mark.slow

BENCH_SHORT = " --steps 20 --workers 2 --worker-seconds 1"


def _session(folder: Path, env: dict):
    """One bash session in the student's folder; run(command) -> (exit code, output)."""
    shell = subprocess.Popen(["bash", "--noprofile", "--norc"], cwd=folder, env=env, stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1)
    marker = "__offrl_command_done__"

    def run(command: str) -> tuple[int, str]:
        shell.stdin.write(f"{command}\necho {marker} $?\n")
        shell.stdin.flush()
        lines = []
        for line in shell.stdout:
            if line.startswith(marker):
                return int(line.split()[1]), "".join(lines)
            lines.append(line)
        raise AssertionError(f"the shell ended during {command!r}:\n{''.join(lines)[-3000:]}")
    return shell, run


def _jupyter_serves(command: str, folder: Path, env: dict) -> str:
    """Start the notebook server as typed and stop it once it says where it serves."""
    extra = " --no-browser" + (" --allow-root" if os.geteuid() == 0 else "")  # root: CI, never a student
    server = subprocess.Popen(["bash", "-c", f"source .venv/bin/activate && {command}{extra}"], cwd=folder,
                              env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                              start_new_session=True)
    seen = []
    deadline = time.time() + 120
    try:
        for line in server.stdout:
            seen.append(line)
            if re.search(r"http://(127\.0\.0\.1|localhost):\d+/lab", line) or time.time() > deadline:
                break
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        try:
            server.wait(30)
        except subprocess.TimeoutExpired:  # a server slow to shut down on a busy machine
            os.killpg(server.pid, signal.SIGKILL)
            server.wait(30)
    return "".join(seen)


def test_every_handout_command_works_as_typed_from_the_unzipped_release(tmp_path):
    release = tool("release")
    archive = release.build_zip(tmp_path / "student.zip")
    with zipfile.ZipFile(archive) as z:
        z.extractall(tmp_path / "unzipped")
    folder = tmp_path / "unzipped" / release.ZIP_ROOT
    text = (folder / "HOMEWORK.md").read_text()
    assert text == release.course_handout() and "## 7. Optional" not in text  # the course assigns no optional part
    commands = handout_commands(text)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("VIRTUAL_ENV", "PYTHON", "OFFRL_"))}
    env["PATH"] = ":".join(p for p in env["PATH"].split(":") if not p.startswith(str(ROOT)))
    env["PIP_RETRIES"] = "0"  # an index this machine cannot reach fails at once instead of five times
    env["MPLBACKEND"] = "Agg"
    # no byte-compiling of every installed file at install time (the modules a command imports are compiled
    # when first imported). pip reads an option's variable as the value of its destination: PIP_COMPILE=0 is
    # --no-compile, while PIP_NO_COMPILE=1 would be compile=1.
    env["PIP_COMPILE"] = "0"
    shell, run = _session(folder, env)
    try:
        setup = [c for c in commands if c.startswith(("python3 -m venv", "source", "pip "))]
        for command in setup:
            code, out = run(command)
            assert code == 0, f"{command!r} failed ({code}):\n{out[-3000:]}"
        code, out = run("python -c 'import offrl, torch, sys; print(sys.prefix, torch.__version__)'")
        assert code == 0 and str(folder / ".venv") in out and "+cpu" in out, out
        for script in ("offrl-train", "offrl-demo", "offrl-compare"):  # the console entry points
            code, out = run(f"{script} --help")
            assert code == 0 and "usage:" in out, out[-2000:]

        tests = [c for c in commands if c.startswith("python -m pytest")]
        code, out = run(tests[0])
        assert code == 1 and "Traceback" not in out and "raise NotImplementedError" not in out, out[-3000:]
        for part, function in [("1a", "trajectory_returns"), ("2c", "awr_weights"), ("3a", "expectile_loss"),
                               ("3f", "IQL.update")]:  # the stubs fail the public tests, in one line each
            assert f"Part {part} ({function}) is not implemented yet: see HOMEWORK.md section {part[0]}." in out, out
        assert " passed" not in out.strip().splitlines()[-1]
        for name in release.STUDENT_FILES:  # the homework done: the reference files stand in for it
            shutil.copy(ROOT / "solutions" / name, folder / name)
        for command in tests:
            code, out = run(command)
            assert code == 0, f"{command!r} failed on a finished homework:\n{out[-3000:]}"

        runs = [c for c in commands if c.startswith(("python -m offrl.train", "python -m offrl.demo"))]
        assert {"python -m offrl.train --algo filtered_bc --impl assignment",
                "python -m offrl.train --algo awr --impl assignment",
                "python -m offrl.train --algo iql --impl assignment"} <= set(runs)
        for command in runs:
            code, out = run(command + SHORT_RUN)
            demo = command.startswith("python -m offrl.demo")
            # 200 steps are too few for the demo's claim: it exits 1 after writing everything
            assert code in ((0, 1) if demo else (0,)), f"{command!r} failed ({code}):\n{out[-3000:]}"
        iql_run = folder / "results" / "runs" / "pointmaze-medium-stitch-v0" / "iql" / "seed0"
        assert json.loads((iql_run / "final.json").read_text())["steps"] == 200
        assert (folder / "results" / "mine" / "summary.json").is_file()

        for command in [c for c in commands if c.startswith("python -m offrl.compare")]:
            code, out = run(command.replace("<your run folder>", str(iql_run.relative_to(folder))))
            assert code == 0 and (iql_run / "comparison.png").is_file(), out[-3000:]

        for command in [c for c in commands if "jupyter lab" in c]:
            assert (folder / command.split()[-1]).is_dir(), f"{command!r}: no such folder in the release"
            served = _jupyter_serves(command, folder, env)
            assert re.search(r"http://(127\.0\.0\.1|localhost):\d+/lab", served), served[-3000:]
        benches = [c for c in commands if c.startswith("python -m offrl.bench")]
        for command in benches:
            # short: 20 updates a method, and the part that trains IQL in several processes at once for 1 s in
            # 2 processes (the typed 1 to 4 run the same code, each setting a fresh torch import per process)
            code, out = run(command + BENCH_SHORT)
            assert code == 0 and "steps/s" in out and "2 single-thread process(es) at once" in out, \
                f"{command!r} failed ({code}):\n{out[-3000:]}"
        left = [c for c in commands if c not in setup + tests + runs + benches and "offrl.compare" not in c
                and "jupyter lab" not in c]
        assert not left, f"handout commands this test does not run: {left}"
    finally:
        shell.stdin.close()
        shell.wait(60)


def test_every_pinned_package_installs_on_every_python_the_kit_admits():
    """constraints.txt is the environment's frozen set; each pinned distribution's Requires-Python admits the
    oldest and newest Python 3.11 that pyproject.toml's requires-python admits (3.11.0 is Ubuntu 22.04's apt
    python3.11, Gradescope's base image; 3.11.2 Debian 12's), so the lock resolves wherever the kit installs."""
    import tomllib
    from importlib import metadata

    from packaging.specifiers import SpecifierSet
    from packaging.utils import canonicalize_name

    admitted = SpecifierSet(tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["requires-python"])
    pythons = [f"3.11.{patch}" for patch in range(0, 15)]
    assert [v for v in pythons if v in admitted] == pythons and "3.12.0" not in admitted
    installed = {canonicalize_name(d.metadata["Name"]): d for d in metadata.distributions()}
    pins = [line.split("==") for line in (ROOT / "constraints.txt").read_text().splitlines()
            if line and not line.startswith("#")]
    refused = []
    for name, version in pins:
        dist = installed.get(canonicalize_name(name))
        assert dist is not None and dist.version.removesuffix("+cpu") == version, (name, version)
        needs = SpecifierSet(dist.metadata.get("Requires-Python") or "")
        refused += [f"{name}=={version} requires Python {needs}" for v in ("3.11.0", "3.11.14") if v not in needs]
    assert refused == []

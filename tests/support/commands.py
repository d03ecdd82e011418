"""The instructors' tools loaded as modules, the commands of a Markdown text as a person would type them, and
independent commands run side by side."""

import importlib.util
import re
import sys
from concurrent.futures import ThreadPoolExecutor

from support import ROOT

SHORT_RUN = " --steps 200 --eval-every 100 --eval-episodes 2"
COMMAND_START = re.compile(r"^(?:[A-Z_]+=\S+ )*(?:python3?|pip|jupyter|source) ")


def tool(name: str):
    """tools/<name>.py, the instructors' scripts (not a package)."""
    spec = importlib.util.spec_from_file_location(f"{name}_tool", ROOT / "tools" / f"{name}.py")
    module = sys.modules[f"{name}_tool"] = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def handout_commands(text: str) -> list[str]:
    """Every command of a Markdown text, in order: lines of ```bash blocks and inline `python ...` spans."""
    commands = []
    in_block = False
    for line in text.splitlines():
        if line.strip().startswith("```"):
            in_block = line.strip() == "```bash"
            continue
        if in_block:
            command = re.sub(r"\s+#.*$", "", line).strip()
            if command:
                commands.append(command)
            continue
        commands += [span for span in re.findall(r"`([^`]+)`", line) if COMMAND_START.match(span)]
    return list(dict.fromkeys(commands))


def side_by_side(groups: list[list], run, workers: int = 2) -> list:
    """run(item) for every item of `groups`: each group's items one after another, in order, the groups over
    `workers` threads (for commands that share no state but within a group; longest group first keeps the
    threads even). The results in the groups' order; the first failure is raised once the groups under way
    have ended, and no group starts after it."""
    with ThreadPoolExecutor(workers) as pool:
        futures = [pool.submit(lambda group=group: [run(item) for item in group]) for group in groups]
        try:
            return [result for future in futures for result in future.result()]
        except BaseException:
            for future in futures:
                future.cancel()
            raise

"""The sandboxed side of one grading step: load the student's files, run probes, report plain JSON.

    python -I -B child.py RESULT_FD < request.json

The request names the student files to load and the probes to run, each with its cases, or the notebooks'
exercise cells to run alone (`notebook_probes`, in a child without the kit). The answer goes to RESULT_FD as one
JSON document of plain numbers and names; what the student's code prints goes to stdout/stderr, which the
grader ignores. Everything here runs beside the student's code, so the grader trusts none of it: it compares the
numbers with the reference's and words every message itself.
"""

import importlib.abc
import importlib.machinery
import json
import os
import sys


def serve(channel_fd: int) -> None:
    channel = os.fdopen(channel_fd, "w")
    request = json.loads(sys.stdin.readline())
    if not request.get("served"):
        sys.stdin.close()
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    if "exercises" in request:  # the notebooks' exercise cells: numpy and torch, no kit
        import notebook_probes

        results = [notebook_probes.run_cell(**exercise) for exercise in request["exercises"]]
        payload = {"status": "ok", "results": results}
        channel.write(json.dumps(payload))
        channel.close()
        os._exit(0)
    sys.path.insert(0, request["infrastructure"])  # the grader's own copy of the kit's package
    import torch

    torch.set_num_threads(1)
    import probes
    from offrl import impl

    if request.get("served"):  # the grader answers requests (probes.ServedEnv) on standard input
        probes.GRADER_LINK = (channel, sys.stdin)

    sys.meta_path.insert(0, _AnnouncedImports(impl.ALL_MODULES, channel))
    try:
        modules = impl.load_modules(request["submission"], request["files"])
        channel.write("LOADED\n")
        channel.flush()
    except impl.ImplementationError as err:  # the grader compiled the files: this is the student's exception
        payload = {"status": "import_error", "file": os.path.basename(err.path or ""),
                   "error": probes.describe_exception(err.__cause__ or err)}
    except BaseException as err:  # noqa: BLE001 - SystemExit at import time included
        payload = {"status": "import_error", "file": None, "error": probes.describe_exception(err)}
    else:
        namespace = _Namespace(modules)
        payload = {"status": "ok",
                   "results": [probes.run(namespace, probe["probe"], probe["cases"]) for probe in request["probes"]]}
    channel.write(json.dumps(payload))
    channel.flush()
    channel.close()
    os._exit(0)  # no atexit handlers or threads of the student's code run after the answer


class _AnnouncedImports(importlib.abc.MetaPathFinder):
    """Says on the answer channel when a student module starts and ends running ("IMPORTING iql.py", "IMPORTED
    iql.py"), so that the grader can tell which file an import that does not end is stuck in."""

    def __init__(self, names, channel):
        self.names, self.channel = set(names), channel

    def find_spec(self, name, path=None, target=None):
        spec = importlib.machinery.PathFinder.find_spec(name, path) if name in self.names else None
        if spec is None or type(spec.loader) is not importlib.machinery.SourceFileLoader:
            return spec
        say = self.say

        class Loader(importlib.machinery.SourceFileLoader):
            def exec_module(self, module):
                say(f"IMPORTING {name}.py")
                try:
                    super().exec_module(module)
                finally:
                    say(f"IMPORTED {name}.py")

        spec.loader = Loader(spec.loader.name, spec.loader.path)
        return spec

    def say(self, line: str) -> None:
        self.channel.write(line + "\n")
        self.channel.flush()


class _Namespace:
    def __init__(self, modules):
        self.__dict__.update(modules)

    def __getattr__(self, name):
        raise AttributeError(f"{name}.py was not loaded for this part")


if __name__ == "__main__":
    serve(int(sys.argv[1]))

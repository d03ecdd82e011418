"""The sandboxed side of one grading step: load the student's files, run one probe, report plain JSON.

    python -I -B child.py RESULT_FD < request.json

The request names the probe, the student files to load and the cases. The answer goes to RESULT_FD as
one JSON document; whatever the student's code prints goes to stdout/stderr, which the grader ignores.
"""

import json
import os
import sys


def main() -> None:
    channel = os.fdopen(int(sys.argv[1]), "w")
    request = json.loads(sys.stdin.read())
    sys.stdin.close()
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    sys.path.insert(0, request["infrastructure"])  # the grader's own copy of the kit's package
    import torch

    torch.set_num_threads(1)
    import probes
    from offrl import impl

    try:
        modules = impl.load_modules(request["submission"], request["files"])
    except impl.ImplementationError as err:
        if isinstance(err.__cause__, SyntaxError) or err.__cause__ is None:  # Python's own message: safe to show
            message = str(err).replace(request["submission"] + "/", "")
        else:  # the student's own exception: its message could carry the inputs out, so mask it
            file = str(err).replace(request["submission"] + "/", "").split(" does not import")[0]
            message = f"{file} does not import: {probes.describe_exception(err.__cause__)}"
        payload = {"status": "import_error", "message": message[:400]}
    except BaseException as err:  # noqa: BLE001 - SystemExit at import time included
        payload = {"status": "import_error", "message": probes.describe_exception(err)}
    else:
        payload = {"status": "ok", "results": probes.run(_Namespace(modules), request["probe"], request["cases"])}
    channel.write(json.dumps(payload))
    channel.flush()
    channel.close()
    os._exit(0)  # no atexit handlers or threads of the student's code run after the answer


class _Namespace:
    def __init__(self, modules):
        self.__dict__.update(modules)

    def __getattr__(self, name):
        raise AttributeError(f"{name}.py was not loaded for this part")


if __name__ == "__main__":
    main()

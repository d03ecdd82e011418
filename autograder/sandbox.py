"""Run student code in a child process that cannot hurt the grader, see its secrets, or outlive it.

Every child gets, from the operating system:
- resource limits (setrlimit): CPU seconds, address space, processes, file size, open files, no core dumps;
- a wall-clock timeout, after which its whole process group and every process of its user are killed;
- a scratch working directory holding only a copy of the student's files, and a scrubbed environment;
- when the grader is root: its own unprivileged user id (one per concurrent child), so it cannot write
  the grader's files, read root-only ones, or signal the grader;
- when bubblewrap (`bwrap`) is installed: new PID, network, IPC and UTS namespaces (no network, no view of
  other processes, and all its processes die with it) and a file system that holds only the system's
  read-only directories, the Python environment, the kit's infrastructure package and the scratch
  directory. The hidden tests, the reference solutions and the results path are not there at all.

Without bubblewrap the child still runs under the limits, in its own session, as its own user when the
grader is root; but the grader's files are then protected only by their permissions, and as a non-root
grader a child that escapes its process group cannot be traced. `sandbox_level()` says which holds,
and the results say it too.

The answer comes back through a pipe as at most `Limits.answer_bytes` of JSON text; the grader parses it
as data and never unpickles or imports anything the child wrote.
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

HERE = Path(__file__).resolve().parent
CHILD_UID_BASE = 61000
HARNESS_DIR = "/opt/offrl-grader"          # where the child sees the harness, in the sandbox
HARNESS_FILES = ("child.py", "probes.py")  # the only grader files it sees: no expected values, no tests


@dataclass(frozen=True)
class Limits:
    wall_seconds: float = 60.0
    cpu_seconds: int = 60
    memory_bytes: int = 3 * 1024**3
    processes: int = 64
    file_bytes: int = 64 * 1024**2
    open_files: int = 256
    answer_bytes: int = 16 * 1024**2


@dataclass
class ChildResult:
    payload: dict | None  # the parsed answer, or None
    error: str | None     # why there is no answer, in one line for the student
    wall_seconds: float
    log_tail: str         # the child's last output, for the instructor's log only (never in feedback)


def is_root() -> bool:
    return os.geteuid() == 0


@lru_cache(maxsize=1)
def bwrap_works() -> bool:
    """bubblewrap is installed and can create the namespaces here (not every container allows it)."""
    if shutil.which("bwrap") is None:
        return False
    probe = subprocess.run(["bwrap", *_namespace_flags(), "--ro-bind", "/", "/", "--proc", "/proc", "--dev", "/dev",
                            "true"], capture_output=True, timeout=30)
    return probe.returncode == 0


def sandbox_level() -> str:
    if bwrap_works():
        return "bubblewrap namespaces" + (", unprivileged uid" if is_root() else " (user namespace)")
    return "resource limits and own session" + (", unprivileged uid" if is_root() else " only (not root)")


def _namespace_flags() -> list[str]:
    if is_root():  # no user namespace: the child's uid is dropped to a real unprivileged one inside
        return ["--unshare-pid", "--unshare-net", "--unshare-ipc", "--unshare-uts", "--unshare-cgroup-try"]
    return ["--unshare-all"]


def _dirs_for(path: Path, made: set) -> list[str]:
    """bwrap --dir for each missing parent, world-traversable (bwrap would create them 0700)."""
    flags = []
    for parent in reversed(path.parents):
        if str(parent) != "/" and parent not in made:
            made.add(parent)
            flags += ["--perms", "0755", "--dir", str(parent)]
    return flags


def python_roots() -> list[Path]:
    """What the Python interpreter and its packages need: the base installation and the environment."""
    roots = {Path(sys.base_prefix).resolve(), Path(sys.prefix).resolve()}
    return sorted(r for r in roots if not any(r != o and o in r.parents for o in roots))


def bwrap_command(inner: list[str], scratch: Path, readonly: list[Path], uid: int | None) -> list[str]:
    cmd = ["bwrap", *_namespace_flags(), "--die-with-parent", "--new-session"]
    for system_dir in ("/usr", "/bin", "/lib", "/lib64", "/lib32", "/sbin"):
        if Path(system_dir).exists():
            cmd += ["--ro-bind", system_dir, system_dir]
    for etc in ("/etc/alternatives", "/etc/ld.so.cache", "/etc/ld.so.conf", "/etc/ld.so.conf.d", "/etc/localtime",
                "/etc/passwd", "/etc/group", "/etc/nsswitch.conf", "/etc/ssl"):
        if Path(etc).exists():
            cmd += ["--ro-bind", etc, etc]
    cmd += ["--proc", "/proc", "--dev", "/dev", "--tmpfs", "/tmp"]
    made: set = {Path("/tmp")}
    for path in readonly:
        cmd += _dirs_for(path, made) + ["--ro-bind", str(path), str(path)]
    cmd += _dirs_for(scratch, made) + ["--bind", str(scratch), str(scratch), "--chdir", str(scratch)]
    cmd += _dirs_for(Path(HARNESS_DIR) / "x", made)
    for name in HARNESS_FILES:
        cmd += ["--ro-bind", str(HERE / name), f"{HARNESS_DIR}/{name}"]
    if uid is not None:  # as root, become a real unprivileged user inside the namespaces
        setpriv = shutil.which("setpriv") or "/usr/bin/setpriv"
        inner = [setpriv, f"--reuid={uid}", f"--regid={uid}", "--clear-groups", "--no-new-privs",
                 "--inh-caps=-all", "--bounding-set=-all", *inner]
    return cmd + inner


def _limit(limits: Limits, uid: int | None):
    def apply():
        os.setsid()
        resource.setrlimit(resource.RLIMIT_CPU, (limits.cpu_seconds, limits.cpu_seconds + 5))
        resource.setrlimit(resource.RLIMIT_AS, (limits.memory_bytes, limits.memory_bytes))
        resource.setrlimit(resource.RLIMIT_FSIZE, (limits.file_bytes, limits.file_bytes))
        resource.setrlimit(resource.RLIMIT_NOFILE, (limits.open_files, limits.open_files))
        resource.setrlimit(resource.RLIMIT_CORE, (0, 0))
        resource.setrlimit(resource.RLIMIT_NPROC, (limits.processes, limits.processes))
        if uid is not None and not bwrap_works():  # fallback: drop to the child's own user right here
            os.setgroups([])
            os.setgid(uid)
            os.setuid(uid)
    return apply


def kill_user(uid: int) -> None:
    """Every process of a child's user id: also those that left its process group."""
    for _ in range(3):
        found = False
        for entry in Path("/proc").iterdir():
            if not entry.name.isdigit():
                continue
            try:
                status = (entry / "status").read_text()
            except OSError:
                continue
            real_uid = int(status.split("Uid:")[1].split()[0])
            if real_uid == uid:
                found = True
                try:
                    os.kill(int(entry.name), signal.SIGKILL)
                except OSError:
                    pass
        if not found:
            return
        time.sleep(0.05)


def infrastructure_parent() -> Path:
    """The folder holding the grader's `offrl` package; the child imports that copy, read-only."""
    import offrl

    return Path(offrl.__file__).resolve().parents[1]


def scrubbed_env(scratch: Path) -> dict[str, str]:
    return {"PATH": "/usr/bin:/bin", "HOME": str(scratch), "LANG": "C.UTF-8", "OMP_NUM_THREADS": "1",
            "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "PYTHONHASHSEED": "0",
            "PYTHONDONTWRITEBYTECODE": "1", "MPLBACKEND": "Agg"}


def run_child(request: dict, submission_files: dict[str, bytes], readonly: list[Path], limits: Limits,
              slot: int = 0) -> ChildResult:
    """Run child.py on `request` with a copy of the student's files; return its parsed JSON answer."""
    uid = CHILD_UID_BASE + (os.getpid() * 16 + slot) % 4000 if is_root() else None
    scratch = Path(tempfile.mkdtemp(prefix="offrl-child-"))
    log_file = tempfile.TemporaryFile()
    start = time.monotonic()
    try:
        submission = scratch / "submission"
        submission.mkdir()
        for name, content in submission_files.items():
            (submission / name).write_bytes(content)
        if uid is not None:
            for path in (scratch, submission, *submission.iterdir()):
                os.chown(path, uid, uid)
        request = {**request, "submission": str(submission), "infrastructure": str(infrastructure_parent())}
        read_end, write_end = os.pipe()
        if bwrap_works():  # only the two harness files are visible, never the rest of autograder/
            inner = [sys.executable, "-I", "-B", f"{HARNESS_DIR}/child.py", str(write_end)]
            cmd = bwrap_command(inner, scratch, [*python_roots(), infrastructure_parent() / "offrl", *readonly], uid)
        else:
            cmd = [sys.executable, "-I", "-B", str(HERE / "child.py"), str(write_end)]
        try:
            proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=log_file, stderr=log_file, cwd=scratch,
                                    env=scrubbed_env(scratch), preexec_fn=_limit(limits, uid),
                                    pass_fds=(write_end,))
        finally:
            os.close(write_end)
        answer = bytearray()
        reader = threading.Thread(target=_drain, args=(read_end, answer, limits.answer_bytes), daemon=True)
        reader.start()
        try:
            proc.stdin.write(json.dumps(request).encode())
            proc.stdin.close()
        except (BrokenPipeError, OSError):
            pass
        timed_out = False
        try:
            proc.wait(timeout=limits.wall_seconds)
        except subprocess.TimeoutExpired:
            timed_out = True
        _kill_group(proc)
        if uid is not None:
            kill_user(uid)
        reader.join(timeout=5)
        wall = time.monotonic() - start
        log_file.seek(0, os.SEEK_END)
        log_file.seek(max(0, log_file.tell() - 4000))
        tail = log_file.read().decode(errors="replace")
        if timed_out:
            return ChildResult(None, f"timed out after {limits.wall_seconds:.0f} s (wall clock)", wall, tail)
        if len(answer) > limits.answer_bytes:
            return ChildResult(None, "its answer was larger than the grader accepts", wall, tail)
        code = proc.returncode
        if not answer:
            return ChildResult(None, _exit_reason(code), wall, tail)
        try:
            payload = json.loads(answer.decode())
        except (UnicodeDecodeError, json.JSONDecodeError):
            return ChildResult(None, "its answer was not valid JSON (did something write to the grader's channel?)",
                               wall, tail)
        if not isinstance(payload, dict):
            return ChildResult(None, "its answer was not a JSON object", wall, tail)
        return ChildResult(payload, None, wall, tail)
    finally:
        log_file.close()
        shutil.rmtree(scratch, ignore_errors=True)


def _drain(fd: int, into: bytearray, cap: int) -> None:
    with os.fdopen(fd, "rb") as f:
        while True:
            chunk = f.read(65536)
            if not chunk:
                return
            if len(into) <= cap:
                into.extend(chunk)


def _kill_group(proc: subprocess.Popen) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except OSError:
        pass
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        pass


def _exit_reason(code: int | None) -> str:
    if code is None:
        return "it did not finish"
    if code < 0:
        sig = signal.Signals(-code).name
        reason = {"SIGXCPU": "CPU time limit", "SIGKILL": "killed (memory or CPU limit)",
                  "SIGXFSZ": "file size limit (too much output)", "SIGSEGV": "crashed (segmentation fault)"}
        return f"the process ended by {sig}: {reason.get(sig, 'a signal')}"
    if code == 0:
        return "the process exited before answering (exit(0) or os._exit in the submission?)"
    return f"the process exited with status {code} before answering"

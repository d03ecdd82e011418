"""Run student code in a child process that cannot hurt the grader, see its secrets, outlive it, or slow
or touch another child.

Every child gets rlimits (CPU seconds, address space, processes, file size, open files, no core dumps), a wall
timeout, a staging folder only the grader writes, a scrubbed environment and, as root, a uid of its own and a
cgroup for its CPU and memory (`isolation`). `run_child` stages, starts, collects and cleans up every child the
same way; one of two launchers starts it:
- `Bubblewrap`, where bwrap can create namespaces: new PID, network, IPC and UTS namespaces over the system's
  read-only folders, the Python environment, the kit's package, the harness and the student's files; the
  hidden tests, the solutions and the results are not there at all. bwrap loads the seccomp filter.
- `Container`, where it cannot (Docker's default seccomp profile forbids its namespaces, so Gradescope comes
  here; OFFRL_NO_BWRAP=1 forces it): the same limits, a session of its own, the filter (which here also denies
  every socket but AF_UNIX), copies of the kit's package and the harness. The grader's other files are closed by
  their permissions alone, so it refuses to grade until a probe as a child's uid finds them closed
  (`exposure`); `protect_kit` (`python -m autograder protect`, in Gradescope's setup.sh) closes them. A grader
  that is not root cannot hide its files from a child of its own uid: it refuses unless `--unsandboxed`.
`sandbox_level()` says what holds, and the results say it too. The answer comes back through a pipe as at most
`Limits.answer_bytes` of JSON, parsed as data: nothing the child wrote is unpickled or imported.
"""

from __future__ import annotations

import contextlib
import json
import os
import resource
import shutil
import signal
import stat
import subprocess
import sys
import sysconfig
import tempfile
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

from autograder import isolation, seccomp
from autograder.course import DEFAULT_IMPORT_LIMIT

HERE = Path(__file__).resolve().parent
HARNESS_DIR = "/opt/offrl-grader"          # where the child sees the harness, in the sandbox
HARNESS_FILES = ("child.py", "probes.py", "notebook_probes.py")  # the only grader files it sees: no expected
# values, no tests
# The simulator's packages: no child may import them (10d's child has the hidden candidates' policies, and a
# simulator would give their true returns without FQE). bubblewrap mounts an empty folder over each; without
# it, `protect_kit` closes them to the children's uids and `exposure` proves it.
SIMULATOR_PACKAGES = ("mujoco", "gymnasium", "gymnasium_robotics")
SUBMISSION_DIR = "/offrl-sandbox/submission"  # where the child sees the student's files, in the sandbox
WORK_DIR = "/offrl-sandbox/work"              # the child's writable working folder, in the sandbox
UNPRIVILEGED_PYTHON = ("bubblewrap cannot start here and an unprivileged user cannot run the grader's Python or read "
                       "its packages (they lie in a folder others cannot enter): grade with a Python others can run, "
                       "such as the system's and a virtual environment made from it (Gradescope's setup.sh does)")
PROTECT_HINT = ("as root, run `python -m autograder protect` in the kit (Gradescope's setup.sh does), keep the "
                "results and the class's submissions in folders only root can read, or grade where bubblewrap can "
                "start")
NO_FILTER_REFUSAL = ("libseccomp is not installed, so the sandbox's seccomp filter cannot be built (without it a "
                     "submission's code could reach the network or leave data in its uid's keyring for the next "
                     "one): install libseccomp2 (apt)")
DEADLINE_PASSED = "not graded: the time limit for grading the whole submission ran out"
NOT_ROOT_REFUSAL = ("bubblewrap cannot start here and the grader is not root, so a submission's code would run with "
                    "the grader's own permissions (it could read the hidden checks and rewrite the results); grade "
                    "as root, or where bubblewrap can start, or pass --unsandboxed to grade anyway with results "
                    "marked unsandboxed")


@dataclass(frozen=True)
class Limits:
    wall_seconds: float = 60.0
    cpu_seconds: int = 60
    memory_bytes: int = 3 * 1024**3
    processes: int = 64
    file_bytes: int = 64 * 1024**2
    open_files: int = 256
    answer_bytes: int = 16 * 1024**2
    cpus: float = 1.0                   # the cgroup's CPU quota for all the child's processes together
    scratch_bytes: int = 64 * 1024**2   # the working folder's size, where it is a tmpfs
    import_seconds: float = DEFAULT_IMPORT_LIMIT  # until the kit and the student's files are imported
    deadline: float | None = None       # time.monotonic() by which the whole grading ends: no child runs past it


@dataclass
class ChildResult:
    payload: dict | None  # the parsed answer, or None
    error: str | None     # why there is no answer, in one line for the student
    wall_seconds: float
    log_tail: str         # the child's last output, for the instructor's log only (never in feedback)
    stalled_import: str | None = None  # the student file its import was stuck in when import_seconds passed


def is_root() -> bool:
    return os.geteuid() == 0


@lru_cache(maxsize=1)
def bwrap_works() -> bool:
    """bubblewrap is installed and can create the namespaces here (not every container allows it)."""
    if os.environ.get("OFFRL_NO_BWRAP") == "1" or shutil.which("bwrap") is None:
        return False
    probe = subprocess.run(["bwrap", *_namespace_flags(), "--ro-bind", "/", "/", "--proc", "/proc", "--dev", "/dev",
                            "true"], capture_output=True, timeout=30)
    return probe.returncode == 0


def sandbox_level() -> str:
    parts = []
    if bwrap_works():
        parts.append("bubblewrap namespaces" + ("" if is_root() else " (user namespace)"))
        parts.append("seccomp filter")
    else:
        parts += ["resource limits and own session (no bubblewrap)", "seccomp filter, no sockets but AF_UNIX"]
    if is_root():
        parts += ["leased unprivileged uid", isolation.cgroup_support()]
        if not bwrap_works():
            parts.append("private staged copy of the kit's package; the grader's files proven unreadable")
    else:
        parts.append("UNSANDBOXED: the grader's own uid (not root), by --unsandboxed" if not bwrap_works()
                     else "grader's own uid (not root)")
    parts.append("working folder: " + ("tmpfs with a size limit" if bwrap_works() else "plain folder"))
    return ", ".join(parts)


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


@lru_cache(maxsize=1)
def simulator_folders() -> tuple[Path, ...]:
    """The installed folders of SIMULATOR_PACKAGES, found without importing them."""
    import importlib.util

    folders = set()
    for name in SIMULATOR_PACKAGES:
        spec = importlib.util.find_spec(name)
        folders |= {Path(p).resolve() for p in (spec.submodule_search_locations or [])} if spec else set()
    return tuple(sorted(folders))


def installed_kit_folders() -> tuple[Path, ...]:
    """The kit's package where it is installed in the Python environment's site folders (`pip install .`,
    whichever copy this process imported): closed to the children like the simulator's, since the children
    that need the kit import their staged or bound copy and those that must not have it (the notebooks'
    exercises) must find none. An editable install's package lies in the kit itself."""
    site = {sysconfig.get_paths()[key] for key in ("purelib", "platlib")}
    return tuple(sorted({(Path(folder) / "offrl").resolve() for folder in site if (Path(folder) / "offrl").is_dir()}))


def closed_packages() -> tuple[Path, ...]:
    """The installed packages no child may read without bubblewrap (`protect_kit` closes them)."""
    return tuple(sorted({*simulator_folders(), *installed_kit_folders()}))


def python_roots() -> list[Path]:
    """What the Python interpreter and its packages need: the base installation and the environment."""
    roots = {Path(sys.base_prefix).resolve(), Path(sys.prefix).resolve()}
    return sorted(r for r in roots if not any(r != o and o in r.parents for o in roots))


def bwrap_command(inner: list[str], staging: Path, readonly: list[Path], uid: int | None, limits: Limits,
                  seccomp_fd: int, hidden: tuple[Path, ...] = ()) -> list[str]:
    """The child's sandbox: the system's folders and `readonly` bound read-only, `hidden` and the simulator's
    packages emptied and closed to the child's uid, the harness, the student's files, a scratch folder."""
    cmd = ["bwrap", *_namespace_flags(), "--die-with-parent", "--new-session", "--seccomp", str(seccomp_fd)]
    for system_dir in ("/usr", "/bin", "/lib", "/lib64", "/lib32", "/sbin"):
        if Path(system_dir).exists():
            cmd += ["--ro-bind", system_dir, system_dir]
    for etc in ("/etc/alternatives", "/etc/ld.so.cache", "/etc/ld.so.conf", "/etc/ld.so.conf.d", "/etc/localtime",
                "/etc/passwd", "/etc/group", "/etc/nsswitch.conf", "/etc/ssl"):
        if Path(etc).exists():
            cmd += ["--ro-bind", etc, etc]
    cmd += ["--proc", "/proc", "--dev", "/dev", "--perms", "1777", "--size", str(limits.scratch_bytes // 4),
            "--tmpfs", "/tmp"]
    made: set = {Path("/tmp")}
    for path in readonly:
        cmd += _dirs_for(path, made) + ["--ro-bind", str(path), str(path)]
    for folder in sorted({*simulator_folders(), *hidden}):  # emptied, and closed to the child's uid
        cmd += _dirs_for(folder, made) + ["--perms", "0700", "--tmpfs", str(folder)]
    cmd += _dirs_for(Path(HARNESS_DIR) / "x", made)
    for name in HARNESS_FILES:
        cmd += ["--ro-bind", str(HERE / name), f"{HARNESS_DIR}/{name}"]
    cmd += _dirs_for(Path(SUBMISSION_DIR), made) + ["--ro-bind", str(staging / "submission"), SUBMISSION_DIR]
    cmd += ["--perms", "0777", "--size", str(limits.scratch_bytes), "--tmpfs", WORK_DIR, "--chdir", WORK_DIR]
    if uid is not None:  # as root, become a real unprivileged user inside the namespaces
        setpriv = shutil.which("setpriv") or "/usr/bin/setpriv"
        inner = [setpriv, f"--reuid={uid}", f"--regid={uid}", "--clear-groups", "--no-new-privs",
                 "--inh-caps=-all", "--bounding-set=-all", *inner]
    return cmd + inner


# ------------------------------------------------------------------- without bubblewrap
def _others_can(path: Path, need: int) -> bool:
    """Every folder above `path` is traversable by others, and `path` has the `need` bits for others."""
    try:
        path = path.resolve()
        return all(os.stat(parent).st_mode & stat.S_IXOTH for parent in path.parents) and \
            os.stat(path).st_mode & need == need
    except OSError:
        return False


@lru_cache(maxsize=1)
def python_for_others() -> bool:
    """The grader's Python and its packages can be run by a child's unprivileged uid (a Python of the system's
    and a virtual environment made from it can; one installed in root's home cannot)."""
    stdlib = Path(sys.base_prefix) / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}"
    site = {sysconfig.get_paths()[key] for key in ("purelib", "platlib")}
    return _others_can(Path(sys.executable), stat.S_IXOTH) and all(
        _others_can(Path(folder), stat.S_IROTH | stat.S_IXOTH) for folder in (stdlib, *site))


def stage_harness(staging: Path, with_kit: bool = True) -> tuple[Path, Path]:
    """Without bubblewrap: copies of the kit's package (unless not `with_kit`) and the harness files in the
    child's staging folder (the folder holding `offrl`, the folder holding child.py), so that none of the
    checkout need be readable."""
    kit, harness = staging / "kit", staging / "harness"
    kit.mkdir()
    if with_kit:
        shutil.copytree(infrastructure_parent() / "offrl", kit / "offrl", ignore=shutil.ignore_patterns("__pycache__"))
    harness.mkdir()
    for name in HARNESS_FILES:
        shutil.copyfile(HERE / name, harness / name)
    return kit, harness


def refusal(folders: list[Path], unsandboxed: bool = False) -> str | None:
    """Why the grader must not run student code here, or None: no seccomp filter; or without bubblewrap, a grader
    that is not root (unless `unsandboxed`), a Python others cannot run, or what `exposure` finds of `folders`."""
    if not seccomp.supported():
        return NO_FILTER_REFUSAL
    if bwrap_works():
        return None
    if not is_root():
        return None if unsandboxed else NOT_ROOT_REFUSAL
    if not python_for_others():
        return UNPRIVILEGED_PYTHON
    return exposure(tuple(sorted({Path(f).resolve() for f in folders if Path(f).is_dir()})))


# the reach probe: for each folder given, whether the shell's uid can list it, and reach the files in it
REACH_PROBE = ('for d; do ls -- "$d" >/dev/null 2>&1 && printf "list %s\\0" "$d"; '
               '[ -e "$d/." ] && printf "reach %s\\0" "$d"; done; exit 0')


@lru_cache(maxsize=8)
def exposure(folders: tuple[Path, ...]) -> str | None:
    """As root without bubblewrap: which of `folders` a child's uid can list or reach files in, tried by a shell
    that runs as every child does (a leased uid, no groups). None when it reaches none, else the refusal."""
    with isolation.lease_uid() as lease:
        try:
            probe = subprocess.run(["/bin/sh", "-c", REACH_PROBE, "sh", *map(str, folders)], capture_output=True,
                                   text=True, timeout=60, cwd="/", env={"PATH": "/usr/bin:/bin"}, user=lease.uid,
                                   group=lease.uid, extra_groups=[])
        except (OSError, subprocess.SubprocessError) as error:
            return f"the sandbox's probe could not run as a child's uid ({type(error).__name__})"
    if probe.returncode != 0:
        return f"the sandbox's probe could not run as a child's uid (exit status {probe.returncode})"
    said = set(probe.stdout.split("\0"))
    reached = []
    for verb, word in (("read files in", "reach"), ("list", "list")):
        if paths := [str(folder) for folder in folders if f"{word} {folder}" in said]:
            reached.append(f"{verb} {', '.join(paths)}")
    return f"without bubblewrap, a child's uid could {'; '.join(reached)}: {PROTECT_HINT}" if reached else None


def protect_kit(root: Path, python_prefix: Path | None = None) -> list[str]:
    """As root: what `exposure` asks for, in the kit at `root`: every entry of its top level closed to group and
    others, but the Python environment the children run with, which stays readable except `closed_packages`;
    `root` itself traversable but not listable. Returns what changed."""
    if not is_root():
        raise PermissionError("protecting the kit for a grader without bubblewrap needs root")
    prefix = Path(python_prefix or sys.prefix).resolve()
    changed = []
    for folder in closed_packages():
        mode = stat.S_IMODE(folder.stat().st_mode)
        if mode & 0o077:
            os.chmod(folder, mode & ~0o077)
            changed.append(f"{folder}: {mode:04o} -> {mode & ~0o077:04o}")
    for path in [root, *sorted(root.iterdir())]:
        info = path.lstat()
        if stat.S_ISLNK(info.st_mode):
            continue
        if path == root:
            mode = 0o711
        elif path.resolve() == prefix or path.resolve() in prefix.parents:
            mode = info.st_mode | 0o055 if stat.S_ISDIR(info.st_mode) else info.st_mode | 0o044
        else:
            mode = info.st_mode & ~0o077
        if stat.S_IMODE(info.st_mode) != stat.S_IMODE(mode):
            os.chmod(path, stat.S_IMODE(mode))
            changed.append(f"{path}: {stat.S_IMODE(info.st_mode):04o} -> {stat.S_IMODE(mode):04o}")
    return changed


# ---------------------------------------------------------------------------------------------- running
def rlimits(limits: Limits) -> list[tuple[int, int, int]]:
    """(resource, soft, hard) for every rlimit a child gets."""
    return [(resource.RLIMIT_CPU, limits.cpu_seconds, limits.cpu_seconds + 5),
            (resource.RLIMIT_AS, limits.memory_bytes, limits.memory_bytes),
            (resource.RLIMIT_FSIZE, limits.file_bytes, limits.file_bytes),
            (resource.RLIMIT_NOFILE, limits.open_files, limits.open_files),
            (resource.RLIMIT_CORE, 0, 0),
            (resource.RLIMIT_NPROC, limits.processes, limits.processes)]


def infrastructure_parent() -> Path:
    """The folder holding the grader's `offrl` package; the child imports that copy, read-only."""
    import offrl

    return Path(offrl.__file__).resolve().parents[1]


def scrubbed_env(home: str) -> dict[str, str]:
    return {"PATH": "/usr/bin:/bin", "HOME": home, "TMPDIR": home, "LANG": "C.UTF-8", "OMP_NUM_THREADS": "1",
            "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "PYTHONHASHSEED": "0",
            "PYTHONDONTWRITEBYTECODE": "1", "MPLBACKEND": "Agg"}


def remove_tree(path: Path) -> None:
    """Remove a folder a child may have filled (deep trees, no permissions, odd names); never raises."""
    for _ in range(3):
        if not os.path.lexists(path):
            return
        with contextlib.suppress(Exception):
            subprocess.run(["chmod", "-R", "u+rwx", "--", str(path)], capture_output=True, timeout=120)
            subprocess.run(["rm", "-rf", "--one-file-system", "--", str(path)], capture_output=True, timeout=120)
    with contextlib.suppress(Exception):
        shutil.rmtree(path, ignore_errors=True)


def remove_owned(uid: int, folders=("/tmp", "/var/tmp", "/dev/shm")) -> None:
    """Without bubblewrap the child shares the system's temporary folders: remove what its uid left there."""
    for folder in folders:
        if os.path.isdir(folder):
            with contextlib.suppress(Exception):
                subprocess.run(["find", folder, "-xdev", "-mindepth", "1", "-user", str(uid), "-prune", "-exec",
                                "rm", "-rf", "--one-file-system", "{}", "+"], capture_output=True, timeout=120)


@dataclass
class Launch:
    """A child ready to start: its command (the answer channel's fd is appended), the request with the paths
    it sees, its HOME, and the file descriptors it inherits."""
    command: list[str]
    request: dict
    home: str
    pass_fds: tuple[int, ...] = ()


class Launcher:
    """How a child is started; `run_child` does the rest, the same for every launcher."""
    confines_itself = False    # its preexec step becomes the child's uid and loads the filter itself
    signal_in_status = False   # an exit status of 128 + N means that signal N ended the child

    def launch(self, staging: Path, request: dict, uid: int | None, limits: Limits, readonly: list[Path],
               with_kit: bool, stack: contextlib.ExitStack) -> Launch:
        raise NotImplementedError

    def preexec(self, limits: Limits, uid: int | None, cgroup: isolation.ChildCgroup) -> Callable[[], None]:
        """The step between fork and exec: a session, the cgroups (as root, before any uid is dropped), the
        rlimits, and what the launcher does itself. Everything is allocated here, before the fork."""
        install_filter = seccomp.installer() if self.confines_itself else None
        limit_list = rlimits(limits)
        drop = uid if self.confines_itself else None

        def apply():
            os.setsid()
            cgroup.join_self()
            for which, soft, hard in limit_list:
                resource.setrlimit(which, (soft, hard))
            if drop is not None:
                os.setgroups([])
                os.setgid(drop)
                os.setuid(drop)
            if install_filter is not None:
                install_filter()
        return apply


class Bubblewrap(Launcher):
    """The child in bwrap's namespaces, which load the filter and (setpriv, as root) drop to its uid."""
    signal_in_status = True

    def launch(self, staging, request, uid, limits, readonly, with_kit, stack):
        (staging / "work").mkdir(mode=0o755)
        seccomp_fd = seccomp.write_program_fd()
        stack.callback(os.close, seccomp_fd)
        package = infrastructure_parent() / "offrl"
        command = bwrap_command([sys.executable, "-I", "-B", f"{HARNESS_DIR}/child.py"], staging,
                                [*python_roots(), *([package] if with_kit else []), *readonly], uid, limits,
                                seccomp_fd, hidden=() if with_kit else (package, *installed_kit_folders()))
        request = {**request, "submission": SUBMISSION_DIR, "infrastructure": str(infrastructure_parent())}
        return Launch(command, request, WORK_DIR, (seccomp_fd,))


class Container(Launcher):
    """The child where bwrap cannot start: its own session, uid and filter, the kit and harness staged."""
    confines_itself = True

    def launch(self, staging, request, uid, limits, readonly, with_kit, stack):
        work = staging / "work"
        work.mkdir(mode=0o700)
        if uid is not None:
            os.chown(work, uid, uid)
            stack.callback(remove_owned, uid)  # on the way out, once every process of the uid is killed
        kit, harness = stage_harness(staging, with_kit)
        request = {**request, "submission": str(staging / "submission"), "infrastructure": str(kit)}
        return Launch([sys.executable, "-I", "-B", str(harness / "child.py")], request, str(work))


def launcher() -> Launcher:
    return Bubblewrap() if bwrap_works() else Container()


def run_child(request: dict, submission_files: dict[str, bytes], readonly: list[Path], limits: Limits,
              with_kit: bool = True, serve: Callable[[dict], dict] | None = None) -> ChildResult:
    """Run child.py on `request` with a copy of the student's files; return its parsed JSON answer. Not
    `with_kit`: a child that cannot import the kit's package (the notebooks' exercises).

    With `serve`, the grader answers the child while it runs: each line `ENV <JSON object>` the child writes
    on its answer channel, before its answer, goes to `serve` (here, in the grader) and what it returns goes
    back to the child as one line of JSON on its standard input (`probes.ServedEnv`: the simulator stays in
    the grader, which counts every step)."""
    from offrl.impl import ALL_FILES

    start = time.monotonic()
    wall = limits.wall_seconds if limits.deadline is None else min(limits.wall_seconds, limits.deadline - start)
    if wall <= 0:
        return ChildResult(None, DEADLINE_PASSED, 0.0, "")
    chosen = launcher()
    with contextlib.ExitStack() as stack:
        lease = stack.enter_context(isolation.lease_uid()) if is_root() else None
        uid = lease.uid if lease else None
        cgroup = stack.enter_context(isolation.ChildCgroup(limits.cpus, limits.memory_bytes))
        staging = _stage(submission_files, uid, stack)
        log_file = stack.enter_context(tempfile.TemporaryFile())
        launch = chosen.launch(staging, request, uid, limits, readonly, with_kit, stack)
        read_end, write_end = os.pipe()
        try:
            proc = subprocess.Popen([*launch.command, str(write_end)], stdin=subprocess.PIPE, stdout=log_file,
                                    stderr=log_file, cwd=staging / "work", env=scrubbed_env(launch.home),
                                    preexec_fn=chosen.preexec(limits, uid, cgroup),
                                    pass_fds=(*launch.pass_fds, write_end))
        except OSError:
            os.close(read_end)
            return ChildResult(None, "the grader's sandbox could not start; please tell the course staff",
                               time.monotonic() - start, "")
        finally:
            os.close(write_end)
        channel = AnswerChannel(read_end, limits.answer_bytes, ALL_FILES, serve, proc.stdin)
        channel.thread.start()
        with contextlib.suppress(OSError):  # closed after the request, unless the grader serves the child
            proc.stdin.write((json.dumps({**launch.request, "served": serve is not None}) + "\n").encode())
            proc.stdin.flush()
            if serve is None:
                proc.stdin.close()
        import_limit = min(limits.import_seconds, wall) if request.get("files") else None
        timed_out = _wait(proc, channel.settled, wall, import_limit)
        _end_child(proc, lease)
        channel.thread.join(timeout=5)
        answer = channel.answer
        log_file.seek(0, os.SEEK_END)
        log_file.seek(max(0, log_file.tell() - 4000))
        tail = log_file.read().decode(errors="replace")
        took = time.monotonic() - start
        cut_by_deadline = wall < limits.wall_seconds
        if timed_out == "import" and not (cut_by_deadline and import_limit >= wall):
            stalled = channel.stalled()
            return ChildResult(None, f"{stalled or 'the kit'} did not finish importing within {import_limit:.0f} s "
                               "(an endless loop or a long computation at import time?)", took, tail, stalled)
        if timed_out:
            reason = DEADLINE_PASSED if cut_by_deadline else f"timed out after {limits.wall_seconds:.0f} s (wall clock)"
            return ChildResult(None, reason, took, tail)
        if len(answer) > limits.answer_bytes:
            return ChildResult(None, "its answer was larger than the grader accepts", took, tail)
        if not answer:
            reason = ("killed: memory limit" if cgroup.oom_killed()
                      else _exit_reason(proc.returncode, chosen.signal_in_status))
            return ChildResult(None, reason, took, tail)
        return _parse(bytes(answer), took, tail)


def _stage(submission_files: dict[str, bytes], uid: int | None, stack: contextlib.ExitStack) -> Path:
    """The child's staging folder, removed on the way out, holding a copy of the student's files. As root it
    is root's, and the child's gid alone may enter: no other child reads its files."""
    staging = Path(tempfile.mkdtemp(prefix="offrl-child-"))
    stack.callback(remove_tree, staging)
    if uid is not None:
        os.chown(staging, 0, uid)
        os.chmod(staging, 0o750)
    submission = staging / "submission"
    submission.mkdir(mode=0o755)
    for name, content in submission_files.items():
        (submission / name).write_bytes(content)
        os.chmod(submission / name, 0o644)
    return staging


def _end_child(proc: subprocess.Popen, lease) -> None:
    """Every process of the child gone: its process group (bubblewrap's PID namespace dies with it) and, as
    root, every process of its uid."""
    with contextlib.suppress(OSError):
        proc.stdin.close()
    _kill_group(proc)
    if lease is not None:
        isolation.kill_uid(lease.uid)


def _parse(answer: bytes, wall: float, tail: str) -> ChildResult:
    """The answer as JSON data; anything else (deep nesting, huge numbers, bad bytes) is a wrong answer."""
    try:
        payload = json.loads(answer.decode())
    except RecursionError:
        return ChildResult(None, "its answer was nested too deeply to read", wall, tail)
    except Exception:  # noqa: BLE001 - UnicodeDecodeError, JSONDecodeError, ValueError for huge integers
        return ChildResult(None, "its answer was not valid JSON (did something write to the grader's channel?)",
                           wall, tail)
    if not isinstance(payload, dict):
        return ChildResult(None, "its answer was not a JSON object", wall, tail)
    return ChildResult(payload, None, wall, tail)


SERVED_PREFIX = b"ENV "
SERVED_REQUEST_BYTES = 64 * 1024  # a longer request line is refused unread
IMPORT_WORDS = (b"IMPORTING", b"IMPORTED", b"LOADED")


class AnswerChannel:
    """The child's answer channel, read by `thread`. Before its answer the child may write whole lines: how
    importing the student's files goes (child.py: "IMPORTING iql.py", "IMPORTED iql.py", "LOADED"), and with
    `serve`, requests "ENV <JSON object>" (at most SERVED_REQUEST_BYTES), each parsed here and answered on its
    standard input with one line of JSON (`probes.ServedEnv`: the simulator stays in the grader, which counts
    every step). The child is the student's, so an import line only tells which student file (`names`) to blame
    for an import that does not end: a false one costs that student alone. Any other line starts the answer, of
    which a little over `cap` bytes are kept."""
    MAX_IMPORT_LINES = 1000  # a child's imports say far fewer: past these, the next line starts the answer

    def __init__(self, fd: int, cap: int, names=(), serve: Callable[[dict], dict] | None = None, replies=None):
        self.answer = bytearray()
        self.settled = threading.Event()  # every file imported, or the channel closed
        self.running: list[str] = []      # the files whose import began and did not end, innermost last
        self.import_lines = 0
        self._fd, self._cap, self._serve, self._replies = fd, cap, serve, replies
        self._names = {name.encode() for name in names}
        self.thread = threading.Thread(target=self._read, daemon=True)

    def stalled(self) -> str | None:
        return self.running[-1] if self.running else None

    def _read(self) -> None:
        try:
            with os.fdopen(self._fd, "rb") as f:
                while (line := f.readline(SERVED_REQUEST_BYTES)).endswith(b"\n"):
                    if self._serve is not None and line.startswith(SERVED_PREFIX):
                        self.reply(line[len(SERVED_PREFIX):-1])
                    elif not self._note(line):
                        break
                self.answer.extend(line[:self._cap + 1])
                while chunk := f.read(65536):
                    if len(self.answer) <= self._cap:
                        self.answer.extend(chunk)
        finally:
            self.settled.set()
            if self._serve is not None:
                with contextlib.suppress(OSError):
                    self._replies.close()

    def _note(self, line: bytes) -> bool:
        """Take one import line (True), or not (False: the answer starts)."""
        word, _, name = line.rstrip(b"\n").partition(b" ")
        if word not in IMPORT_WORDS or self.import_lines >= self.MAX_IMPORT_LINES:
            return False
        self.import_lines += 1
        if word == b"LOADED":
            self.settled.set()
        elif name in self._names:
            file = name.decode()
            if word == b"IMPORTING":
                self.running.append(file)
            elif file in self.running:  # the innermost import of that name ended
                del self.running[len(self.running) - 1 - self.running[::-1].index(file)]
        return True

    def reply(self, text: bytes) -> None:
        """One request served: `serve`'s reply to the parsed JSON object, or an error the grader words."""
        message = None
        with contextlib.suppress(Exception):  # bad bytes, bad JSON, deep nesting
            message = json.loads(text.decode()) if len(text) <= SERVED_REQUEST_BYTES else None
        reply = {"error": "the request was not a JSON object"}
        if isinstance(message, dict):
            try:
                reply = self._serve(message)
            except Exception:  # noqa: BLE001 - the grader's own failure on a request: an error reply, not a hang
                print(f"serving a child's request failed:\n{traceback.format_exc()}", file=sys.stderr)
                reply = {"error": "the grader could not serve the request"}
        with contextlib.suppress(OSError, ValueError):
            self._replies.write((json.dumps(reply) + "\n").encode())
            self._replies.flush()


def _wait(proc: subprocess.Popen, settled: threading.Event, wall: float, import_seconds: float | None) -> str | None:
    """Wait for the child to end: "import" when its imports did not settle within `import_seconds`, "wall" when
    `wall` seconds passed, None when it ended."""
    start = time.monotonic()
    if import_seconds is not None and not settled.wait(import_seconds):
        return "import"
    try:
        proc.wait(timeout=max(0.0, wall - (time.monotonic() - start)))
    except subprocess.TimeoutExpired:
        return "wall"
    return None


def _kill_group(proc: subprocess.Popen) -> None:
    with contextlib.suppress(OSError):
        os.killpg(proc.pid, signal.SIGKILL)
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(timeout=10)


# The signals whose names the feedback gives, with why the child got them (the limits send these, or a crash);
# any other is "a signal", so that how a child ends tells the feedback no more than one of these few words.
_SIGNAL_REASONS = {signal.SIGXCPU: "CPU time limit", signal.SIGKILL: "killed (memory or CPU limit)",
                   signal.SIGXFSZ: "file size limit (too much output)", signal.SIGSEGV: "crashed (segmentation fault)"}


def _exit_reason(code: int | None, status_carries_signal: bool = False) -> str:
    """The feedback's words for a child that gave no answer. Its exit status is the student's choice (it could
    carry a hidden input), so no number of it is given. `status_carries_signal`: the code is bubblewrap's, which
    reports a child that a signal ended as 128 + the signal (or the child's own exit)."""
    if code is None:
        return "it did not finish"
    if code == 0:
        return "the process exited before answering (exit(0) or os._exit in the submission?)"
    number = -code if code < 0 else code - 128 if status_carries_signal else 0
    why = f"{signal.Signals(number).name}: {_SIGNAL_REASONS[number]}" if number in _SIGNAL_REASONS else None
    if code < 0:
        return f"the process ended by {why or 'a signal'}"
    return "the process exited with a nonzero status before answering" + (f", as one ended by {why}" if why else "")

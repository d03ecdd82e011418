"""Run student code in a child process that cannot hurt the grader, see its secrets, outlive it, or slow
or touch another child.

Every child gets, from the operating system:
- resource limits (setrlimit): CPU seconds, address space, processes, file size, open files, no core dumps;
- a wall-clock timeout, after which its cgroup, its process group and every process of its uid are killed;
- a staging folder written by the grader alone (a copy of the student's files) and a scrubbed environment;
- when the grader is root: a user id of its own, leased so that no other child on the host (of this grader
  or another) holds it while any of its processes lives (`isolation.UidLease`), and cgroups of its own:
  one CPU, a process maximum and a memory maximum for all its processes together, and a kill through the
  cgroup (`isolation.ChildCgroup`, cgroup v2 or v1, whichever the machine has);
- when bubblewrap (`bwrap`) works: new PID, network, IPC and UTS namespaces (no network, no view of other
  processes, and all its processes die with it), a file system holding only the system's read-only
  directories, the Python environment, the kit's package, the two harness files and the student's files
  (read-only); the hidden tests, the reference solutions and the results path are not there at all.
  A seccomp filter (`seccomp.py`) denies keyrings, new namespaces, mounts and ptrace. The writable
  folders are tmpfs inside the sandbox: as root, the working folder is a tmpfs with a size and an inode
  limit mounted in a mount namespace of the child's own, so it vanishes with the child and its cleanup
  cannot fail.

As root with bubblewrap, the child's Python is not started for it: the zygote (`zygote.py`), an interpreter
that imported torch and the harness once for the grader process and never runs student code, forks the
child into the namespaces of the sandbox that bubblewrap made, whose own process (PID 1 there) only waits;
the child then drops to its uid, capabilities and filter as setpriv would have (`OFFRL_NO_ZYGOTE=1`: every
child starts its own Python, as it does where the zygote cannot serve).

Without bubblewrap (Docker's default seccomp profile forbids the namespaces it needs, so Gradescope and most
containers come here; OFFRL_NO_BWRAP=1 forces it, to test this fallback) the child still runs under the
limits and the same seccomp filter (which also denies every socket but AF_UNIX: no network), in its own
session, and as root under its own uid and cgroups, every process of that uid killed when it ends. Its
staging folder is private to its uid (root's, group-readable by the child's gid alone) and holds a copy of
the kit's package and of the harness, so the child needs nothing of the grader's checkout. The rest of the
grader's files are then protected only by their permissions, so the grader refuses to grade until a
probe proves them closed (`exposure`: a child of the harness alone, under a leased uid, tries to read a
canary written beside the reference files, the hidden checks and the results, to list those folders, and
to reach a TCP listener on the loopback); `protect_kit` (`python -m autograder protect`, which Gradescope's
setup.sh runs) sets the permissions. A grader that is not root cannot hide its own files from a child of its
own uid: without bubblewrap it refuses, unless the person running it passes `--unsandboxed`, which the
results then say. The child's Python must be runnable by an unprivileged uid: when the grader's is not (a
Python under root's home), a system Python of the same version runs the child with the environment's
packages, or the child is refused with a clear message. `sandbox_level()` says what holds; the results say
it too.

The answer comes back through a pipe as at most `Limits.answer_bytes` of JSON text; the grader parses it
as data and never unpickles or imports anything the child wrote.
"""

from __future__ import annotations

import contextlib
import json
import os
import resource
import secrets
import select
import shutil
import signal
import socket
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
UNPRIVILEGED_PYTHON_MISSING = ("the grader's sandbox could not start its Python as an unprivileged user; "
                               "please tell the course staff")
CANARY_PREFIX = ".offrl-canary-"
PROTECT_HINT = ("as root, run `python -m autograder protect` in the kit (Gradescope's setup.sh does), keep the "
                "results and the class's submissions in folders only root can read, or grade where bubblewrap can "
                "start")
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
    scratch_inodes: int = 4096          # and its number of files and folders, where the tmpfs is mounted as root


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
    if os.environ.get("OFFRL_NO_BWRAP") == "1" or shutil.which("bwrap") is None:
        return False
    probe = subprocess.run(["bwrap", *_namespace_flags(), "--ro-bind", "/", "/", "--proc", "/proc", "--dev", "/dev",
                            "true"], capture_output=True, timeout=30)
    return probe.returncode == 0


@lru_cache(maxsize=1)
def private_tmpfs_works() -> bool:
    """As root: a tmpfs with size and inode limits can be mounted in a mount namespace of the child's own."""
    if not (is_root() and bwrap_works() and shutil.which("unshare") and shutil.which("mount")):
        return False
    with tempfile.TemporaryDirectory() as folder:
        probe = subprocess.run(_private_tmpfs_prefix(Path(folder), Limits()) + ["true"], capture_output=True,
                               timeout=30)
    return probe.returncode == 0


def sandbox_level() -> str:
    parts = []
    if bwrap_works():
        parts.append("bubblewrap namespaces" + ("" if is_root() else " (user namespace)"))
        parts.append("seccomp filter" if seccomp.supported() else "no seccomp filter (unknown architecture)")
    else:
        parts.append("resource limits and own session (no bubblewrap)")
        parts.append("seccomp filter, no sockets but AF_UNIX" if seccomp.supported()
                     else "no seccomp filter (unknown architecture)")
    if is_root():
        parts += ["leased unprivileged uid", isolation.cgroup_support()]
        if not bwrap_works():
            parts.append("private staged copy of the kit's package; the grader's files proven unreadable")
    else:
        parts.append("UNSANDBOXED: the grader's own uid (not root), by --unsandboxed" if not bwrap_works()
                     else "grader's own uid (not root)")
    if zygote_usable():
        parts.append("children forked by a zygote")
    if private_tmpfs_works():
        parts.append("working folder: private tmpfs with size and inode limits")
    elif bwrap_works():
        parts.append("working folder: tmpfs with a size limit")
    else:
        parts.append("working folder: plain folder")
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


def _private_tmpfs_prefix(mount_point: Path, limits: Limits, uid: int = 0) -> list[str]:
    """A new mount namespace in which a limited tmpfs, owned by `uid`, is mounted on `mount_point`; then
    the command runs there. The mount dies with the namespace: nothing to clean up."""
    options = f"size={limits.scratch_bytes},nr_inodes={limits.scratch_inodes},mode=0700,uid={uid},gid={uid}"
    script = 'mount -t tmpfs -o "$1" offrl-work "$2" && shift 2 && exec "$@"'
    return ["unshare", "--mount", "--propagation", "private", "--", "sh", "-c", script, "sh", options,
            str(mount_point)]


def bwrap_command(inner: list[str], staging: Path, readonly: list[Path], uid: int | None, limits: Limits,
                  seccomp_fd: int | None, hidden: tuple[Path, ...] = ()) -> list[str]:
    """The child's sandbox: the system's folders and `readonly` bound read-only, `hidden` and the simulator's
    packages emptied and closed to the child's uid, the harness, the student's files, a scratch folder."""
    cmd = ["bwrap", *_namespace_flags(), "--die-with-parent", "--new-session"]
    if seccomp_fd is not None:
        cmd += ["--seccomp", str(seccomp_fd)]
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
    if uid is not None and private_tmpfs_works():  # the limited tmpfs of the child's own mount namespace
        cmd += ["--bind", str(staging / "work"), WORK_DIR]
    else:
        cmd += ["--perms", "0777", "--size", str(limits.scratch_bytes), "--tmpfs", WORK_DIR]
    cmd += ["--chdir", WORK_DIR]
    if uid is not None:  # as root, become a real unprivileged user inside the namespaces
        setpriv = shutil.which("setpriv") or "/usr/bin/setpriv"
        inner = [setpriv, f"--reuid={uid}", f"--regid={uid}", "--clear-groups", "--no-new-privs",
                 "--inh-caps=-all", "--bounding-set=-all", *inner]
    return cmd + inner


# ------------------------------------------------------------------- the child's Python, without bubblewrap
def _others_can(path: Path, need: int) -> bool:
    """Every folder above `path` is traversable by others, and `path` has the `need` bits for others."""
    try:
        path = path.resolve()
        for parent in reversed(path.parents):
            if not os.stat(parent).st_mode & stat.S_IXOTH:
                return False
        return os.stat(path).st_mode & need == need
    except OSError:
        return False


def _runnable_by_others(executable: Path, prefix: Path) -> bool:
    stdlib = prefix / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}"
    return _others_can(executable, stat.S_IXOTH) and _others_can(stdlib, stat.S_IROTH | stat.S_IXOTH)


@lru_cache(maxsize=1)
def fallback_python() -> tuple[str, list[str]] | None:
    """(an interpreter an unprivileged uid can run, site folders it must add) for a child without bubblewrap,
    or None when there is none: the environment's packages must be readable by others (the kit's package
    and the harness are copied into the child's staging folder), and the interpreter runnable by them; the
    grader's own when it is, else a system Python of the same version given this environment's packages."""
    site = sorted({sysconfig.get_paths()[k] for k in ("purelib", "platlib")})
    if not all(_others_can(Path(path), stat.S_IROTH | stat.S_IXOTH) for path in site):
        return None
    if _runnable_by_others(Path(sys.executable), Path(sys.base_prefix)):
        return sys.executable, site
    version = f"python{sys.version_info.major}.{sys.version_info.minor}"
    for candidate in (f"/usr/bin/{version}", f"/usr/local/bin/{version}"):
        if Path(candidate).is_file() and _runnable_by_others(Path(candidate), Path(candidate).parents[1]):
            return candidate, site
    return None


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
    """Why the grader must not run student code here, or None: without bubblewrap, a grader that is not root
    (unless `unsandboxed`), or as root, what `exposure` finds a child can reach of `folders` or the network."""
    if bwrap_works():
        return None
    if not is_root():
        return None if unsandboxed else NOT_ROOT_REFUSAL
    return exposure(tuple(sorted({Path(f).resolve() for f in folders if Path(f).is_dir()})))


@lru_cache(maxsize=8)
def exposure(folders: tuple[Path, ...]) -> str | None:
    """As root without bubblewrap: what a child's uid can reach that it must not, tried by a child that runs
    the harness alone (no student code) under a leased uid, as every child runs: the canary file written into
    each folder (or, where none can be written, a file already there), each folder's listing, and a TCP
    listener on the loopback. None when it reaches nothing, else the refusal's words."""
    token = secrets.token_hex(16)
    written, targets = [], []
    listeners = []
    try:
        for folder in folders:
            canary = folder / f"{CANARY_PREFIX}{token}"
            try:
                canary.write_text(token)
                os.chmod(canary, 0o644)  # as a file written with the usual umask would be
                written.append(canary)
                targets.append(str(canary))
            except OSError:
                existing = next((p for p in sorted(folder.iterdir()) if p.is_file() and not p.is_symlink()), None)
                if existing is not None:
                    targets.append(str(existing))
        ports = []
        for family, host in ((socket.AF_INET, "127.0.0.1"), (socket.AF_INET6, "::1")):
            with contextlib.suppress(OSError):
                listener = socket.socket(family, socket.SOCK_STREAM)
                listeners.append(listener)
                listener.bind((host, 0))
                listener.listen(4)
                listener.setblocking(False)
                ports.append([host, listener.getsockname()[1]])
        request = {"access_probe": {"files": targets, "folders": [str(f) for f in folders], "listeners": ports}}
        child = run_child(request, {}, [], Limits(wall_seconds=60))
        accepted = False
        for listener in listeners:
            with contextlib.suppress(OSError):
                listener.accept()[0].close()
                accepted = True
        report = child.payload or {}
        if child.error or report.get("status") != "access":
            return f"the sandbox's probe child gave no report ({child.error or 'no answer'})"
        reached = []
        readable = [str(Path(path).parent) for path in report.get("readable", []) if path in targets]
        listable = [path for path in report.get("listable", []) if path in map(str, folders)]
        for verb, paths in (("read files in", readable), ("list", listable)):
            if paths:
                reached.append(f"{verb} {', '.join(paths)}")
        if accepted or report.get("connected"):
            reached.append("connect to a TCP listener on the loopback")
        if not reached:
            return None
        return f"without bubblewrap, a child's uid could {'; '.join(reached)}: {PROTECT_HINT}"
    finally:
        for canary in written:
            with contextlib.suppress(OSError):
                canary.unlink()
        for listener in listeners:
            listener.close()


def protect_kit(root: Path, python_prefix: Path | None = None) -> list[str]:
    """As root: what `exposure` asks for, in the kit at `root`: every entry of its top level closed to others
    (group and others lose every permission; files only root can read), except the Python environment the
    children run with, which stays readable but for the simulator's packages and an installed copy of the kit's
    (`closed_packages`); `root`
    itself traversable but not listable. Returns what changed."""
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
    """(resource, soft, hard) for every rlimit a child gets, started or forked by the zygote."""
    return [(resource.RLIMIT_CPU, limits.cpu_seconds, limits.cpu_seconds + 5),
            (resource.RLIMIT_AS, limits.memory_bytes, limits.memory_bytes),
            (resource.RLIMIT_FSIZE, limits.file_bytes, limits.file_bytes),
            (resource.RLIMIT_NOFILE, limits.open_files, limits.open_files),
            (resource.RLIMIT_CORE, 0, 0),
            (resource.RLIMIT_NPROC, limits.processes, limits.processes)]


def _prepare(limits: Limits, uid: int | None, cgroup: isolation.ChildCgroup):
    filter_seccomp = seccomp.installer() if not bwrap_works() and seccomp.supported() else None
    limit_list = rlimits(limits)

    def apply():
        os.setsid()
        cgroup.join_self()  # as root, before the uid is dropped
        for which, soft, hard in limit_list:
            resource.setrlimit(which, (soft, hard))
        if uid is not None and not bwrap_works():  # fallback: drop to the child's own user right here
            os.setgroups([])
            os.setgid(uid)
            os.setuid(uid)
        if filter_seccomp is not None:  # fallback: bwrap would load the same filter
            filter_seccomp()
    return apply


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


def run_child(request: dict, submission_files: dict[str, bytes], readonly: list[Path], limits: Limits,
              with_kit: bool = True, serve: Callable[[dict], dict] | None = None) -> ChildResult:
    """Run child.py on `request` with a copy of the student's files; return its parsed JSON answer. As root
    with bubblewrap, the child is forked into its sandbox by the zygote (zygote.py: torch imported once per
    grader process); if the zygote cannot serve, the sandbox starts a Python of its own as everywhere else.
    Not `with_kit`: a child that cannot import the kit's package (the notebooks' exercises), never forked by
    the zygote, which has it imported.

    With `serve`, the grader answers the child while it runs: each line `ENV <JSON object>` the child writes
    on its answer channel, before its answer, goes to `serve` (here, in the grader) and what it returns goes
    back to the child as one line of JSON on its standard input (`probes.ServedEnv`: the simulator stays in
    the grader, which counts every step)."""
    if with_kit and zygote_usable():
        result = _run_child(request, submission_files, readonly, limits, use_zygote=True, serve=serve)
        if result is not None:
            return result
        _ZYGOTE.disable()
    return _run_child(request, submission_files, readonly, limits, use_zygote=False, with_kit=with_kit, serve=serve)


def _run_child(request: dict, submission_files: dict[str, bytes], readonly: list[Path], limits: Limits,
               use_zygote: bool, with_kit: bool = True, serve: Callable[[dict], dict] | None = None
               ) -> ChildResult | None:
    """One child in its sandbox (None: the zygote could not enter it; nothing of the student's ran)."""
    start = time.monotonic()
    with contextlib.ExitStack() as stack:
        lease = stack.enter_context(isolation.lease_uid()) if is_root() else None
        uid = lease.uid if lease else None
        cgroup = stack.enter_context(isolation.ChildCgroup(limits.cpus, limits.processes, limits.memory_bytes, uid))
        staging = Path(tempfile.mkdtemp(prefix="offrl-child-"))
        stack.callback(remove_tree, staging)
        if uid is not None:  # root's, and the child's gid alone may enter: no other child reads its files
            os.chown(staging, 0, uid)
            os.chmod(staging, 0o750)
        submission = staging / "submission"
        submission.mkdir(mode=0o755)
        for name, content in submission_files.items():
            (submission / name).write_bytes(content)
            os.chmod(submission / name, 0o644)
        log_file = stack.enter_context(tempfile.TemporaryFile())
        seccomp_fd = None
        pass_fds: tuple[int, ...] = ()
        status_carries_signal = False  # bubblewrap's exit status for a child that a signal ended: 128 + it
        if bwrap_works():  # only the two harness files are visible, never the rest of autograder/
            work = staging / "work"
            work.mkdir(mode=0o755)
            if seccomp.supported():
                seccomp_fd = seccomp.write_program_fd()
                stack.callback(os.close, seccomp_fd)
                pass_fds = (seccomp_fd,)
            request = {**request, "submission": SUBMISSION_DIR, "infrastructure": str(infrastructure_parent())}
            inner = PLACEHOLDER if use_zygote else [sys.executable, "-I", "-B", f"{HARNESS_DIR}/child.py"]
            status_carries_signal = not use_zygote  # the zygote's waiting process sees the signal itself
            package = infrastructure_parent() / "offrl"
            cmd = bwrap_command(inner, staging, [*python_roots(), *([package] if with_kit else []), *readonly],
                                uid, limits, seccomp_fd, hidden=() if with_kit else (package, *installed_kit_folders()))
            if use_zygote:
                info_read, info_write = os.pipe()
                stack.callback(os.close, info_read)
                cmd[1:1] = ["--as-pid-1", "--info-fd", str(info_write)]  # no process of the child's can end it
                pass_fds += (info_write,)
            if uid is not None and private_tmpfs_works():
                cmd = _private_tmpfs_prefix(work, limits, uid) + cmd
            env_home = WORK_DIR
        else:
            python = fallback_python() if uid is not None else (sys.executable, [])
            if python is None:
                return ChildResult(None, UNPRIVILEGED_PYTHON_MISSING, 0.0, "no Python runnable by others")
            work = staging / "work"
            work.mkdir(mode=0o700)
            if uid is not None:
                os.chown(work, uid, uid)
                stack.callback(remove_owned, uid)  # on the way out, once every process of the uid is killed
            kit, harness = stage_harness(staging, with_kit)
            request = {**request, "submission": str(submission), "infrastructure": str(kit), "site": python[1]}
            cmd = [python[0], "-I", "-B", str(harness / "child.py")]
            env_home = str(work)
        read_end, write_end = os.pipe()
        if not use_zygote:
            cmd.append(str(write_end))
            pass_fds += (write_end,)
        try:
            proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE if use_zygote else log_file,
                                    stderr=log_file, cwd=work, env=scrubbed_env(env_home),
                                    preexec_fn=_prepare(limits, uid, cgroup), pass_fds=pass_fds)
        except OSError:
            os.close(read_end)
            os.close(write_end)
            return ChildResult(None, "the grader's sandbox could not start; please tell the course staff",
                               time.monotonic() - start, "")
        finally:
            if use_zygote:
                os.close(info_write)
        answer = bytearray()
        replies: list = []  # with `serve`: where the reader writes its replies (the child's standard input)
        reader = threading.Thread(target=_drain, args=(read_end, answer, limits.answer_bytes, serve, replies),
                                  daemon=True)
        request_line = (json.dumps({**request, "served": serve is not None}) + "\n").encode()
        if use_zygote:
            child = _ZYGOTE.spawn(proc, info_read, write_end, log_file.fileno(), uid, cgroup, limits, start)
            if child is None:
                os.close(read_end)
                _end_sandbox(proc, cgroup, lease)
                return None
            request_pipe, status_pipe = child
            stack.callback(os.close, status_pipe)
            pipe = open(request_pipe, "wb", buffering=0)
            stack.callback(pipe.close)
            reader.start()
            _send_request(pipe, request_line, serve, replies)
            try:
                code, timed_out = _wait_status(status_pipe, time.monotonic() + limits.wall_seconds)
            except ZygoteFailed as err:
                print(f"zygote: {err}", file=sys.stderr)
                _end_sandbox(proc, cgroup, lease)
                return None
        else:
            os.close(write_end)
            reader.start()
            _send_request(proc.stdin, request_line, serve, replies)
            timed_out = False
            try:
                proc.wait(timeout=limits.wall_seconds)
            except subprocess.TimeoutExpired:
                timed_out = True
            code = proc.returncode
        _end_sandbox(proc, cgroup, lease)
        reader.join(timeout=5)
        wall = time.monotonic() - start
        log_file.seek(0, os.SEEK_END)
        log_file.seek(max(0, log_file.tell() - 4000))
        tail = log_file.read().decode(errors="replace")
        if timed_out:
            return ChildResult(None, f"timed out after {limits.wall_seconds:.0f} s (wall clock)", wall, tail)
        if len(answer) > limits.answer_bytes:
            return ChildResult(None, "its answer was larger than the grader accepts", wall, tail)
        if not answer:
            reason = "killed: memory limit" if cgroup.oom_killed() else _exit_reason(code, status_carries_signal)
            return ChildResult(None, reason, wall, tail)
        return _parse(bytes(answer), wall, tail)


def _end_sandbox(proc: subprocess.Popen, cgroup: isolation.ChildCgroup, lease) -> None:
    """Every process of the child gone: its cgroups, bubblewrap's process group (its PID namespace dies with
    it), every process of its uid."""
    with contextlib.suppress(OSError):
        proc.stdin.close()  # the zygote's placeholder ends on it
    cgroup.kill()
    _kill_group(proc)
    if lease is not None:
        isolation.kill_uid(lease.uid)
    if proc.stdout is not None:
        proc.stdout.close()


# ------------------------------------------------------------------------------------- the zygote
# The sandbox's own process while the zygote's child runs there, as its PID 1 (which no process inside can
# signal): it says when the sandbox is ready and ends when the grader closes its standard input.
PLACEHOLDER = ["/bin/sh", "-c", "echo ready; exec cat > /dev/null"]
NAMESPACES = ("ipc", "uts", "net", "cgroup", "pid", "mnt")  # mount last: setns moves the root there


def zygote_usable() -> bool:
    return is_root() and bwrap_works() and os.environ.get("OFFRL_NO_ZYGOTE") != "1" and not _ZYGOTE.disabled


class Zygote:
    """The grader process's one zygote (zygote.py), started at its first child."""

    def __init__(self):
        self.proc: subprocess.Popen | None = None
        self.sock = None
        self.disabled = False
        self.lock = threading.Lock()

    def disable(self) -> None:
        with self.lock:
            if not self.disabled:
                print("the zygote could not serve: every child starts its own Python", file=sys.stderr)
            self.disabled = True
            if self.sock is not None:
                self.sock.close()

    def _started(self):
        if self.sock is None:
            ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
            self.proc = subprocess.Popen(
                [sys.executable, "-I", "-B", str(HERE / "zygote.py"), str(theirs.fileno()),
                 str(infrastructure_parent())], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                cwd="/", env=scrubbed_env("/"), pass_fds=(theirs.fileno(),), start_new_session=True)
            theirs.close()
            self.sock = ours
        return self.sock

    def spawn(self, proc: subprocess.Popen, info_read: int, channel: int, log: int, uid: int,
              cgroup: isolation.ChildCgroup, limits: Limits, start: float) -> tuple[int, int] | None:
        """Once the sandbox is ready, have the zygote fork the child into it: (the request pipe to write, the
        status pipe to read), or None when the sandbox or the zygote failed (the channel is closed here)."""
        namespaces, request_read, request_write, status_read, status_write = [], -1, -1, -1, -1
        try:
            ready = _readline(proc.stdout.fileno(), start + 30)
            pid = json.loads(os.read(info_read, 4096))["child-pid"] if ready == b"ready\n" else None
            if pid is None:
                return None
            namespaces = [os.open(f"/proc/{pid}/ns/{kind}", os.O_RDONLY) for kind in NAMESPACES]
            request_read, request_write = os.pipe()
            status_read, status_write = os.pipe()
            spec = {"uid": uid, "cgroup_procs": cgroup.procs_files(), "namespaces": list(NAMESPACES),
                    "workdir": WORK_DIR, "env": scrubbed_env(WORK_DIR),
                    "limits": rlimits(limits)}
            with self.lock:
                if self.disabled:
                    return None
                socket.send_fds(self._started(), [json.dumps(spec).encode()],
                                [request_read, channel, log, status_write, *namespaces])
            if _readline(status_read, start + 30) != b"entered\n":
                return None
            result, request_write, status_read = (request_write, status_read), -1, -1
            return result
        except (OSError, ValueError, KeyError):
            return None
        finally:
            for fd in (*namespaces, request_read, status_write, channel, request_write, status_read):
                if fd >= 0:
                    os.close(fd)


_ZYGOTE = Zygote()


def _readline(fd: int, deadline: float) -> bytes:
    """What `fd` says up to its first newline, or before its end or the deadline."""
    line = b""
    while not line.endswith(b"\n"):
        if not select.select([fd], [], [], max(0.0, deadline - time.monotonic()))[0]:
            return line
        chunk = os.read(fd, 1)
        if not chunk:
            return line
        line += chunk
    return line


class ZygoteFailed(Exception):
    """The zygote's child could not be set up: nothing of the student's ran."""


def _wait_status(fd: int, deadline: float) -> tuple[int | None, bool]:
    """(the child's exit code, timed out) from the zygote's status pipe: None when the process that waited
    for the child was killed; ZygoteFailed when the child could not be set up."""
    line = _readline(fd, deadline)
    if line.startswith(b"error"):
        raise ZygoteFailed(line.decode(errors="replace").strip())
    if not line.endswith(b"\n"):
        return None, time.monotonic() >= deadline
    try:
        return int(line.split()[1]), False
    except (IndexError, ValueError):
        return None, False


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


def _send_request(pipe, line: bytes, serve, replies: list) -> None:
    """The request, on the child's standard input; closed after it, unless the grader serves the child (then
    the reader writes its replies there, and the sandbox closes it at the end)."""
    if serve is not None:
        replies.append(pipe)  # before the request: the child's first request may come at once
    with contextlib.suppress(OSError):
        pipe.write(line)
        pipe.flush()
        if serve is None:
            pipe.close()


SERVED_PREFIX = b"ENV "
SERVED_REQUEST_BYTES = 64 * 1024  # a longer request line is refused unread


def _drain(fd: int, into: bytearray, cap: int, serve=None, replies: list | None = None) -> None:
    """The child's answer channel into `into` (up to a little over `cap`). With `serve`, the lines before the
    answer that start with SERVED_PREFIX are requests: each is parsed as JSON here and `serve`'s reply written
    back on `replies[0]`; the first byte of anything else starts the answer, and no request is served after it."""
    serving = serve is not None
    pending = b""
    with os.fdopen(fd, "rb") as f:
        while True:
            chunk = f.read1(65536) if serving else f.read(65536)
            if not chunk:
                break
            if not serving:
                if len(into) <= cap:
                    into.extend(chunk)
                continue
            pending += chunk
            while serving and pending:
                if not (pending.startswith(SERVED_PREFIX) or SERVED_PREFIX.startswith(pending)):
                    serving = False  # the answer begins
                elif b"\n" in pending:
                    line, pending = pending.split(b"\n", 1)
                    _reply(serve, line[len(SERVED_PREFIX):], replies)
                elif len(pending) > SERVED_REQUEST_BYTES:  # no request is this long: the rest is the answer
                    serving = False
                else:
                    break
            if not serving:
                into.extend(pending[:cap + 1])
                pending = b""
    for pipe in replies or ():
        with contextlib.suppress(OSError):
            pipe.close()


def _reply(serve, text: bytes, replies: list) -> None:
    """One request served: `serve`'s reply to the parsed JSON object, or an error the grader words."""
    message = None
    if len(text) <= SERVED_REQUEST_BYTES:
        try:
            message = json.loads(text.decode())
        except Exception:  # noqa: BLE001 - bad bytes, bad JSON, deep nesting
            pass
    reply = {"error": "the request was not a JSON object"}
    if isinstance(message, dict):
        try:
            reply = serve(message)
        except Exception:  # noqa: BLE001 - the grader's own failure on a request: an error reply, not a hang
            print(f"serving a child's request failed:\n{traceback.format_exc()}", file=sys.stderr)
            reply = {"error": "the grader could not serve the request"}
    with contextlib.suppress(OSError, ValueError):
        replies[0].write((json.dumps(reply) + "\n").encode())
        replies[0].flush()


def _kill_group(proc: subprocess.Popen) -> None:
    with contextlib.suppress(OSError):
        os.killpg(proc.pid, signal.SIGKILL)
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(timeout=10)


_SIGNAL_REASONS = {"SIGXCPU": "CPU time limit", "SIGKILL": "killed (memory or CPU limit)",
                   "SIGXFSZ": "file size limit (too much output)", "SIGSEGV": "crashed (segmentation fault)"}


def _signal_name(number: int) -> str | None:
    try:
        return signal.Signals(number).name
    except ValueError:
        return None


def _exit_reason(code: int | None, status_carries_signal: bool = False) -> str:
    """The feedback's words for a child that gave no answer; `status_carries_signal`: the code is
    bubblewrap's, which reports a child that a signal ended as 128 + the signal (or the child's own exit)."""
    if code is None:
        return "it did not finish"
    if code < 0:
        sig = _signal_name(-code)
        if sig is None:
            return "the process ended by a signal"
        return f"the process ended by {sig}: {_SIGNAL_REASONS.get(sig, 'a signal')}"
    if code == 0:
        return "the process exited before answering (exit(0) or os._exit in the submission?)"
    sig = _signal_name(code - 128) if status_carries_signal and code > 128 else None
    if sig is not None:
        return (f"the process exited with status {code} before answering, as one ended by {sig} does: "
                f"{_SIGNAL_REASONS.get(sig, 'a signal')}")
    return f"the process exited with status {code} before answering"

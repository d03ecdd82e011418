"""What the sandbox puts around each child as root: a user id of its own, and a cgroup for its CPU and memory.

`lease_uid()`: a uid in [CHILD_UID_BASE, CHILD_UID_BASE + CHILD_UID_COUNT) that no other lease on this host holds,
in another grader process or thread: it holds flock(LOCK_EX) on the uid's file in a private folder, so the uid is
freed however the grader dies. Acquiring kills what a crashed grader left running as the uid; releasing kills
every process of the uid, also those that left their session. As the uid is the child's alone, RLIMIT_NPROC
bounds its processes together and `kill_uid` ends them all.

`ChildCgroup`: a group made for one child and removed after it, holding a CPU quota and a memory maximum (swap
included) for all its processes together: cgroup v2 where the grader's group or its parent delegates both
controllers, else cgroup v1's cpu and memory hierarchies. Without root (a child of the grader's uid could rewrite
its own limits), or where no hierarchy is writable, there is none, and `level` says so.
"""

from __future__ import annotations

import errno
import fcntl
import logging
import os
import re
import secrets
import signal
import stat
import tempfile
import time
from functools import lru_cache
from pathlib import Path

CHILD_UID_BASE = 61000
CHILD_UID_COUNT = 4000
LOCK_DIRS = (Path("/run/offrl-grader-uids"), Path(tempfile.gettempdir()) / "offrl-grader-uids")  # first that works
GROUP_PREFIX = "offrl-child-"
CPU_PERIOD_US = 100000

log = logging.getLogger(__name__)


def _read(path) -> str | None:
    try:
        with open(path, "rb") as f:
            return f.read().decode(errors="replace").strip()
    except OSError:
        return None


def _write(path, text: str) -> bool:
    try:
        with open(path, "w") as f:
            f.write(text)
        return True
    except OSError:
        return False


# ---------------------------------------------------------------- processes of a uid
def _pids() -> list[int]:
    try:
        return [int(name) for name in os.listdir("/proc") if name.isdigit()]
    except OSError:
        return []


def _status(pid: int) -> dict[str, str]:
    return dict(line.partition(":")[::2] for line in (_read(f"/proc/{pid}/status") or "").splitlines())


def _alive_of(pid: int, uid: int) -> bool:
    """The process runs (a zombie whose threads still run counts) with `uid` as its real or effective uid."""
    fields = _status(pid)
    try:
        ids = [int(word) for word in fields["Uid"].split()[:2]]
        running = fields["State"].split()[0] not in ("Z", "X") or int(fields.get("Threads", "1")) > 1
    except (KeyError, ValueError, IndexError):
        return False
    return uid in ids and running


def processes_of(uid: int) -> list[int]:
    """Pids of the live processes whose real or effective uid is `uid`."""
    return [pid for pid in _pids() if _alive_of(pid, uid)]


def _kill_if_of(pid: int, uid: int) -> None:
    """SIGKILL `pid` if it is still `uid`'s once a pidfd pins it (no pid-reuse race)."""
    try:
        fd = os.pidfd_open(pid)
    except ProcessLookupError:
        return
    except OSError:  # a kernel without pidfds: a plain kill after the check
        fd = None
    try:
        if not _alive_of(pid, uid):
            return
        if fd is None:
            os.kill(pid, signal.SIGKILL)
        else:
            signal.pidfd_send_signal(fd, signal.SIGKILL)
    except OSError:
        pass
    finally:
        if fd is not None:
            os.close(fd)


def kill_uid(uid: int, timeout: float = 5.0) -> bool:
    """SIGKILL every process of `uid` until none is left (True) or `timeout` seconds pass (False)."""
    if uid in (0, os.getuid(), os.geteuid()):
        raise ValueError(f"refusing to kill every process of uid {uid}: root's or the caller's own")
    deadline, pause = time.monotonic() + timeout, 0.005
    while left := processes_of(uid):
        if time.monotonic() > deadline:
            return False
        for pid in left:
            _kill_if_of(pid, uid)
        time.sleep(pause)
        pause = min(pause * 2, 0.1)
    return True


# ---------------------------------------------------------------- uid leases
@lru_cache(maxsize=1)
def lock_dir() -> Path:
    """The private folder of uid lock files (made 0700; refused when another user could tamper with it)."""
    for folder in LOCK_DIRS:
        try:
            os.mkdir(folder, 0o700)
        except FileExistsError:
            pass
        except OSError:  # not writable (not root, read-only): the next one
            continue
        info = os.lstat(folder)
        if not stat.S_ISDIR(info.st_mode) or info.st_uid != os.geteuid() or info.st_mode & 0o022:
            raise RuntimeError(f"refusing uid lock folder {folder}: not a folder owned by uid {os.geteuid()} "
                               "and writable only by it")
        return folder
    raise RuntimeError("no uid lock folder could be made: " + ", ".join(map(str, LOCK_DIRS)))


class UidLease:
    """A child uid held alone on this host until `release()` (or the end of the `with` block)."""

    def __init__(self, uid: int, fd: int):
        self.uid, self._fd, self._owner = uid, fd, os.getpid()

    def release(self) -> None:
        """Kill every process of the uid, then free it; only the process that acquired the lease does this."""
        if self._fd is None or os.getpid() != self._owner:
            return
        try:
            if not kill_uid(self.uid):
                log.warning("processes of uid %d survived the release", self.uid)
        finally:
            _unlock(self._fd)
            self._fd = None

    def __enter__(self) -> UidLease:
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def _unlock(fd: int) -> None:
    fcntl.flock(fd, fcntl.LOCK_UN)  # explicit: a forked copy of the fd must not keep the lock
    os.close(fd)


def lease_uid(first: int | None = None) -> UidLease:
    """A held UidLease, trying `first` first (by default a random uid, so that concurrent graders rarely contend).
    flock locks open files, so two threads of one process exclude each other too."""
    folder = lock_dir()
    start = secrets.randbelow(CHILD_UID_COUNT) if first is None else first - CHILD_UID_BASE
    for step in range(CHILD_UID_COUNT):
        uid = CHILD_UID_BASE + (start + step) % CHILD_UID_COUNT
        if uid in (os.getuid(), os.geteuid()):
            continue
        fd = os.open(folder / str(uid), os.O_RDWR | os.O_CREAT | os.O_CLOEXEC | os.O_NOFOLLOW, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            continue
        try:
            if kill_uid(uid):  # what a grader that died holding this uid left running
                return UidLease(uid, fd)
        except BaseException:
            _unlock(fd)
            raise
        log.warning("uid %d keeps processes that cannot be killed; skipped", uid)
        _unlock(fd)
    raise RuntimeError(f"no free child uid in [{CHILD_UID_BASE}, {CHILD_UID_BASE + CHILD_UID_COUNT})")


# ---------------------------------------------------------------- cgroups
def _unescape(text: str) -> str:
    return re.sub(r"\\([0-7]{3})", lambda m: chr(int(m.group(1), 8)), text)


def own_groups() -> dict[str, tuple[Path, Path]]:
    """"" (cgroup2), "cpu", "memory" -> (its mount point, the grader's own group there), where mounted and
    visible (a group outside what is mounted, as in a container without its own cgroup namespace, is not)."""
    paths = {}
    for line in (_read("/proc/self/cgroup") or "").splitlines():
        _, controllers, path = (line.split(":", 2) + ["", ""])[:3]
        paths.update(dict.fromkeys(controllers.split(","), path))
    found: dict[str, tuple[Path, Path]] = {}
    for line in (_read("/proc/self/mountinfo") or "").splitlines():
        left, _, right = line.partition(" - ")
        fields, tail = left.split(), right.split()
        if len(fields) < 5 or len(tail) < 3 or tail[0] not in ("cgroup", "cgroup2"):
            continue
        root, point = _unescape(fields[3]), Path(_unescape(fields[4]))
        for name in [""] if tail[0] == "cgroup2" else tail[2].split(","):
            inside = os.path.relpath(paths.get(name, "/.."), root)
            if name in ("", "cpu", "memory") and name not in found and not inside.startswith(".."):
                if (point / inside).is_dir():
                    found[name] = (point, (point / inside).resolve())
    return found


def _v2_base(point: Path, own: Path) -> Path | None:
    """Where a v2 group gets cpu and memory. cgroup v2 lets a group enable controllers for its children only
    while it holds no processes (the root excepted), and the grader's group holds the grader: so its own group
    where they are enabled already or it is the root, else its parent where that enables them."""
    if own == point:
        for name in ("cpu", "memory"):
            _write(own / "cgroup.subtree_control", f"+{name}")
    for base in (own, own.parent) if own != point else (own,):
        if {"cpu", "memory"} <= set((_read(base / "cgroup.subtree_control") or "").split()):
            return base
    return None


class ChildCgroup:
    """A group for one child: a CPU quota and a memory maximum for all its processes together."""

    def __init__(self, cpus: float = 1.0, memory_bytes: int = 3 * 1024**3):
        self.name = f"{GROUP_PREFIX}{secrets.token_hex(6)}"
        self.folders: list[Path] = []          # the groups made (v2: one; v1: one per hierarchy)
        self.oom_events: Path | None = None    # the file that counts its memory maximum's kills
        try:
            self.level = self._create(cpus, memory_bytes) if os.geteuid() == 0 else "no cgroups (not root)"
        except Exception as error:  # noqa: BLE001 - an odd mount table never stops grading: no cgroups then
            log.debug("cgroup setup failed: %r", error)
            self.close()
            self.level = "no cgroups (not writable)"
        self._procs = [str(folder / "cgroup.procs") for folder in self.folders]

    def _create(self, cpus: float, memory_bytes: int) -> str:
        quota, memory = str(max(1000, int(cpus * CPU_PERIOD_US))), str(int(memory_bytes))
        own = own_groups()
        base = _v2_base(*own[""]) if "" in own else None
        if base is not None and self._group(base, {"cpu.max": f"{quota} {CPU_PERIOD_US}", "memory.max": memory}):
            _write(self.folders[0] / "memory.swap.max", "0")  # where the kernel counts swap
            self.oom_events = self.folders[0] / "memory.events"
            return "cgroup v2 cpu+memory"
        held = []
        if "cpu" in own and self._group(own["cpu"][1], {"cpu.cfs_period_us": str(CPU_PERIOD_US),
                                                        "cpu.cfs_quota_us": quota}):
            held.append("cpu")
        if "memory" in own and self._group(own["memory"][1], {"memory.limit_in_bytes": memory}):
            _write(self.folders[-1] / "memory.memsw.limit_in_bytes", memory)
            self.oom_events = self.folders[-1] / "memory.oom_control"
            held.append("memory")
        return f"cgroup v1 {'+'.join(held)}" if held else "no cgroups (not writable)"

    def _group(self, base: Path, limits: dict[str, str]) -> bool:
        """A group in `base` with every limit written (else none)."""
        folder = base / self.name
        if folder not in self.folders:  # cpu and memory may share one v1 hierarchy
            try:
                os.mkdir(folder, 0o755)
            except OSError:
                return False
            self.folders.append(folder)
        if all(_write(folder / name, value) for name, value in limits.items()):
            return True
        self._remove(folder)
        return False

    def join_self(self) -> None:
        """Move the calling process into every group: only os calls, safe in a preexec_fn after fork."""
        pid = str(os.getpid()).encode()
        for path in self._procs:
            fd = os.open(path, os.O_WRONLY)
            try:
                os.write(fd, pid)
            finally:
                os.close(fd)

    def oom_killed(self) -> bool:
        """The memory maximum made the kernel kill a process of the group."""
        text = _read(self.oom_events) if self.oom_events else None
        counts = dict(line.split()[:2] for line in (text or "").splitlines() if len(line.split()) > 1)
        return counts.get("oom_kill", "0") != "0"

    def close(self) -> None:
        """Remove every group (its processes are killed by then: `kill_uid`). Never raises."""
        for folder in reversed(self.folders):
            self._remove(folder)
        self._procs = []

    def _remove(self, folder: Path, timeout: float = 2.0) -> None:
        deadline = time.monotonic() + timeout
        while True:
            try:
                os.rmdir(folder)
            except FileNotFoundError:
                pass
            except OSError as error:  # EBUSY while the last processes exit
                if error.errno == errno.EBUSY and time.monotonic() < deadline:
                    time.sleep(0.01)
                    continue
                log.debug("cannot remove %s: %r", folder, error)
            if folder in self.folders:
                self.folders.remove(folder)
            return

    def __enter__(self) -> ChildCgroup:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@lru_cache(maxsize=1)
def cgroup_support() -> str:
    """The `level` a ChildCgroup gets here (a probe group is made and removed; nothing stays)."""
    with ChildCgroup(1.0, 1024**3) as probe:
        return probe.level

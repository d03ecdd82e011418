"""Two pieces of isolation the sandbox puts around each child, as root: a user id of its own, and cgroups.

`lease_uid()`: a user id in [CHILD_UID_BASE, CHILD_UID_BASE + CHILD_UID_COUNT) that no other lease on this host
holds at the same time, in another grader process or another thread. The lease holds flock(LOCK_EX) on the uid's
file in a private lock folder, so the uid is freed however the grader dies. Acquiring kills what a crashed grader
left running as the uid (a uid whose processes cannot be killed is skipped); releasing kills every process of
the uid, also those that left their session, before the lock is dropped.

`ChildCgroup`: groups made for one child and removed after it: a CPU quota for all its processes together, a
maximum number of processes and a memory maximum (swap included), and `kill()`. Per controller it takes cgroup
v2 where the controller can be enabled beside or below the grader's own group, else the v1 hierarchy, always
below the grader's own group so that the grader's limits still cover the child; a controller-less cgroup2 group
still gives cgroup.kill. `level` says what holds. Without root (a child of the grader's uid could rewrite its own
limits) it is a no-op whose `level` says so. The child joins in its preexec step (`join_self`).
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
import threading
import time
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

CHILD_UID_BASE = 61000
CHILD_UID_COUNT = 4000
# (a system folder, the private folders made in it): the first one that can be made holds the uid locks
LOCK_DIRS = ((Path("/run"), ("offrl-grader", "uids")), (Path(tempfile.gettempdir()), ("offrl-grader-uids",)))
GROUP_PREFIX = "offrl-child-"
CPU_PERIOD_US = 100000

log = logging.getLogger(__name__)


# ---------------------------------------------------------------- processes of a uid

def _read(path, binary: bool = False):
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError:
        return None
    return data if binary else data.decode(errors="replace").strip()


def _write(path, text: str) -> bool:
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CLOEXEC)
    except OSError:
        return False
    try:
        os.write(fd, text.encode())
        return True
    except OSError:
        return False
    finally:
        os.close(fd)


def _status(pid: int) -> dict[bytes, bytes] | None:
    data = _read(f"/proc/{pid}/status", binary=True)
    if data is None:
        return None
    fields = {}
    for line in data.splitlines():
        key, _, value = line.partition(b":")
        fields[key] = value.strip()
    return fields


def _alive_of(pid: int, uid: int) -> bool:
    """The process runs (not a zombie, unless threads of it still do) with `uid` as real or effective uid."""
    fields = _status(pid)
    if fields is None:
        return False
    try:
        real, effective = (int(u) for u in fields[b"Uid"].split()[:2])
        state = fields.get(b"State", b"?")[:1]
        threads = int(fields.get(b"Threads", b"1"))
    except (KeyError, ValueError):
        return False
    if uid not in (real, effective):
        return False
    return state not in (b"Z", b"X") or threads > 1


def _pids() -> list[int]:
    try:
        return [int(name) for name in os.listdir("/proc") if name.isdigit()]
    except OSError:
        return []


def processes_of(uid: int) -> list[int]:
    """Pids of the live processes whose real or effective uid is `uid`."""
    return [pid for pid in _pids() if _alive_of(pid, uid)]


def _kill_if(pid: int, check) -> None:
    """SIGKILL `pid` if `check(pid)` still holds once it is pinned by a pidfd (no pid-reuse race)."""
    try:
        fd = os.pidfd_open(pid)
    except ProcessLookupError:
        return
    except (OSError, AttributeError):  # a thread id, an old kernel: plain kill after the check
        fd = None
    try:
        if not check(pid):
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
    deadline = time.monotonic() + timeout
    pause = 0.005
    while True:
        left = processes_of(uid)
        if not left:
            return True
        if time.monotonic() > deadline:
            return False
        for pid in left:
            _kill_if(pid, lambda p: _alive_of(p, uid))
        time.sleep(pause)
        pause = min(pause * 2, 0.1)


# ---------------------------------------------------------------- uid leases

_held: set[int] = set()          # uids leased by this process
_held_lock = threading.Lock()


@lru_cache(maxsize=1)
def lock_dir() -> Path:
    """The private directory of uid lock files (created 0700; refused when another user could tamper with it)."""
    refused = []
    for system, names in LOCK_DIRS:
        if not system.is_dir():
            continue
        parts = [system.joinpath(*names[:i + 1]) for i in range(len(names))]
        try:
            for part in parts:
                try:
                    os.mkdir(part, 0o700)
                except FileExistsError:
                    pass
            unsafe = [part for part in parts if not _private(os.lstat(part))]
        except OSError:  # /run not writable (not root, read-only): the next candidate
            continue
        if not unsafe:
            return parts[-1]
        refused += unsafe
    if refused:
        raise RuntimeError(f"refusing uid lock directory {refused[0]}: not a directory owned by uid "
                           f"{os.geteuid()} and writable only by it")
    raise RuntimeError("no uid lock directory could be created in " + ", ".join(str(d) for d, _ in LOCK_DIRS))


def _private(info: os.stat_result) -> bool:
    return stat.S_ISDIR(info.st_mode) and info.st_uid == os.geteuid() and not info.st_mode & 0o022


class UidLease:
    """A child user id held exclusively on this host until `release()` (or the end of the `with` block)."""

    def __init__(self, first: int | None = None):
        self.first = first  # the uid tried first (default: a random one, so concurrent graders rarely contend)
        self.uid: int | None = None
        self._fd: int | None = None
        self._owner = os.getpid()

    def acquire(self) -> UidLease:
        if self.uid is not None:
            return self
        folder = lock_dir()
        start = (self.first - CHILD_UID_BASE) if self.first is not None else secrets.randbelow(CHILD_UID_COUNT)
        for step in range(CHILD_UID_COUNT):
            uid = CHILD_UID_BASE + (start + step) % CHILD_UID_COUNT
            with _held_lock:
                if uid in _held or uid in (os.getuid(), os.geteuid()):
                    continue
                fd = os.open(folder / str(uid), os.O_RDWR | os.O_CREAT | os.O_CLOEXEC | os.O_NOFOLLOW, 0o600)
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except OSError:
                    os.close(fd)
                    continue
                _held.add(uid)
            try:
                clean = kill_uid(uid)  # leftovers of a grader that died holding this uid
            except BaseException:
                _unlock(uid, fd)
                raise
            if clean:
                self.uid, self._fd, self._owner = uid, fd, os.getpid()
                return self
            log.warning("uid %d keeps processes that cannot be killed; skipped", uid)
            _unlock(uid, fd)
        raise RuntimeError(f"no free child uid in [{CHILD_UID_BASE}, {CHILD_UID_BASE + CHILD_UID_COUNT})")

    def release(self) -> None:
        """Kill every process of the uid, then free it. Only the process that acquired the lease does this."""
        if self.uid is None or os.getpid() != self._owner:
            return
        uid, fd = self.uid, self._fd
        self.uid = self._fd = None
        try:
            if not kill_uid(uid):
                log.warning("processes of uid %d survived the release", uid)
        finally:
            _unlock(uid, fd)

    def __enter__(self) -> UidLease:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()

    def __repr__(self) -> str:
        return f"UidLease(uid={self.uid})"


def _unlock(uid: int, fd: int) -> None:
    with _held_lock:
        try:
            fcntl.flock(fd, fcntl.LOCK_UN)  # explicit: a forked copy of the fd must not keep the lock
        except OSError:
            pass
        os.close(fd)
        _held.discard(uid)


def lease_uid(first: int | None = None) -> UidLease:
    """An acquired UidLease (use it in a `with` block, or call release())."""
    return UidLease(first).acquire()


# ---------------------------------------------------------------- cgroup hierarchies

@dataclass(frozen=True)
class _Mount:
    path: Path                  # mount point
    root: str                   # the part of the hierarchy mounted there
    controllers: frozenset      # v1: bound controllers; v2: empty (see cgroup.controllers)


@dataclass(frozen=True)
class _Mounts:
    v1: tuple                   # _Mount per v1 hierarchy
    v2: _Mount | None


def _unescape(text: str) -> str:
    return re.sub(r"\\([0-7]{3})", lambda m: chr(int(m.group(1), 8)), text)


def _mounts() -> _Mounts:
    v1, v2 = [], None
    for line in (_read("/proc/self/mountinfo") or "").splitlines():
        left, _, right = line.partition(" - ")
        fields, tail = left.split(), right.split()
        if len(fields) < 5 or len(tail) < 3:
            continue
        root, point, fstype, options = _unescape(fields[3]), Path(_unescape(fields[4])), tail[0], tail[2]
        if fstype == "cgroup2" and v2 is None:
            v2 = _Mount(point, root, frozenset())
        elif fstype == "cgroup":
            v1.append(_Mount(point, root, frozenset(options.split(","))))
    return _Mounts(tuple(v1), v2)


def _folder_in(mount: _Mount, path: str) -> Path | None:
    """Where cgroup `path` (as /proc/*/cgroup writes it) lies under `mount`, if it is visible there."""
    root = mount.root.rstrip("/")
    if ".." in path.split("/") or (root and path != root and not path.startswith(root + "/")):
        return None  # outside what is mounted (or outside this cgroup namespace)
    folder = mount.path / path[len(root):].lstrip("/")
    return folder if folder.is_dir() else None


def _own_groups(mounts: _Mounts):
    """(v1 [(mount, own folder)], v2 own folder or None) for this process."""
    v1, v2 = [], None
    for line in (_read("/proc/self/cgroup") or "").splitlines():
        parts = line.split(":", 2)
        if len(parts) != 3:
            continue
        _, controllers, path = parts
        if controllers == "":
            if mounts.v2 is not None:
                v2 = _folder_in(mounts.v2, path)
            continue
        wanted = set(controllers.split(","))
        for mount in mounts.v1:
            if wanted <= mount.controllers:
                folder = _folder_in(mount, path)
                if folder is not None:
                    v1.append((mount, folder))
                    break
    return v1, v2


def _words(path) -> set[str]:
    return set((_read(path) or "").split())


def _v2_bases(mount: _Mount, own: Path, wanted: set[str]) -> list[tuple[Path, set[str]]]:
    """Where a v2 child group could go, best first, with the wanted controllers it gets there. cgroup v2 lets a
    group enable controllers for its children only while it holds no processes (the root excepted), and the
    grader's group holds the grader: so its own group where they are enabled already or it is the root, else a
    sibling under its parent, and at the least a controller-less group below its own, for cgroup.kill."""
    available = wanted & _words(own / "cgroup.controllers")
    if not (own / "cgroup.type").exists():  # the real root: it may enable them
        for name in available - _words(own / "cgroup.subtree_control"):
            _write(own / "cgroup.subtree_control", f"+{name}")
    enabled = available & _words(own / "cgroup.subtree_control")
    if enabled == available or own == mount.path:
        return [(own, enabled)]
    return [(own.parent, available & _words(own.parent / "cgroup.subtree_control")), (own, enabled)]


def _limit_files(v2: bool, cpus, pids, memory_bytes) -> dict[str, list[tuple[str, str, bool]]]:
    """controller -> the (file, value, required) that set its limit in a group of that cgroup version."""
    files = {}
    if cpus is not None:
        quota = max(1000, int(cpus * CPU_PERIOD_US))
        files["cpu"] = ([("cpu.max", f"{quota} {CPU_PERIOD_US}", True)] if v2 else
                        [("cpu.cfs_period_us", str(CPU_PERIOD_US), True), ("cpu.cfs_quota_us", str(quota), True)])
    if pids is not None:
        files["pids"] = [("pids.max", str(int(pids)), True)]
    if memory_bytes is not None:  # swap counted in, where the kernel counts it: no escape into swap
        memory = str(int(memory_bytes))
        files["memory"] = ([("memory.max", memory, True), ("memory.swap.max", "0", False)] if v2 else
                           [("memory.limit_in_bytes", memory, True), ("memory.memsw.limit_in_bytes", memory, False)])
    return files


def _set_limit(folder: Path, files: list[tuple[str, str, bool]]) -> bool:
    return all(_write(folder / name, value) for name, value, required in files if required or (folder / name).exists())


# ---------------------------------------------------------------- child cgroups

class ChildCgroup:
    """cgroups for one child: CPU quota, process and memory maximum, and a kill that ends all its processes."""

    def __init__(self, cpus: float | None = 1.0, pids: int | None = 64, memory_bytes: int | None = None,
                 uid: int | None = None):
        self.name = f"{GROUP_PREFIX}{'' if uid is None else f'{uid}-'}{secrets.token_hex(4)}"
        self.controllers: frozenset[str] = frozenset()  # the limits that hold: cpu, memory, pids
        self._dirs: list[Path] = []      # groups made, in creation order
        self._v1: dict[str, Path] = {}   # controller -> its v1 group
        self._v2: Path | None = None
        try:
            reason = self._create(cpus, pids, memory_bytes)
        except Exception as error:  # never let an odd mount table stop grading: no cgroups then
            log.debug("cgroup setup failed: %r", error)
            self.close()
            reason = "not writable"
        self._procs = [str(folder / "cgroup.procs") for folder in self._dirs]
        self.level = self._describe() if self._dirs else f"no cgroups ({reason})"

    def _create(self, cpus, pids, memory_bytes) -> str:
        if os.geteuid() != 0:  # a child of the grader's own uid could rewrite limits in groups it made
            return "not root"
        mounts = _mounts()
        if not mounts.v1 and mounts.v2 is None:
            return "none mounted"
        v1_own, v2_own = _own_groups(mounts)
        held: set[str] = set()
        if v2_own is not None:
            files = _limit_files(True, cpus, pids, memory_bytes)
            for base, enabled in _v2_bases(mounts.v2, v2_own, set(files)):
                self._v2 = self._mkdir(base)
                if self._v2 is not None:
                    held = {c for c in enabled if _set_limit(self._v2, files[c])}
                    break
        files = _limit_files(False, cpus, pids, memory_bytes)
        for mount, own in v1_own:
            useful = mount.controllers & (set(files) - held)
            folder = self._mkdir(own) if useful else None
            if folder is None:
                continue
            got = {c for c in useful if _set_limit(folder, files[c])}
            if not got:
                self._rmdir(folder)
            self._v1.update(dict.fromkeys(got, folder))
            held |= got
        self.controllers = frozenset(held)
        return "not writable"

    def _mkdir(self, base: Path) -> Path | None:
        folder = base / self.name
        try:
            os.mkdir(folder, 0o755)
        except OSError:
            return None
        self._dirs.append(folder)
        return folder

    def _describe(self) -> str:
        order = ("cpu", "memory", "pids")
        v1 = [c for c in order if c in self._v1]
        v2 = [c for c in order if c in self.controllers and c not in self._v1]
        parts = [f"cgroup v{n} " + "+".join(names) for n, names in ((1, v1), (2, v2)) if names]
        kill = "cgroup2" if self._v2 is not None and (self._v2 / "cgroup.kill").exists() else "signals"
        return ", ".join([*(parts or ["cgroups without limits"]), f"kill via {kill}"])

    def join_self(self) -> None:
        """Move the calling process into every group: only os calls, safe in a preexec_fn after fork."""
        pid = str(os.getpid()).encode()
        for path in self._procs:
            fd = os.open(path, os.O_WRONLY)
            try:
                os.write(fd, pid)
            finally:
                os.close(fd)

    def pids(self) -> list[int]:
        """Pids (and thread ids, in v1) of every task in the groups."""
        found: set[int] = set()
        for folder in self._dirs:
            for name in ("cgroup.procs", "tasks"):
                found.update(int(word) for word in (_read(folder / name) or "").split())
        return sorted(found)

    def oom_killed(self) -> bool:
        """The memory maximum made the kernel kill a process of the group."""
        if "memory" in self._v1:
            text = _read(self._v1["memory"] / "memory.oom_control")
        elif self._v2 is not None and "memory" in self.controllers:
            text = _read(self._v2 / "memory.events")
        else:
            return False
        counts = dict(line.partition(" ")[::2] for line in (text or "").splitlines())
        return counts.get("oom_kill", "0").strip() not in ("", "0")

    def _member(self, pid: int) -> bool:
        text = _read(f"/proc/{pid}/cgroup") or ""
        return any(line.endswith("/" + self.name) for line in text.splitlines())

    def kill(self, timeout: float = 5.0) -> bool:
        """SIGKILL every process in the groups (cgroup.kill where cgroup2 has it, and each one it lists, pinned by
        a pidfd) until they are empty (True) or `timeout` passes (False)."""
        deadline = time.monotonic() + timeout
        while left := self.pids():
            if time.monotonic() > deadline:
                return False
            if self._v2 is not None:
                _write(self._v2 / "cgroup.kill", "1")
            for pid in left:
                _kill_if(pid, self._member)
            time.sleep(0.005)
        return True

    def close(self) -> None:
        """Kill what is left, then remove every group. Never raises."""
        try:
            self.kill()
        except Exception as error:
            log.debug("cgroup kill failed: %r", error)
        for folder in reversed(self._dirs):
            self._rmdir(folder)
        self._dirs, self._v1, self._v2, self._procs = [], {}, None, []

    def _rmdir(self, folder: Path, timeout: float = 2.0) -> None:
        deadline = time.monotonic() + timeout
        while True:
            try:
                os.rmdir(folder)
            except FileNotFoundError:
                pass
            except OSError as error:  # EBUSY while the last tasks are exiting
                if error.errno == errno.EBUSY and time.monotonic() < deadline:
                    time.sleep(0.01)
                    continue
                log.debug("cannot remove %s: %r", folder, error)
                return
            if folder in self._dirs:
                self._dirs.remove(folder)
            return

    def __enter__(self) -> ChildCgroup:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"ChildCgroup({self.name!r}, {self.level!r})"


@lru_cache(maxsize=1)
def cgroup_support() -> str:
    """The `level` a ChildCgroup gets here (a probe group is made and removed; nothing stays)."""
    with ChildCgroup(cpus=1.0, pids=64, memory_bytes=1024**3) as probe:
        return probe.level

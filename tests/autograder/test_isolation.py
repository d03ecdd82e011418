"""autograder.isolation: host-unique child uids, and per-child cgroups that limit and kill."""

import contextlib
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from autograder import isolation, sandbox
from autograder.isolation import ChildCgroup, kill_uid, lease_uid, processes_of
from support import ROOT

SETPRIV = shutil.which("setpriv") or "/usr/bin/setpriv"
BUSY = "import os\n[os.fork() for _ in range(3)]\nwhile True: pass"  # 8 busy processes
MADE: list[str] = []  # names of every group the tests make, checked at the end

pytestmark = pytest.mark.needs_root  # child uids and cgroups


def as_uid(uid: int, *cmd: str) -> list[str]:
    return [SETPRIV, f"--reuid={uid}", f"--regid={uid}", "--clear-groups", *cmd]


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state not in ("Z", "X")


def wait_for(condition, timeout=5.0):
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def cgroup(**limits) -> ChildCgroup:
    group = ChildCgroup(**limits)
    MADE.append(group.name)
    if group.level.startswith("no cgroups"):
        pytest.skip(f"cgroups are not writable here: {group.level}")
    return group


def needs(group: ChildCgroup, controller: str):
    if controller not in group.controllers:
        group.close()
        pytest.skip(f"no {controller} controller here ({group.level})")


# ---------------------------------------------------------------- uid leases

def test_threads_never_share_a_uid():
    first = isolation.CHILD_UID_BASE + 100
    barrier, leases, lock = threading.Barrier(12), [], threading.Lock()

    def take():
        barrier.wait()
        lease = lease_uid(first=first)
        with lock:
            leases.append(lease)

    threads = [threading.Thread(target=take) for _ in range(12)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    uids = [lease.uid for lease in leases]
    try:
        assert len(uids) == 12 and len(set(uids)) == 12
        assert all(isolation.CHILD_UID_BASE <= uid < isolation.CHILD_UID_BASE + isolation.CHILD_UID_COUNT
                   for uid in uids)
    finally:
        for lease in leases:
            lease.release()
    with lease_uid(first=first) as again:  # released: free again
        assert again.uid == first


def test_processes_never_share_a_uid_and_a_dead_holder_frees_it():
    first = isolation.CHILD_UID_BASE + 200
    code = ("import sys; from autograder.isolation import lease_uid\n"
            f"lease = lease_uid(first={first}); print(lease.uid, flush=True); sys.stdin.read()")
    with lease_uid(first=first) as mine:
        holders = [subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdin=subprocess.PIPE,
                                    stdout=subprocess.PIPE, text=True) for _ in range(2)]
        try:
            theirs = [int(holder.stdout.readline()) for holder in holders]
            assert len({mine.uid, *theirs}) == 3
            holders[0].kill()  # a grader that dies holding a uid frees it
            holders[0].wait(timeout=10)
            with lease_uid(first=theirs[0]) as taken:
                assert taken.uid == theirs[0]
        finally:
            for holder in holders:
                holder.kill()
                holder.wait(timeout=10)


def test_acquire_kills_what_a_crashed_grader_left():
    uid = isolation.CHILD_UID_BASE + 300
    leftover = subprocess.Popen(as_uid(uid, "sleep", "60"))
    try:
        assert wait_for(lambda: leftover.pid in processes_of(uid))
        with lease_uid(first=uid) as lease:
            assert lease.uid == uid
            assert leftover.wait(timeout=5) == -9
            assert processes_of(uid) == []
    finally:
        leftover.kill()
        leftover.wait()


def test_release_kills_processes_that_left_their_session():
    lease = lease_uid()
    uid = lease.uid
    # a double fork into a new session: not in the child's process group, not its descendant any more
    subprocess.run(as_uid(uid, "sh", "-c", "(setsid sleep 60 &); (setsid sh -c 'sleep 60 & sleep 60' &)"),
                   check=True, timeout=10)
    assert wait_for(lambda: len(processes_of(uid)) >= 3)
    escaped = processes_of(uid)
    assert all(os.getsid(pid) != os.getsid(0) for pid in escaped)
    lease.release()
    assert processes_of(uid) == [] and not any(alive(pid) for pid in escaped)
    assert kill_uid(uid)  # nothing left to kill


def test_process_scan_survives_vanishing_and_garbled_processes(monkeypatch):
    fake = {1: None, 2: {b"Uid": b"garbled"}, 3: {b"State": b"S"}, 4: {b"Uid": b"61999 61999 61999 61999",
                                                                   b"State": b"Z (zombie)", b"Threads": b"1"}}
    monkeypatch.setattr(isolation, "_pids", lambda: list(fake))
    monkeypatch.setattr(isolation, "_status", fake.get)
    assert processes_of(61999) == [] and kill_uid(61999, timeout=0.1)


def test_lock_dir_is_private(tmp_path, monkeypatch):
    monkeypatch.setattr(isolation, "LOCK_DIRS", ((tmp_path, ("made", "uids")),))
    assert isolation.lock_dir.__wrapped__() == tmp_path / "made" / "uids"
    assert (tmp_path / "made" / "uids").stat().st_mode & 0o777 == 0o700
    for bad in (lambda d: d.chmod(0o777), lambda d: os.chown(d, 12345, 12345)):
        (tmp_path / "bad").mkdir()
        bad(tmp_path / "bad")
        monkeypatch.setattr(isolation, "LOCK_DIRS", ((tmp_path, ("bad",)),))
        with pytest.raises(RuntimeError, match="refusing"):
            isolation.lock_dir.__wrapped__()
        (tmp_path / "bad").rmdir()


# ---------------------------------------------------------------- cgroups

def cpu_seconds(group: ChildCgroup) -> float:
    """CPU time used so far by the processes in the group, as /proc/PID/stat counts it (utime + stime)."""
    ticks = 0
    for pid in group.pids():
        with contextlib.suppress(OSError):
            ticks += sum(int(f) for f in Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[11:13])
    return ticks / os.sysconf("SC_CLK_TCK")


def test_cpu_quota_holds_for_all_processes_together():
    group = cgroup(cpus=1.0, pids=64)
    needs(group, "cpu")
    busy = subprocess.Popen([sys.executable, "-c", BUSY], preexec_fn=group.join_self)
    try:
        assert wait_for(lambda: len(group.pids()) >= 8)
        time.sleep(0.3)
        used, start = cpu_seconds(group), time.monotonic()
        time.sleep(2.0)
        rate = (cpu_seconds(group) - used) / (time.monotonic() - start)
        assert 0.25 < rate <= 1.1, f"8 busy processes used {rate:.2f} CPUs under a 1-CPU quota"
    finally:
        assert group.kill()
        busy.wait(timeout=5)
        group.close()


def test_fork_swarm_stops_at_pids_max():
    group = cgroup(pids=16)
    needs(group, "pids")
    swarm = ("import os, time\nn = 0\ntry:\n    while n < 500:\n        if os.fork() == 0:\n"
             "            time.sleep(60)\n            os._exit(0)\n        n += 1\n"
             "except OSError as e:\n    print(n, e.errno, flush=True)\ntime.sleep(60)")
    proc = subprocess.Popen([sys.executable, "-c", swarm], preexec_fn=group.join_self, stdout=subprocess.PIPE,
                            text=True)
    try:
        forked, code = (int(word) for word in proc.stdout.readline().split())
        assert forked <= 15 and code == 11  # EAGAIN
        assert len(group.pids()) <= 16
    finally:
        assert group.kill()
        proc.wait(timeout=5)
        group.close()


def test_memory_hog_is_killed_by_the_cgroup():
    group = cgroup(memory_bytes=256 * 1024**2)
    needs(group, "memory")
    hog = "chunks = [b'x' * (64 << 20) for _ in range(32)]\nprint('survived 2 GiB')"  # touched, not just mapped
    proc = subprocess.run([sys.executable, "-c", hog], preexec_fn=group.join_self, capture_output=True,
                          text=True, timeout=60)
    try:
        assert proc.returncode == -9 and "survived" not in proc.stdout
        assert group.oom_killed()
    finally:
        group.close()


@pytest.mark.parametrize("method", ["best", "signals"])
def test_kill_ends_every_process_also_setsid_and_double_forked(method):
    lease = lease_uid()
    group = cgroup(cpus=1.0, pids=64, uid=lease.uid)
    if method == "signals":  # the way used where cgroup.kill (kernel 5.14+, cgroup2) is missing
        group._v2 = None

    def child():
        group.join_self()
        os.setgroups([])
        os.setgid(lease.uid)
        os.setuid(lease.uid)

    script = ("(setsid sleep 60 &); (setsid sh -c 'sleep 60 & sleep 60 & wait' &);"
              "(setsid sh -c 'while :; do sleep 60 & done' &); sleep 60")  # the last forks as fast as it can
    proc = subprocess.Popen(["sh", "-c", script], preexec_fn=child, start_new_session=True)
    try:
        assert wait_for(lambda: len(group.pids()) >= 12)
        inside = group.pids()
        assert group.kill()
        assert group.pids() == [] and not any(alive(pid) for pid in inside)
        assert processes_of(lease.uid) == []
        assert proc.wait(timeout=5) == -9
    finally:
        group.close()
        lease.release()


def test_groups_are_removed_and_join_fails_closed():
    group = cgroup(cpus=0.5, pids=8, memory_bytes=64 * 1024**2)
    files = list(group._procs)
    assert files and all(Path(f).exists() for f in files)
    os.rmdir(Path(files[0]).parent)  # a group gone: a child that cannot join fails rather than run unconfined
    with pytest.raises(subprocess.SubprocessError):
        subprocess.run([sys.executable, "-c", "pass"], preexec_fn=group.join_self)
    group.close()
    assert not any(Path(f).parent.exists() for f in files)
    assert group._procs == [] and group.kill()


def test_without_root_it_is_a_noop():
    uid = isolation.CHILD_UID_BASE + 400
    code = ("from autograder.isolation import ChildCgroup, cgroup_support\n"
            "g = ChildCgroup(memory_bytes=1 << 30); g.join_self(); g.kill(); g.close()\n"
            "print(g.level, '|', cgroup_support(), '|', g._procs)")
    out = subprocess.run(as_uid(uid, sys.executable, "-I", "-c", f"import sys; sys.path.insert(0, {str(ROOT)!r})\n"
                                + code), capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "no cgroups (not root) | no cgroups (not root) | []"


def fake_v2(tmp_path, own_rel, controllers, subtree, root_subtree="", real_root=False):
    """A cgroup2 tree in files: the mount at tmp_path/cg, the grader's group at own_rel."""
    mount = tmp_path / "cg"
    own = mount / own_rel if own_rel else mount
    own.mkdir(parents=True)
    (own / "cgroup.controllers").write_text(controllers)
    (own / "cgroup.subtree_control").write_text(subtree)
    if not real_root:
        (own / "cgroup.type").write_text("domain")
    if own != mount:
        (own.parent / "cgroup.subtree_control").write_text(root_subtree)
    return isolation._Mount(mount, "/", frozenset()), own


def test_v2_placement_respects_no_internal_processes(tmp_path):
    wanted = {"cpu", "memory", "pids"}
    mount, own = fake_v2(tmp_path / "a", "", "cpu memory pids io", "cpu memory pids", real_root=True)
    assert isolation._v2_bases(mount, own, wanted) == [(own, wanted)]  # the root enables them
    mount, own = fake_v2(tmp_path / "b", "grader.scope", "cpu memory pids", "", "cpu memory pids")
    assert isolation._v2_bases(mount, own, wanted) == [(own.parent, wanted), (own, set())]  # a sibling
    mount, own = fake_v2(tmp_path / "c", "", "cpu memory", "")  # a container's namespace root, holding processes
    assert isolation._v2_bases(mount, own, wanted) == [(own, set())]  # kill only
    mount, own = fake_v2(tmp_path / "d", "", "hugetlb", "", real_root=True)  # this kind of machine's unified mount
    assert isolation._v2_bases(mount, own, wanted) == [(own, set())]


@pytest.mark.parametrize("v1, v2, files, level", [
    (set(), {"cpu", "memory", "pids"}, ["cgroup.kill"], "cgroup v2 cpu+memory+pids, kill via cgroup2"),
    (set(), {"cpu", "pids"}, [], "cgroup v2 cpu+pids, kill via signals"),
    ({"cpu", "memory", "pids"}, set(), ["cgroup.kill"], "cgroup v1 cpu+memory+pids, kill via cgroup2"),
    ({"cpu"}, {"memory"}, [], "cgroup v1 cpu, cgroup v2 memory, kill via signals"),
    (set(), set(), ["cgroup.kill"], "cgroups without limits, kill via cgroup2"),
])
def test_level_says_which_limits_hold(tmp_path, v1, v2, files, level):
    group = ChildCgroup.__new__(ChildCgroup)
    group._v1 = {c: tmp_path for c in v1}
    group._v2 = tmp_path / "v2"
    group._v2.mkdir()
    for name in files:
        (group._v2 / name).write_text("")
    group.controllers = frozenset(v1 | v2)
    assert group._describe() == level


def test_level_names_what_holds():
    level = isolation.cgroup_support()
    with ChildCgroup(cpus=1.0, pids=64, memory_bytes=1024**3) as group:
        MADE.append(group.name)
        assert group.level == level
    if Path("/sys/fs/cgroup/memory").is_dir() and os.access("/sys/fs/cgroup/memory", os.W_OK):
        assert level.startswith("cgroup v1 cpu+memory+pids")


def test_no_group_is_left_behind():
    """Last: every group these tests made is gone, in every hierarchy."""
    mounts = isolation._mounts()
    left = []
    for mount in [*mounts.v1, *([mounts.v2] if mounts.v2 else [])]:
        for folder, subdirs, _ in os.walk(mount.path):
            left += [os.path.join(folder, d) for d in subdirs if d in MADE]
    assert MADE and left == []


def test_an_exit_status_that_bubblewrap_gives_a_signal_names_the_signal():
    assert sandbox._exit_reason(-11) == "the process ended by SIGSEGV: crashed (segmentation fault)"
    assert sandbox._exit_reason(137, True) == ("the process exited with status 137 before answering, as one ended "
                                               "by SIGKILL does: killed (memory or CPU limit)")
    assert sandbox._exit_reason(137) == "the process exited with status 137 before answering"  # the child's own
    assert sandbox._exit_reason(3, True) == "the process exited with status 3 before answering"
    assert sandbox._exit_reason(200, True) == "the process exited with status 200 before answering"  # no signal 72
    assert "exit(0)" in sandbox._exit_reason(0) and sandbox._exit_reason(None) == "it did not finish"

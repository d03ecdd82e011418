"""autograder.isolation: host-unique child uids that bound and end a child's processes, and per-child
cgroups for its CPU and memory."""

import contextlib
import os
import resource
import shutil
import signal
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
    if controller not in group.level.rpartition(" ")[2].split("+"):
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


def test_kill_uid_ends_a_process_that_signals_every_process_of_its_uid():
    """A process of the uid that sends SIGKILL to every process the uid may signal, as fast as it can, in a new
    session: a killer that ran as the uid would be killed by it; kill_uid, sent by root, ends it."""
    lease = lease_uid()
    uid = lease.uid
    try:
        subprocess.run(as_uid(uid, "sh", "-c", "(setsid sh -c 'while :; do kill -9 -1; done' &)"), timeout=10)
        assert wait_for(lambda: len(processes_of(uid)) == 1)
        killer = processes_of(uid)
    finally:
        lease.release()
    assert processes_of(uid) == [] and not any(alive(pid) for pid in killer)


def test_process_scan_survives_vanishing_and_garbled_processes(monkeypatch):
    fake = {1: {}, 2: {"Uid": "garbled"}, 3: {"State": "S"}, 4: {"Uid": "61999 61999 61999 61999",
                                                              "State": "Z (zombie)", "Threads": "1"}}
    monkeypatch.setattr(isolation, "_pids", lambda: list(fake))
    monkeypatch.setattr(isolation, "_status", fake.get)
    assert processes_of(61999) == [] and kill_uid(61999, timeout=0.1)


def test_lock_dir_is_private(tmp_path, monkeypatch):
    monkeypatch.setattr(isolation, "LOCK_DIRS", (tmp_path / "missing" / "uids", tmp_path / "uids"))
    assert isolation.lock_dir.__wrapped__() == tmp_path / "uids"  # the first that can be made
    assert (tmp_path / "uids").stat().st_mode & 0o777 == 0o700
    for bad in (lambda d: d.chmod(0o777), lambda d: os.chown(d, 12345, 12345)):
        (tmp_path / "bad").mkdir()
        bad(tmp_path / "bad")
        monkeypatch.setattr(isolation, "LOCK_DIRS", (tmp_path / "bad",))
        with pytest.raises(RuntimeError, match="refusing"):
            isolation.lock_dir.__wrapped__()
        (tmp_path / "bad").rmdir()


def test_nproc_stops_a_fork_swarm_of_the_uid_and_kill_uid_ends_every_process():
    """RLIMIT_NPROC counts the uid's processes, and the uid is the child's alone: together they stop at the
    limit, however they fork; kill_uid then ends them all, also in new sessions and forking as fast as they can."""
    swarm = "i=0; while [ $i -lt 100 ]; do (setsid sleep 60 &) 2>/dev/null; i=$((i+1)); done; sleep 60"
    with lease_uid() as lease:
        proc = subprocess.Popen(as_uid(lease.uid, "sh", "-c", swarm), start_new_session=True,
                                preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_NPROC, (16, 16)))
        try:
            assert wait_for(lambda: len(processes_of(lease.uid)) >= 12)
            time.sleep(0.5)
            assert len(processes_of(lease.uid)) <= 16
            loop = subprocess.run(as_uid(lease.uid, "sh", "-c", "(setsid sh -c 'while :; do sleep 60 & done' &)"))
            inside = processes_of(lease.uid)
            assert kill_uid(lease.uid)
            assert processes_of(lease.uid) == [] and not any(alive(pid) for pid in inside) and loop.returncode == 0
            assert proc.wait(timeout=5) == -9
        finally:
            proc.kill()
            proc.wait()


# ---------------------------------------------------------------- cgroups
def members(group: ChildCgroup) -> list[int]:
    return sorted({int(word) for folder in group.folders for word in (folder / "cgroup.procs").read_text().split()})


def cpu_seconds(group: ChildCgroup) -> float:
    """CPU time used so far by the processes in the group, as /proc/PID/stat counts it (utime + stime)."""
    ticks = 0
    for pid in members(group):
        with contextlib.suppress(OSError):
            ticks += sum(int(f) for f in Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[11:13])
    return ticks / os.sysconf("SC_CLK_TCK")


def test_cpu_quota_holds_for_all_processes_together():
    group = cgroup(cpus=1.0)
    needs(group, "cpu")
    busy = subprocess.Popen([sys.executable, "-c", BUSY], preexec_fn=group.join_self, start_new_session=True)
    try:
        assert wait_for(lambda: len(members(group)) >= 8)
        time.sleep(0.3)
        used, start = cpu_seconds(group), time.monotonic()
        time.sleep(2.0)
        rate = (cpu_seconds(group) - used) / (time.monotonic() - start)
        assert 0.25 < rate <= 1.1, f"8 busy processes used {rate:.2f} CPUs under a 1-CPU quota"
    finally:
        os.killpg(busy.pid, signal.SIGKILL)
        busy.wait(timeout=5)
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


def test_groups_are_removed_and_join_fails_closed():
    group = cgroup(cpus=0.5, memory_bytes=64 * 1024**2)
    folders = list(group.folders)
    assert folders and all(folder.is_dir() for folder in folders)
    os.rmdir(folders[0])  # a group gone: a child that cannot join fails rather than run unconfined
    with pytest.raises(subprocess.SubprocessError):
        subprocess.run([sys.executable, "-c", "pass"], preexec_fn=group.join_self)
    group.close()
    assert not any(folder.exists() for folder in folders) and group.folders == []


def test_without_root_it_is_a_noop():
    uid = isolation.CHILD_UID_BASE + 400
    code = ("from autograder.isolation import ChildCgroup, cgroup_support\n"
            "g = ChildCgroup(memory_bytes=1 << 30); g.join_self(); g.close()\n"
            "print(g.level, '|', cgroup_support(), '|', g.folders)")
    out = subprocess.run(as_uid(uid, sys.executable, "-I", "-c", f"import sys; sys.path.insert(0, {str(ROOT)!r})\n"
                                + code), capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "no cgroups (not root) | no cgroups (not root) | []"


def fake_tree(tmp_path, subtree: dict[str, str]) -> None:
    """Folders standing in for cgroup hierarchies: relative path -> its cgroup.subtree_control."""
    for relative, controllers in subtree.items():
        (tmp_path / relative).mkdir(parents=True, exist_ok=True)
        (tmp_path / relative / "cgroup.subtree_control").write_text(controllers)


@pytest.mark.parametrize("groups, level, files", [
    ({"": ("v2", "v2/slice/grader.scope")}, "cgroup v2 cpu+memory",  # a sibling below the delegating parent
     {"v2/slice/G/cpu.max": "50000 100000", "v2/slice/G/memory.max": "268435456", "v2/slice/G/memory.swap.max": "0"}),
    ({"": ("v2", "v2/own"), "cpu": ("cpu", "cpu/own"), "memory": ("mem", "mem/own")}, "cgroup v1 cpu+memory",
     {"cpu/own/G/cpu.cfs_quota_us": "50000", "mem/own/G/memory.limit_in_bytes": "268435456"}),  # v2 not delegated
    ({"cpu": ("both", "both/own"), "memory": ("both", "both/own")}, "cgroup v1 cpu+memory",  # one hierarchy
     {"both/own/G/cpu.cfs_period_us": "100000", "both/own/G/memory.memsw.limit_in_bytes": "268435456"}),
    ({"": ("v2", "v2")}, "no cgroups (not writable)", {}),  # this kind of machine's unified mount: no controllers
])
def test_groups_go_where_the_hierarchies_allow(tmp_path, monkeypatch, groups, level, files):
    fake_tree(tmp_path, {"v2": "", "v2/slice": "cpu memory pids", "v2/slice/grader.scope": "", "v2/own": "memory",
                         "cpu/own": "", "mem/own": "", "both/own": ""})
    monkeypatch.setattr(isolation, "own_groups",
                        lambda: {name: (tmp_path / point, tmp_path / own) for name, (point, own) in groups.items()})
    group = ChildCgroup(cpus=0.5, memory_bytes=256 * 1024**2)
    assert group.level == level
    for relative, text in files.items():
        assert (tmp_path / relative.replace("/G/", f"/{group.name}/")).read_text() == text
    for file in [file for folder in group.folders for file in folder.iterdir()]:
        file.unlink()  # cgroupfs removes a group with its files; these are plain folders
    group.close()
    assert not list(tmp_path.rglob(f"{isolation.GROUP_PREFIX}*"))


def test_level_names_what_holds():
    level = isolation.cgroup_support()
    with ChildCgroup(cpus=1.0, memory_bytes=1024**3) as group:
        MADE.append(group.name)
        assert group.level == level
    if Path("/sys/fs/cgroup/memory").is_dir() and os.access("/sys/fs/cgroup/memory", os.W_OK):
        assert level == "cgroup v1 cpu+memory"


def test_no_group_is_left_behind():
    """Last: every group these tests made is gone, in every hierarchy."""
    left = []
    for point in {point for point, _ in isolation.own_groups().values()}:
        for folder, subdirs, _ in os.walk(point):
            left += [os.path.join(folder, d) for d in subdirs if d in MADE]
    assert MADE and left == []


def test_an_exit_status_that_bubblewrap_gives_a_signal_names_the_signal():
    assert sandbox._exit_reason(-11) == "the process ended by SIGSEGV: crashed (segmentation fault)"
    assert sandbox._exit_reason(137, True) == ("the process exited with a nonzero status before answering, as one "
                                               "ended by SIGKILL: killed (memory or CPU limit)")
    exited = "the process exited with a nonzero status before answering"  # no number: the student chose it
    assert sandbox._exit_reason(137) == exited  # the child's own
    assert sandbox._exit_reason(3, True) == exited
    assert sandbox._exit_reason(200, True) == exited  # no signal 72
    # a signal that no limit sends is not named: the student may choose it
    assert sandbox._exit_reason(-10) == "the process ended by a signal" and sandbox._exit_reason(138, True) == exited
    assert "exit(0)" in sandbox._exit_reason(0) and sandbox._exit_reason(None) == "it did not finish"

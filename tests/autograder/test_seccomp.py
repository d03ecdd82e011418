"""The seccomp filter: its BPF checked by a small interpreter, and its effect on a Python child inside bwrap; the
grader's refusals where the filter, or the fallback's Python, is missing."""

from __future__ import annotations

import json
import os
import platform
import shutil
import stat
import struct
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from autograder import sandbox, seccomp
from support import ROOT

PYTHON = sys.executable
CHILD_UID = 61999

needs_library = pytest.mark.skipif(not seccomp.supported(), reason="libseccomp is not installed")

# ---------------------------------------------------------------------------------------------------------------
# the program libseccomp exported, run through a classic-BPF interpreter for the opcodes it uses

LD_W_ABS, JEQ_K, JGE_K, JSET_K, AND_K, RET_K, JA = 0x20, 0x15, 0x35, 0x45, 0x54, 0x06, 0x05
AUDIT_ARCH = {"x86_64": 0xC000003E, "aarch64": 0xC00000B7}
ARCH = AUDIT_ARCH.get(platform.machine())
X32_SYSCALL_BIT = 0x40000000
EPERM_RET, ENOSYS_RET, ALLOW = 0x00050001, 0x00050026, seccomp.ALLOW


def _run_filter(bpf: bytes, nr: int, arch: int, args: tuple = ()) -> int:
    """What the kernel would answer for this system call: the filter's return value."""
    args = (*args, 0, 0, 0, 0, 0, 0)[:6]
    data = struct.pack("=iIQ6Q", nr, arch, 0, *[a & 0xFFFFFFFFFFFFFFFF for a in args])
    code = [struct.unpack("=HBBI", bpf[i:i + 8]) for i in range(0, len(bpf), 8)]
    pc, acc = 0, 0
    while True:
        op, jt, jf, k = code[pc]
        pc += 1
        if op == LD_W_ABS:
            acc = struct.unpack_from("=I", data, k)[0]
        elif op == AND_K:
            acc &= k
        elif op in (JEQ_K, JGE_K, JSET_K):
            taken = acc == k if op == JEQ_K else acc >= k if op == JGE_K else bool(acc & k)
            pc += jt if taken else jf
        elif op == JA:
            pc += k
        elif op == RET_K:
            return k
        else:
            raise AssertionError(f"unexpected opcode {op:#x} at {pc - 1}")


def number(name: str) -> int:
    if not seccomp.supported():
        pytest.skip("libseccomp is not installed")
    found = seccomp.syscall_number(name)
    assert found is not None, name
    return found


@pytest.fixture(scope="module")
def bpf() -> bytes:
    if not seccomp.supported():
        pytest.skip("libseccomp is not installed")
    if ARCH is None:
        pytest.skip(f"no audit architecture known here for {platform.machine()}")
    return seccomp.program()


def test_filter_decisions(bpf):
    denied = [name for name in seccomp.DENIED if seccomp.syscall_number(name) is not None]
    assert {"keyctl", "unshare", "mount", "ptrace", "bpf", "io_uring_setup", "io_uring_enter",
            "io_uring_register"} <= set(denied)
    for name in denied:
        assert _run_filter(bpf, number(name), ARCH) == EPERM_RET, name
    special = {number(name) for name in (*denied, "clone", "clone3", "personality", *seccomp.SOCKET_CALLS)}
    for nr in (0, 1, 2, 3, 39, 57, 60, 63, 64, 93, 172, 231, 500):  # read, write, getpid, fork, exit, ...
        if nr not in special:
            assert _run_filter(bpf, nr, ARCH) == ALLOW, nr
    assert _run_filter(bpf, number("clone3"), ARCH) == ENOSYS_RET
    for name in seccomp.SOCKET_CALLS:  # AF_UNIX only: no network without a network namespace
        assert _run_filter(bpf, number(name), ARCH, (seccomp.AF_UNIX,)) == ALLOW, name
        for family in (2, 10, 16, 17, 0xFFFFFFFF00000001):  # AF_INET, AF_INET6, AF_NETLINK, AF_PACKET, high bits
            assert _run_filter(bpf, number(name), ARCH, (family,)) == EPERM_RET, (name, family)
    assert _run_filter(bpf, number("keyctl"), 0x40000003) == seccomp.KILL_PROCESS  # i386
    assert _run_filter(bpf, 0, 0) == seccomp.KILL_PROCESS
    if platform.machine() == "x86_64":  # the x32 ABI: another ABI, killed
        assert _run_filter(bpf, X32_SYSCALL_BIT | 39, ARCH) == seccomp.KILL_PROCESS


def test_clone_flags(bpf):
    sigchld = 17
    thread = 0x003D0F00  # glibc's pthread_create flags
    for flags in (0x01200011, thread, 0x00004111):  # fork, pthread_create, vfork
        assert _run_filter(bpf, number("clone"), ARCH, (flags,)) == ALLOW, hex(flags)
    for bit in seccomp.CLONE_NAMESPACE_FLAGS:
        assert _run_filter(bpf, number("clone"), ARCH, (bit | sigchld,)) == EPERM_RET, hex(bit)
        assert _run_filter(bpf, number("clone"), ARCH, (bit | thread,)) == EPERM_RET, hex(bit)


def test_personality_answers_the_query_only(bpf):
    for query in (0xFFFFFFFF, 0xFFFFFFFFFFFFFFFF):  # the kernel reads the low word only
        assert _run_filter(bpf, number("personality"), ARCH, (query,)) == ALLOW
    for value in (0, 0x8, 0x0040000, 0x0400000, 0x0040008, 0xFFFFFFFF0040000):  # ADDR_NO_RANDOMIZE, ...
        assert _run_filter(bpf, number("personality"), ARCH, (value,)) == EPERM_RET


def test_without_libseccomp_the_filter_is_refused_in_words(monkeypatch):
    monkeypatch.setattr(seccomp, "_library", lambda: None)
    assert not seccomp.supported()
    with pytest.raises(RuntimeError, match="libseccomp is not installed"):
        seccomp.program()


def test_without_bubblewrap_or_libseccomp_the_grader_refuses(monkeypatch):
    monkeypatch.setattr(sandbox, "bwrap_works", lambda: False)
    monkeypatch.setattr(sandbox, "is_root", lambda: True)
    monkeypatch.setattr(seccomp, "_library", lambda: None)
    assert sandbox.refusal([]) == sandbox.NO_FILTER_REFUSAL


def test_without_bubblewrap_a_python_others_cannot_run_is_refused_in_words(monkeypatch):
    """A child runs the grader's own Python under its unprivileged uid: one in a folder others cannot enter (as in
    root's home) is refused before anything runs."""
    folder = Path(tempfile.mkdtemp())  # in /tmp, which everyone may enter
    try:
        (folder / "python").write_text("")
        (folder / "python").chmod(0o755)
        folder.chmod(0o700)
        assert not sandbox._others_can(folder / "python", stat.S_IXOTH)
        folder.chmod(0o755)
        assert sandbox._others_can(folder / "python", stat.S_IXOTH)
    finally:
        shutil.rmtree(folder)
    monkeypatch.setattr(sandbox, "bwrap_works", lambda: False)
    monkeypatch.setattr(sandbox, "is_root", lambda: True)
    monkeypatch.setattr(sandbox, "python_for_others", lambda: False)
    assert sandbox.refusal([]) == sandbox.UNPRIVILEGED_PYTHON and "setup.sh" in sandbox.UNPRIVILEGED_PYTHON


@needs_library
def test_write_program_fd_holds_the_program():
    fd = seccomp.write_program_fd()
    try:
        assert os.get_inheritable(fd)
        data = b""
        while chunk := os.read(fd, 65536):
            data += chunk
    finally:
        os.close(fd)
    assert data == seccomp.program() and len(data) % 8 == 0


# ---------------------------------------------------------------------------------------------------------------
# the filter in force, inside bubblewrap

PROBE = r"""
import ctypes, json, os, subprocess, sys, threading
nr = json.loads(sys.argv[1])
libc = ctypes.CDLL(None, use_errno=True)
libc.syscall.restype = ctypes.c_long
out = {}

def call(name, fn):
    # fn's result and errno, from a throwaway child: a call that succeeds changes only that child
    read_end, write_end = os.pipe()
    pid = os.fork()
    if pid == 0:
        ctypes.set_errno(0)
        result = fn()
        if result == 0 and name.startswith("clone"):  # the raw clone's child: leave at once
            os._exit(0)
        os.write(write_end, json.dumps([result, ctypes.get_errno() if result == -1 else 0]).encode())
        os._exit(0)
    os.close(write_end)
    data = os.read(read_end, 4096)
    os.close(read_end)
    status = os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1])
    out[name] = json.loads(data) if data else ["killed", status]

call("keyctl", lambda: libc.syscall(nr["keyctl"], 0, -3, 0))  # KEYCTL_GET_KEYRING_ID, session keyring
call("unshare", lambda: libc.unshare(0x10000000))              # CLONE_NEWUSER
call("mount", lambda: libc.mount(b"none", b"/tmp", b"tmpfs", 0, None))
call("ptrace", lambda: libc.ptrace(0, 0, None, None))          # PTRACE_TRACEME
call("personality_query", lambda: libc.personality(0xFFFFFFFF))
call("personality_no_aslr", lambda: libc.personality(0x0040000))
call("clone3", lambda: libc.syscall(nr["clone3"], None, 0))
call("clone_newuser", lambda: libc.syscall(nr["clone"], 0x10000000 | 17, 0, 0, 0, 0))  # | SIGCHLD
call("io_uring_setup", lambda: libc.syscall(nr["io_uring_setup"], 8, ctypes.create_string_buffer(120)))
call("socket_inet", lambda: libc.socket(2, 1, 0))   # AF_INET, SOCK_STREAM
call("socket_inet6", lambda: libc.socket(10, 2, 0))  # AF_INET6, SOCK_DGRAM
call("socket_unix", lambda: min(libc.socket(1, 1, 0), 0))
if nr.get("x32_getpid"):
    call("x32", lambda: libc.syscall(nr["x32_getpid"]))

pid = os.fork()
if pid == 0:
    os._exit(7)
out["fork_status"] = os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1])
seen = []
threads = [threading.Thread(target=seen.append, args=(i,)) for i in range(4)]
for t in threads: t.start()
for t in threads: t.join()
out["threads"] = sorted(seen)
out["true"] = subprocess.run(["true"]).returncode
with open("/tmp/probe.txt", "w") as f:
    f.write("hello")
out["tmp_file"] = open("/tmp/probe.txt").read()
out["status"] = {k: v.strip() for k, v in (l.split(":", 1) for l in open("/proc/self/status"))
                 if k in ("Uid", "Gid", "Groups", "NoNewPrivs", "Seccomp", "CapEff", "CapBnd")}
if nr.get("heavy"):
    import numpy as np
    out["numpy"] = float(np.arange(10).sum())
    import torch
    torch.set_num_threads(2)
    out["torch_sum"] = float(torch.ones(3).sum())
    a = torch.arange(64 * 64, dtype=torch.float32).reshape(64, 64) / 4096
    out["torch_matmul"] = float((a @ a.T).trace())
    out["torch_matmul_expected"] = float((a.double() @ a.double().T).trace())
print(json.dumps(out))
"""


def _numbers(heavy: bool) -> str:
    numbers = {name: number(name) for name in ("keyctl", "clone", "clone3", "io_uring_setup")}
    if platform.machine() == "x86_64":
        numbers["x32_getpid"] = X32_SYSCALL_BIT | 39
    return json.dumps({**numbers, "heavy": heavy})


def _run_in_bwrap(prefix: list[str], inner: list[str], with_filter: bool = True) -> dict:
    if with_filter and not seccomp.supported():
        pytest.skip("libseccomp is not installed")
    if shutil.which("bwrap") is None:
        pytest.skip("bubblewrap (bwrap) is not installed")
    fds, cmd = (), list(prefix)
    if with_filter:
        fd = seccomp.write_program_fd()
        fds, cmd = (fd,), cmd + ["--seccomp", str(fd)]
    try:
        env = {"PATH": "/usr/bin:/bin", "HOME": "/tmp", "LANG": "C.UTF-8", "OMP_NUM_THREADS": "2"}
        proc = subprocess.run([*cmd, "--", *inner], pass_fds=fds, capture_output=True, text=True, env=env,
                              timeout=300)
    finally:
        for fd in fds:
            os.close(fd)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _simple_bwrap() -> list[str]:
    user = [] if os.geteuid() == 0 else ["--unshare-user"]
    # the checkout (and its venv) bound again over the fresh /tmp, in case it lies under /tmp
    return ["bwrap", *user, "--ro-bind", "/", "/", "--proc", "/proc", "--dev", "/dev", "--tmpfs", "/tmp",
            "--ro-bind", str(ROOT), str(ROOT), "--unshare-pid", "--die-with-parent"]


def _assert_denied(out: dict) -> None:
    for name in ("keyctl", "unshare", "mount", "ptrace", "clone_newuser", "personality_no_aslr", "io_uring_setup",
                 "socket_inet", "socket_inet6"):
        assert out[name] == [-1, 1], (name, out[name])  # EPERM
    assert out["clone3"] == [-1, 38]  # ENOSYS, so glibc falls back to clone
    if "x32" in out:  # SIGSYS: another ABI kills the process
        assert out["x32"] == ["killed", -31]
    assert out["personality_query"][0] >= 0


def _assert_works(out: dict) -> None:
    assert out["fork_status"] == 7
    assert out["threads"] == [0, 1, 2, 3]
    assert out["true"] == 0
    assert out["tmp_file"] == "hello"
    assert out["socket_unix"] == [0, 0]
    assert out["status"]["Seccomp"] == "2"


@pytest.fixture(scope="module")
def filtered():
    """The probe (numpy and torch included) run under the filter in a plain bwrap sandbox."""
    return _run_in_bwrap(_simple_bwrap(), [PYTHON, "-c", PROBE, _numbers(heavy=True)])


def test_bwrap_denies_escapes(filtered):
    _assert_denied(filtered)


def test_bwrap_keeps_ordinary_work(filtered):
    _assert_works(filtered)
    assert filtered["numpy"] == 45.0
    assert filtered["torch_sum"] == 3.0
    assert filtered["torch_matmul"] == pytest.approx(filtered["torch_matmul_expected"], rel=1e-4)


def test_without_the_filter_the_same_calls_succeed():
    """The control: keyctl and PTRACE_TRACEME work in the same sandbox without --seccomp."""
    out = _run_in_bwrap(_simple_bwrap(), [PYTHON, "-c", PROBE, _numbers(heavy=False)], with_filter=False)
    assert out["keyctl"][0] > 0
    assert out["ptrace"] == [0, 0]
    assert out["personality_no_aslr"][0] >= 0
    assert out["io_uring_setup"][0] >= 0
    assert out["socket_inet"][0] >= 0
    assert out["status"]["Seccomp"] == "0"


@pytest.mark.needs_root  # setpriv --reuid
def test_filter_with_setpriv_as_the_grader_runs_it():
    """As root: the grader's namespaces and setpriv drop to an unprivileged uid, all under the filter."""
    setpriv = shutil.which("setpriv") or "/usr/bin/setpriv"
    prefix = ["bwrap", "--unshare-pid", "--unshare-net", "--unshare-ipc", "--unshare-uts", "--unshare-cgroup-try",
              "--die-with-parent", "--new-session"]
    for system_dir in ("/usr", "/bin", "/lib", "/lib64", "/etc"):
        if Path(system_dir).exists():
            prefix += ["--ro-bind", system_dir, system_dir]
    prefix += ["--proc", "/proc", "--dev", "/dev", "--perms", "1777", "--tmpfs", "/tmp"]
    # the interpreter the venv points at (pyenv's, under root's 0700 home) and the kit with its venv
    made = {Path("/tmp")}
    for root in sorted({Path(sys.base_prefix).resolve(), Path(PYTHON).resolve().parents[1], ROOT}, key=str):
        for parent in reversed(root.parents):
            if str(parent) != "/" and parent not in made:  # world-traversable, unlike /root itself
                made.add(parent)
                prefix += ["--perms", "0755", "--dir", str(parent)]
        prefix += ["--ro-bind", str(root), str(root)]
    inner = [setpriv, f"--reuid={CHILD_UID}", f"--regid={CHILD_UID}", "--clear-groups", "--no-new-privs",
             "--inh-caps=-all", "--bounding-set=-all", PYTHON, "-c", PROBE, _numbers(heavy=False)]
    out = _run_in_bwrap(prefix, inner)
    _assert_denied(out)
    _assert_works(out)
    status = out["status"]
    assert status["Uid"].split() == [str(CHILD_UID)] * 4 and status["Gid"].split() == [str(CHILD_UID)] * 4
    assert status["Groups"] == "" and status["NoNewPrivs"] == "1"
    assert int(status["CapEff"], 16) == 0 and int(status["CapBnd"], 16) == 0

"""The seccomp filter: its BPF checked by a small interpreter, and its effect on a Python child inside bwrap."""

from __future__ import annotations

import json
import os
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import pytest

from autograder import seccomp

ROOT = Path(__file__).resolve().parents[1]
PYTHON = sys.executable
CHILD_UID = 61999

needs_table = pytest.mark.skipif(not seccomp.supported(), reason="no seccomp syscall table for this architecture")

# ---------------------------------------------------------------------------------------------------------------
# the program itself, run through a classic-BPF interpreter for the few opcodes it uses


def _instructions(bpf: bytes) -> list[tuple[int, int, int, int]]:
    return [struct.unpack("=HBBI", bpf[i:i + 8]) for i in range(0, len(bpf), 8)]


def _run_filter(bpf: bytes, nr: int, arch: int, args: tuple = ()) -> int:
    """What the kernel would answer for this system call: the filter's return value."""
    args = (*args, 0, 0, 0, 0, 0, 0)[:6]
    data = struct.pack("=iIQ6Q", nr, arch, 0, *[a & 0xFFFFFFFFFFFFFFFF for a in args])
    code, pc, acc = _instructions(bpf), 0, 0
    while True:
        op, jt, jf, k = code[pc]
        if op == seccomp.BPF_LD_W_ABS:
            acc = struct.unpack_from("=I", data, k)[0]
            pc += 1
        elif op == seccomp.BPF_JEQ_K:
            pc += 1 + (jt if acc == k else jf)
        elif op == seccomp.BPF_JSET_K:
            pc += 1 + (jt if acc & k else jf)
        elif op == seccomp.BPF_RET_K:
            return k
        else:
            raise AssertionError(f"unexpected opcode {op:#x} at {pc}")


EPERM_RET = seccomp.SECCOMP_RET_ERRNO | seccomp.EPERM
ENOSYS_RET = seccomp.SECCOMP_RET_ERRNO | seccomp.ENOSYS
ALLOW = seccomp.SECCOMP_RET_ALLOW


@pytest.fixture(params=sorted(seccomp.SYSCALLS))
def arch(request, monkeypatch):
    """Each architecture with a table, as if this machine were it."""
    monkeypatch.setattr(seccomp, "_arch", lambda: request.param)
    return request.param


def test_program_shape(arch):
    bpf = seccomp.program()
    assert len(bpf) % 8 == 0 and 0 < len(bpf) // 8 < seccomp.BPF_MAXINSNS
    code = _instructions(bpf)
    assert code[0] == (seccomp.BPF_LD_W_ABS, 0, 0, seccomp.OFFSET_ARCH)
    assert code[1] == (seccomp.BPF_JEQ_K, 1, 0, seccomp.AUDIT_ARCH[arch])
    assert code[2] == (seccomp.BPF_RET_K, 0, 0, seccomp.SECCOMP_RET_KILL_PROCESS)
    assert code[3] == (seccomp.BPF_LD_W_ABS, 0, 0, seccomp.OFFSET_NR)


def test_tables_are_consistent(arch):
    table = seccomp.SYSCALLS[arch]
    assert len(set(table.values())) == len(table), "two names share a number"
    assert set(seccomp.deny_list()) <= set(table)
    assert {"keyctl", "unshare", "mount", "ptrace", "bpf", "io_uring_setup", "io_uring_enter",
            "io_uring_register"} <= set(seccomp.deny_list())
    assert ("ioperm" in seccomp.deny_list()) == (arch == "x86_64")


def test_x86_64_numbers_match_the_kernel_headers():
    header = Path("/usr/include/x86_64-linux-gnu/asm/unistd_64.h")
    if not header.exists():
        pytest.skip(f"{header} is not installed")
    defined = {}
    for line in header.read_text().splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[0] == "#define" and parts[1].startswith("__NR_"):
            defined[parts[1][5:]] = int(parts[2])
    assert {name: defined.get(name) for name in seccomp.SYSCALLS["x86_64"]} == seccomp.SYSCALLS["x86_64"]


def test_aarch64_numbers_match_the_generic_headers():
    header = Path("/usr/include/asm-generic/unistd.h")
    if not header.exists():
        pytest.skip(f"{header} is not installed")
    defined = {}
    for line in header.read_text().splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[0] == "#define" and parts[1].startswith(("__NR_", "__NR3264_")) \
                and parts[2].isdigit():
            defined[parts[1].split("_", 3)[-1]] = int(parts[2])
    assert {name: defined.get(name) for name in seccomp.SYSCALLS["aarch64"]} == seccomp.SYSCALLS["aarch64"]


def test_filter_decisions(arch):
    bpf, table, audit = seccomp.program(), seccomp.SYSCALLS[arch], seccomp.AUDIT_ARCH[arch]
    for name in seccomp.deny_list():
        assert _run_filter(bpf, table[name], audit) == EPERM_RET, name
    special = set(table.values())
    for nr in (0, 1, 2, 3, 39, 57, 60, 63, 64, 93, 172, 231, 500):  # read, write, getpid, fork, exit, ...
        if nr not in special:
            assert _run_filter(bpf, nr, audit) == ALLOW, nr
    assert _run_filter(bpf, table["clone3"], audit) == ENOSYS_RET
    for name in seccomp.SOCKET_CALLS:  # AF_UNIX only: no network without a network namespace
        assert _run_filter(bpf, table[name], audit, (seccomp.AF_UNIX,)) == ALLOW, name
        for family in (2, 10, 16, 17, 0xFFFFFFFF00000001):  # AF_INET, AF_INET6, AF_NETLINK, AF_PACKET, high bits
            expected = ALLOW if family & 0xFFFFFFFF == seccomp.AF_UNIX else EPERM_RET
            assert _run_filter(bpf, table[name], audit, (family,)) == expected, (name, family)
    assert _run_filter(bpf, table["keyctl"], 0x40000003) == seccomp.SECCOMP_RET_KILL_PROCESS  # i386
    assert _run_filter(bpf, 0, 0) == seccomp.SECCOMP_RET_KILL_PROCESS
    x32_getpid = seccomp.X32_SYSCALL_BIT | 39
    assert _run_filter(bpf, x32_getpid, audit) == (EPERM_RET if arch == "x86_64" else ALLOW)


def test_clone_flags(arch):
    bpf, audit, clone = seccomp.program(), seccomp.AUDIT_ARCH[arch], seccomp.SYSCALLS[arch]["clone"]
    sigchld = 17
    thread = 0x003D0F00  # glibc's pthread_create flags
    # fork, pthread_create, vfork, and high bits the kernel ignores (it reads only the low word)
    for flags in (0x01200011, thread, 0x00004111, 0xFFFFFFFF00000011):
        assert _run_filter(bpf, clone, audit, (flags,)) == ALLOW, hex(flags)
    for bit in (0x00020000, 0x02000000, 0x04000000, 0x08000000, 0x10000000, 0x20000000, 0x40000000, 0x80):
        assert _run_filter(bpf, clone, audit, (bit | sigchld,)) == EPERM_RET, hex(bit)


def test_personality(arch):
    bpf, audit, nr = seccomp.program(), seccomp.AUDIT_ARCH[arch], seccomp.SYSCALLS[arch]["personality"]
    for value in (0xFFFFFFFF, 0, 0x8):
        assert _run_filter(bpf, nr, audit, (value,)) == ALLOW
    for value in (0x0040000, 0x0400000, 0x0040008):  # ADDR_NO_RANDOMIZE, READ_IMPLIES_EXEC
        assert _run_filter(bpf, nr, audit, (value,)) == EPERM_RET


def test_unsupported_architecture(monkeypatch):
    monkeypatch.setattr(seccomp, "_arch", lambda: "riscv64")
    assert not seccomp.supported() and seccomp.deny_list() == []
    with pytest.raises(RuntimeError):
        seccomp.program()


@needs_table
def test_write_program_fd_holds_the_program():
    fd = seccomp.write_program_fd()
    try:
        assert os.get_inheritable(fd)
        data = b""
        while chunk := os.read(fd, 65536):
            data += chunk
    finally:
        os.close(fd)
    assert data == seccomp.program()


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
    out[name] = json.loads(os.read(read_end, 4096))
    os.close(read_end)
    os.waitpid(pid, 0)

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
    table = seccomp.SYSCALLS[seccomp._arch()]
    numbers = {name: table[name] for name in ("keyctl", "clone", "clone3", "io_uring_setup")}
    if seccomp._arch() == "x86_64":
        numbers["x32_getpid"] = seccomp.X32_SYSCALL_BIT | 39
    return json.dumps({**numbers, "heavy": heavy})


def _run_in_bwrap(prefix: list[str], inner: list[str], with_filter: bool = True) -> dict:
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
    if "x32" in out:
        assert out["x32"] == [-1, 1]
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


@needs_table
def test_bwrap_denies_escapes(filtered):
    _assert_denied(filtered)


@needs_table
def test_bwrap_keeps_ordinary_work(filtered):
    _assert_works(filtered)
    assert filtered["numpy"] == 45.0
    assert filtered["torch_sum"] == 3.0
    assert filtered["torch_matmul"] == pytest.approx(filtered["torch_matmul_expected"], rel=1e-4)


@needs_table
def test_without_the_filter_the_same_calls_succeed():
    """The control: keyctl and PTRACE_TRACEME work in the same sandbox without --seccomp."""
    out = _run_in_bwrap(_simple_bwrap(), [PYTHON, "-c", PROBE, _numbers(heavy=False)], with_filter=False)
    assert out["keyctl"][0] > 0
    assert out["ptrace"] == [0, 0]
    assert out["personality_no_aslr"][0] >= 0
    assert out["io_uring_setup"][0] >= 0
    assert out["socket_inet"][0] >= 0
    assert out["status"]["Seccomp"] == "0"


@needs_table
def test_filter_with_setpriv_as_the_grader_runs_it():
    """As root: the grader's namespaces and setpriv drop to an unprivileged uid, all under the filter."""
    if os.geteuid() != 0:
        pytest.skip("setpriv --reuid needs root")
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

"""A seccomp filter for the sandboxed child, built in pure Python as the classic BPF that `bwrap --seccomp FD` loads.

The namespaces already take away the network, other processes, IPC and the host name. This filter takes away
the system calls that would let student code reach past them or leave something behind, answering EPERM:
- kernel keyrings (keyctl, add_key, request_key): they belong to the uid and outlive the child, so one
  submission could leave data for the next one run under the same uid;
- new namespaces and mounts (unshare, setns, clone with CLONE_NEW* flags, mount, umount2, pivot_root,
  chroot and the new mount API): the sandbox's file system view must stay as bwrap built it;
- looking into or tampering with other processes (ptrace, process_vm_readv/writev, kcmp);
- kernel attack surface an unprivileged grader child never needs (bpf, perf_event_open, userfaultfd,
  open_by_handle_at, name_to_handle_at, lookup_dcookie);
- whole-system operations (kexec, kernel modules, reboot, swap, acct, quotactl, and on x86 iopl/ioperm);
- personality() except the harmless values (the query 0xffffffff and the plain Linux personas), so the
  child cannot turn off address-space randomization (ADDR_NO_RANDOMIZE) or set READ_IMPLIES_EXEC;
- io_uring (io_uring_setup, io_uring_enter, io_uring_register): a second way into the kernel whose
  operations no filter sees;
- sockets of any family but AF_UNIX (socket and socketpair look at their first argument): without
  bubblewrap there is no network namespace, and this is what keeps the child off the network, loopback
  included.
clone3 answers ENOSYS instead: its flags live in memory a filter cannot read, and glibc then falls back
to clone, whose flags the filter does check. Fork, threads and everything else are allowed. A system call
from any other architecture (e.g. the 32-bit ABI via int 0x80) kills the process; the x86_64 x32 ABI
answers EPERM.

The program has the layout of libseccomp's export_bpf: an array of `struct sock_filter` in native byte order.
"""

from __future__ import annotations

import os
import platform
import struct
import sys

# classic BPF opcodes (linux/filter.h, linux/bpf_common.h)
BPF_LD_W_ABS = 0x20  # BPF_LD | BPF_W | BPF_ABS
BPF_JEQ_K = 0x15     # BPF_JMP | BPF_JEQ | BPF_K
BPF_JSET_K = 0x45    # BPF_JMP | BPF_JSET | BPF_K
BPF_RET_K = 0x06     # BPF_RET | BPF_K
BPF_MAXINSNS = 4096

SECCOMP_RET_KILL_PROCESS = 0x80000000
SECCOMP_RET_ERRNO = 0x00050000
SECCOMP_RET_ALLOW = 0x7FFF0000
EPERM, ENOSYS = 1, 38

# struct seccomp_data: int nr; u32 arch; u64 instruction_pointer; u64 args[6]
OFFSET_NR, OFFSET_ARCH, OFFSET_ARG0_LOW = 0, 4, 16  # the low word of args[0] on little-endian machines

X32_SYSCALL_BIT = 0x40000000
CLONE_NAMESPACE_FLAGS = (0x00020000    # CLONE_NEWNS
                         | 0x02000000  # CLONE_NEWCGROUP
                         | 0x04000000  # CLONE_NEWUTS
                         | 0x08000000  # CLONE_NEWIPC
                         | 0x10000000  # CLONE_NEWUSER
                         | 0x20000000  # CLONE_NEWPID
                         | 0x40000000  # CLONE_NEWNET
                         | 0x00000080)  # CLONE_NEWTIME
AF_UNIX = 1
# personality() values allowed (as in Docker's default profile): PER_LINUX, PER_LINUX32, UNAME26 and
# those combined, and 0xffffffff, which only queries the current persona
ALLOWED_PERSONALITIES = (0x0, 0x8, 0x20000, 0x20008, 0xFFFFFFFF)

AUDIT_ARCH = {"x86_64": 0xC000003E, "aarch64": 0xC00000B7}

# syscall numbers: x86_64 from asm/unistd_64.h, aarch64 from asm-generic/unistd.h
SYSCALLS = {
    "x86_64": {
        "clone": 56, "ptrace": 101, "personality": 135, "pivot_root": 155, "chroot": 161, "acct": 163,
        "mount": 165, "umount2": 166, "swapon": 167, "swapoff": 168, "reboot": 169, "iopl": 172, "ioperm": 173,
        "init_module": 175, "delete_module": 176, "quotactl": 179, "lookup_dcookie": 212, "kexec_load": 246,
        "add_key": 248, "request_key": 249, "keyctl": 250, "unshare": 272, "perf_event_open": 298,
        "name_to_handle_at": 303, "open_by_handle_at": 304, "setns": 308, "process_vm_readv": 310,
        "process_vm_writev": 311, "kcmp": 312, "finit_module": 313, "kexec_file_load": 320, "bpf": 321,
        "userfaultfd": 323, "open_tree": 428, "move_mount": 429, "fsopen": 430, "fsconfig": 431, "fsmount": 432,
        "fspick": 433, "clone3": 435, "mount_setattr": 442, "quotactl_fd": 443, "socket": 41, "socketpair": 53,
        "io_uring_setup": 425, "io_uring_enter": 426, "io_uring_register": 427,
    },
    "aarch64": {
        "lookup_dcookie": 18, "umount2": 39, "mount": 40, "pivot_root": 41, "chroot": 51, "quotactl": 60,
        "acct": 89, "personality": 92, "unshare": 97, "kexec_load": 104, "init_module": 105,
        "delete_module": 106, "ptrace": 117, "reboot": 142, "add_key": 217, "request_key": 218, "keyctl": 219,
        "clone": 220, "swapon": 224, "swapoff": 225, "perf_event_open": 241, "name_to_handle_at": 264,
        "open_by_handle_at": 265, "setns": 268, "process_vm_readv": 270, "process_vm_writev": 271, "kcmp": 272,
        "finit_module": 273, "bpf": 280, "userfaultfd": 282, "kexec_file_load": 294, "open_tree": 428,
        "move_mount": 429, "fsopen": 430, "fsconfig": 431, "fsmount": 432, "fspick": 433, "clone3": 435,
        "mount_setattr": 442, "quotactl_fd": 443, "socket": 198, "socketpair": 199, "io_uring_setup": 425,
        "io_uring_enter": 426, "io_uring_register": 427,
    },
}

DENIED = (
    "keyctl", "add_key", "request_key",
    "unshare", "setns", "mount", "umount2", "pivot_root", "chroot",
    "move_mount", "open_tree", "fsopen", "fsconfig", "fsmount", "fspick", "mount_setattr",
    "ptrace", "process_vm_readv", "process_vm_writev", "kcmp",
    "bpf", "perf_event_open", "userfaultfd", "open_by_handle_at", "name_to_handle_at", "lookup_dcookie",
    "kexec_load", "kexec_file_load", "init_module", "finit_module", "delete_module",
    "reboot", "swapon", "swapoff", "acct", "quotactl", "quotactl_fd", "iopl", "ioperm",
    "io_uring_setup", "io_uring_enter", "io_uring_register",
)
SOCKET_CALLS = ("socket", "socketpair")  # checked on their address family: AF_UNIX only


def _arch() -> str:
    return platform.machine()


def supported() -> bool:
    """This machine's architecture has a syscall table here (and is little-endian, as the offsets assume)."""
    return _arch() in SYSCALLS and sys.byteorder == "little"


def deny_list(denied=DENIED) -> list[str]:
    """The system calls this architecture has that the filter answers with EPERM whatever their arguments."""
    table = SYSCALLS.get(_arch(), {})
    return [name for name in denied if name in table]


def _assemble(code: list[tuple]) -> bytes:
    """Instructions are (opcode, k) or (opcode, k, jump_true, jump_false) with labels; a label is a str."""
    labels, position = {}, 0
    for item in code:
        if isinstance(item, str):
            labels[item] = position
        else:
            position += 1
    out, position = [], 0
    for item in code:
        if isinstance(item, str):
            continue
        opcode, k, *jumps = item
        offsets = []
        for target in jumps or (0, 0):
            offset = labels[target] - position - 1 if isinstance(target, str) else target
            if not 0 <= offset <= 255:
                raise ValueError(f"jump of {offset} instructions does not fit a classic BPF offset")
            offsets.append(offset)
        out.append(struct.pack("=HBBI", opcode, offsets[0], offsets[1], k))
        position += 1
    if len(out) > BPF_MAXINSNS:
        raise ValueError(f"{len(out)} instructions: the kernel accepts at most {BPF_MAXINSNS}")
    return b"".join(out)


def program(denied=DENIED, unix_sockets_only: bool = True) -> bytes:
    """The filter as the raw array of struct sock_filter that bwrap --seccomp reads. The arguments are for
    tools/container_like.py, which builds a container runtime's filter with the same code."""
    if not supported():
        raise RuntimeError(f"no seccomp syscall table for {_arch()} ({sys.byteorder}-endian)")
    arch, table = _arch(), SYSCALLS[_arch()]
    code: list = [
        (BPF_LD_W_ABS, OFFSET_ARCH),
        (BPF_JEQ_K, AUDIT_ARCH[arch], 1, 0),
        (BPF_RET_K, SECCOMP_RET_KILL_PROCESS),
        (BPF_LD_W_ABS, OFFSET_NR),
    ]
    if arch == "x86_64":
        code.append((BPF_JSET_K, X32_SYSCALL_BIT, "eperm", 0))
    code += [
        (BPF_JEQ_K, table["clone"], "clone", 0),
        (BPF_JEQ_K, table["clone3"], "enosys", 0),
        (BPF_JEQ_K, table["personality"], "personality", 0),
    ]
    if unix_sockets_only:
        code += [(BPF_JEQ_K, table[name], "socket", 0) for name in SOCKET_CALLS]
    code += [(BPF_JEQ_K, table[name], "eperm", 0) for name in deny_list(denied)]
    code += [
        (BPF_RET_K, SECCOMP_RET_ALLOW),
        "clone",
        (BPF_LD_W_ABS, OFFSET_ARG0_LOW),
        (BPF_JSET_K, CLONE_NAMESPACE_FLAGS, "eperm", "allow"),
        "personality",
        (BPF_LD_W_ABS, OFFSET_ARG0_LOW),
        *[(BPF_JEQ_K, value, "allow", 0) for value in ALLOWED_PERSONALITIES],
        (BPF_RET_K, SECCOMP_RET_ERRNO | EPERM),
        "socket",
        (BPF_LD_W_ABS, OFFSET_ARG0_LOW),
        (BPF_JEQ_K, AF_UNIX, "allow", "eperm"),
        "allow",
        (BPF_RET_K, SECCOMP_RET_ALLOW),
        "eperm",
        (BPF_RET_K, SECCOMP_RET_ERRNO | EPERM),
        "enosys",
        (BPF_RET_K, SECCOMP_RET_ERRNO | ENOSYS),
    ]
    return _assemble(code)


def write_program_fd() -> int:
    """A readable, inheritable file descriptor holding program() up to its end (pass it with pass_fds, once)."""
    data = program()
    read_end, write_end = os.pipe()
    try:
        view = memoryview(data)
        while view:  # far below a pipe's 64 KiB buffer, so this never blocks
            view = view[os.write(write_end, view):]
    except BaseException:
        os.close(read_end)
        raise
    finally:
        os.close(write_end)
    os.set_inheritable(read_end, True)
    return read_end


def installer(bpf: bytes | None = None, no_new_privs: bool = True):
    """A function that loads program() (or `bpf`) into the calling process (for a child without bubblewrap,
    called in its preexec_fn after the uid is dropped). Everything is allocated here, before the fork: the
    returned function only makes the prctl calls, and raises OSError if the kernel refuses."""
    import ctypes

    class SockFprog(ctypes.Structure):
        _fields_ = [("len", ctypes.c_ushort), ("filter", ctypes.c_void_p)]

    data = program() if bpf is None else bpf
    buffer = ctypes.create_string_buffer(data, len(data))
    fprog = SockFprog(len(data) // 8, ctypes.cast(buffer, ctypes.c_void_p))
    libc = ctypes.CDLL(None, use_errno=True)
    prctl = libc.prctl
    prctl.argtypes = [ctypes.c_int, ctypes.c_ulong, ctypes.c_void_p, ctypes.c_ulong, ctypes.c_ulong]
    pointer = ctypes.addressof(fprog)
    PR_SET_NO_NEW_PRIVS, PR_SET_SECCOMP, SECCOMP_MODE_FILTER = 38, 22, 2

    def install() -> None:
        if (no_new_privs and prctl(PR_SET_NO_NEW_PRIVS, 1, None, 0, 0) != 0) or \
                prctl(PR_SET_SECCOMP, SECCOMP_MODE_FILTER, pointer, 0, 0) != 0:
            raise OSError(ctypes.get_errno(), "seccomp filter refused")
    install.keep = (buffer, fprog)  # alive as long as the function
    return install

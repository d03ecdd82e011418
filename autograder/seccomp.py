"""The sandboxed child's seccomp filter, built with libseccomp (through ctypes): exported as the BPF program that
`bwrap --seccomp FD` loads, or loaded by a child without bubblewrap in its preexec step.

The namespaces take away the network, other processes, IPC and the host name; this filter takes away the system
calls that would reach past them or leave something behind, answering EPERM: kernel keyrings (they outlive the
child, so one submission could leave data for the next under the same uid); new namespaces and mounts (unshare,
setns, clone with a CLONE_NEW* flag, the mount APIs, pivot_root, chroot); other processes (ptrace,
process_vm_*, kcmp); kernel surface a child never needs (bpf, perf_event_open, userfaultfd, file handles,
io_uring) and whole-system calls (kexec, modules, reboot, swap, acct, quotas, iopl/ioperm); personality() but
the query (no turning off address-space randomization); sockets of any family but AF_UNIX (without bubblewrap
there is no network namespace). clone3 answers ENOSYS (its flags lie in memory a filter cannot read; glibc then
falls back to clone). A system call of another ABI kills the process.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
from functools import lru_cache

ALLOW, KILL_PROCESS = 0x7FFF0000, 0x80000000
EPERM, ENOSYS = 1, 38
ATTR_ACT_BADARCH, ATTR_CTL_NNP = 2, 3
CMP_NE, CMP_MASKED_EQ = 1, 7
AF_UNIX = 1
CLONE_NAMESPACE_FLAGS = (0x00020000, 0x02000000, 0x04000000, 0x08000000,  # NEWNS, NEWCGROUP, NEWUTS, NEWIPC
                         0x10000000, 0x20000000, 0x40000000, 0x00000080)  # NEWUSER, NEWPID, NEWNET, NEWTIME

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


class _ArgCmp(ctypes.Structure):  # struct scmp_arg_cmp
    _fields_ = [("arg", ctypes.c_uint), ("op", ctypes.c_int), ("datum_a", ctypes.c_uint64),
                ("datum_b", ctypes.c_uint64)]


@lru_cache(maxsize=1)
def _library():
    """libseccomp, or None where it is not installed (Debian and Ubuntu install it with apt)."""
    try:
        lib = ctypes.CDLL(ctypes.util.find_library("seccomp") or "libseccomp.so.2", use_errno=True)
    except OSError:
        return None
    lib.seccomp_init.restype = ctypes.c_void_p
    lib.seccomp_init.argtypes = [ctypes.c_uint32]
    lib.seccomp_release.argtypes = [ctypes.c_void_p]
    lib.seccomp_attr_set.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_uint32]
    lib.seccomp_syscall_resolve_name.argtypes = [ctypes.c_char_p]
    lib.seccomp_rule_add_array.argtypes = [ctypes.c_void_p, ctypes.c_uint32, ctypes.c_int, ctypes.c_uint,
                                           ctypes.POINTER(_ArgCmp)]
    lib.seccomp_export_bpf.argtypes = [ctypes.c_void_p, ctypes.c_int]
    return lib


def supported() -> bool:
    """libseccomp is there to build the filter."""
    return _library() is not None


def syscall_number(name: str) -> int | None:
    """The native number of a system call, or None where this architecture has none of that name."""
    number = _library().seccomp_syscall_resolve_name(name.encode())
    return number if number >= 0 else None


def _errno(code: int) -> int:
    return 0x00050000 | code


def write_program_fd(denied=DENIED, unix_sockets_only: bool = True) -> int:
    """An inheritable file descriptor holding the filter from its start, as the raw array of struct
    sock_filter that bwrap --seccomp reads (pass it with pass_fds, once). The arguments are for
    tools/container_like.py, which builds a container runtime's filter with the same code."""
    lib = _library()
    if lib is None:
        raise RuntimeError("libseccomp is not installed, so the sandbox's seccomp filter cannot be built")
    rules = [(_errno(EPERM), name, []) for name in denied]
    rules += [(_errno(EPERM), "clone", [(0, CMP_MASKED_EQ, flag, flag)]) for flag in CLONE_NAMESPACE_FLAGS]
    # personality: the kernel reads its argument's low word, and any of those 32 bits clear is not the query
    rules += [(_errno(EPERM), "personality", [(0, CMP_MASKED_EQ, 1 << bit, 0)]) for bit in range(32)]
    rules.append((_errno(ENOSYS), "clone3", []))
    if unix_sockets_only:
        rules += [(_errno(EPERM), name, [(0, CMP_NE, AF_UNIX, 0)]) for name in SOCKET_CALLS]
    context = lib.seccomp_init(ALLOW)
    if not context:
        raise RuntimeError("libseccomp could not start a filter")
    fd = os.memfd_create("offrl-seccomp")
    try:
        lib.seccomp_attr_set(context, ATTR_ACT_BADARCH, KILL_PROCESS)
        lib.seccomp_attr_set(context, ATTR_CTL_NNP, 0)  # whoever loads it sets no_new_privs
        for action, name, comparisons in rules:
            number = syscall_number(name)
            array = (_ArgCmp * max(1, len(comparisons)))(*(_ArgCmp(*c) for c in comparisons))
            if number is not None and lib.seccomp_rule_add_array(context, action, number, len(comparisons), array):
                raise RuntimeError(f"libseccomp refused the rule for {name}")
        if lib.seccomp_export_bpf(context, fd) != 0:
            raise RuntimeError("libseccomp could not export the filter")
        os.lseek(fd, 0, os.SEEK_SET)
    except BaseException:
        os.close(fd)
        raise
    finally:
        lib.seccomp_release(context)
    os.set_inheritable(fd, True)
    return fd


def program(denied=DENIED, unix_sockets_only: bool = True) -> bytes:
    """The filter's BPF program (write_program_fd's contents)."""
    with os.fdopen(write_program_fd(denied, unix_sockets_only), "rb") as f:
        return f.read()


def installer(bpf: bytes | None = None, no_new_privs: bool = True):
    """A function that loads program() (or `bpf`) into the calling process (for a child without bubblewrap,
    called in its preexec_fn after the uid is dropped). Everything is allocated here, before the fork: the
    returned function only makes the prctl calls, and raises OSError if the kernel refuses."""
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

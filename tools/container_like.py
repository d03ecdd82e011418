"""Run a command the way Docker runs a container by default, to test the grader where courses deploy it.

    python tools/container_like.py -- COMMAND [ARG...]

As root: the command gets a seccomp filter like Docker's default profile (no unshare, setns, mount or the
new mount API, no clone with namespace flags, clone3 answering ENOSYS, no keyrings, bpf or kernel modules;
ptrace, chroot and sockets allowed) and loses CAP_SYS_ADMIN from its capability sets and bounding set, as
Docker's default capability set lacks it. bubblewrap then cannot create its namespaces, as on Gradescope
(bubblewrap issue #505), and the grader takes its fallback. The filter is loaded while CAP_SYS_ADMIN is
still held, so it needs no no_new_privs (Docker sets none), and `setpriv` drops the capability on exec.
"""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from autograder import seccomp  # noqa: E402 - the kit's root is put on the path first

# what Docker's default profile refuses to a container without CAP_SYS_ADMIN (and to every container)
CONTAINER_DENIED = (
    "keyctl", "add_key", "request_key",
    "unshare", "setns", "mount", "umount2", "pivot_root",
    "move_mount", "open_tree", "fsopen", "fsconfig", "fsmount", "fspick", "mount_setattr",
    "bpf", "perf_event_open", "userfaultfd", "open_by_handle_at", "name_to_handle_at", "lookup_dcookie",
    "kexec_load", "kexec_file_load", "init_module", "finit_module", "delete_module",
    "reboot", "swapon", "swapoff", "acct", "quotactl", "quotactl_fd", "iopl", "ioperm",
    "io_uring_setup", "io_uring_enter", "io_uring_register",
)


def main(argv: list[str]) -> int:
    if argv[:1] == ["--"]:
        argv = argv[1:]
    if not argv:
        print(__doc__.strip())
        return 2
    if os.geteuid() != 0:
        print("error: a container-like run drops CAP_SYS_ADMIN from root: run it as root")
        return 2
    if not seccomp.supported():
        print("error: libseccomp is not installed, so no container-like seccomp filter can be built")
        return 2
    setpriv = shutil.which("setpriv")
    if setpriv is None:
        print("error: setpriv (util-linux) is not installed")
        return 2
    seccomp.installer(seccomp.program(CONTAINER_DENIED, unix_sockets_only=False), no_new_privs=False)()
    os.execv(setpriv, [setpriv, "--inh-caps=-sys_admin", "--bounding-set=-sys_admin", "--", *argv])


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

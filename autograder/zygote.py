"""The children's interpreter, started once: it imports torch and the harness (two seconds of every child's
start otherwise) and forks each child into the sandbox that bubblewrap has made for it.

    python -I -B zygote.py SOCKET_FD INFRASTRUCTURE

Started by the grader as root, outside every sandbox, with the children's scrubbed environment (one
thread: it refuses to serve with more, since a fork keeps only the thread that forks). It never runs
student code and never sees a request: for each spawn order (a JSON spec and file descriptors on the socket)
it forks a process that
1. opens the child's cgroups, joins the namespaces of the sandbox's own process (IPC, UTS, network, PID,
   and mount last: its root and working folder become the sandbox's);
2. forks the child, which moves itself into its cgroups and their namespace, and is then a process of the
   sandbox like its others: a new session; only its request pipe (0), its log (1, 2) and its answer channel
   (3) open; the scrubbed environment and the limits; the child's own uid with no capability (bounding set
   included), no new privileges, the seccomp filter; then child.py's serve;
3. waits for the child and writes `exit CODE` (negative: the signal) to the status pipe, or `error WHY` when
   the sandbox could not be entered. It stays outside the child's cgroups: a kill through them ends the
   child, never the process that reaps it (a child left unreaped would hold the sandbox's PID namespace,
   and its PID 1, until the host's init reaped it).
The request and its hidden inputs go from the grader to the child through the request pipe, which this
process only hands on; each child starts from this process's memory, which no child ever wrote to.
"""

import ctypes
import json
import os
import resource
import signal
import socket
import sys

PR_SET_DUMPABLE, PR_CAPBSET_DROP = 4, 24
CHANNEL_FD = 3


def main() -> None:
    server = socket.socket(fileno=int(sys.argv[1]))
    here = os.path.dirname(os.path.abspath(__file__))
    sys.path[:0] = [here, sys.argv[2]]
    import torch

    torch.set_num_threads(1)
    import child  # noqa: F401 - the harness, imported before any fork
    import seccomp

    import probes  # noqa: F401
    from offrl import impl  # noqa: F401

    if len(os.listdir("/proc/self/task")) != 1:
        print("zygote: more than one thread after the imports; not serving", file=sys.stderr)
        return
    install_filter = seccomp.installer() if seccomp.supported() else None
    signal.signal(signal.SIGCHLD, signal.SIG_IGN)  # the kernel reaps the forked processes
    while True:
        try:
            data, fds, _, _ = socket.recv_fds(server, 1 << 16, 16)
        except OSError:
            return
        if not data:  # the grader closed its end: it is done or gone
            return
        if os.fork() == 0:
            try:
                server.close()
                _enter(json.loads(data), fds, install_filter)
            finally:
                os._exit(0)
        for fd in fds:
            os.close(fd)


def _enter(spec: dict, fds: list[int], install_filter) -> None:
    """The forked process: into the sandbox's namespaces, fork the child, report how it ended."""
    request, channel, log, status = fds[:4]
    namespaces = dict(zip(spec["namespaces"], fds[4:]))
    libc = ctypes.CDLL(None, use_errno=True)
    try:
        cgroups = [os.open(path, os.O_WRONLY) for path in spec["cgroup_procs"]]  # before the mount namespace
        for kind, fd in namespaces.items():
            if kind != "cgroup":  # the child's, once it is in its cgroups
                _setns(libc, fd, kind)
        signal.signal(signal.SIGCHLD, signal.SIG_DFL)
        os.write(status, b"entered\n")
        pid = os.fork()
        if pid == 0:
            _child(spec, request, channel, log, status, cgroups, namespaces.get("cgroup"), install_filter, libc)
        for fd in (request, channel, log, *cgroups, *namespaces.values()):
            os.close(fd)
        _, wait_status = os.waitpid(pid, 0)
        os.write(status, f"exit {os.waitstatus_to_exitcode(wait_status)}\n".encode())
    except BaseException as err:  # noqa: BLE001 - the grader falls back to starting the child itself
        os.write(status, f"error {type(err).__name__}: {err}\n".encode())


def _setns(libc, fd: int, kind: str) -> None:
    if libc.setns(fd, 0) != 0:
        raise OSError(ctypes.get_errno(), f"setns({kind}) refused")


def _child(spec: dict, request: int, channel: int, log: int, status: int, cgroups: list[int],
           cgroup_namespace: int | None, install_filter, libc) -> None:
    """The sandbox's child: its cgroups, only its own descriptors, limits and uid, no capability, the filter;
    then serve. A failure before serve goes to the status pipe, closed before any student code runs."""
    try:
        for fd in cgroups:
            os.write(fd, b"0")  # this process
        if cgroup_namespace is not None:
            _setns(libc, cgroup_namespace, "cgroup")
        os.setsid()
        high = [os.dup(fd) for fd in (request, log, log, channel, status)]  # above 3, whatever they were
        for target, fd in enumerate(high[:4]):
            os.dup2(fd, target)
        status = os.dup2(high[4], CHANNEL_FD + 1)
        os.closerange(status + 1, resource.getrlimit(resource.RLIMIT_NOFILE)[0])
        os.chdir(spec["workdir"])
        os.environ.clear()
        os.environ.update(spec["env"])
        for which, soft, hard in spec["limits"]:  # the grader's sandbox.rlimits
            resource.setrlimit(which, (soft, hard))
        last_cap = int(open("/proc/sys/kernel/cap_last_cap").read())
        for cap in range(last_cap + 1):
            if libc.prctl(PR_CAPBSET_DROP, cap, 0, 0, 0) != 0:
                raise OSError(ctypes.get_errno(), "capability bounding set")
        uid = spec["uid"]
        os.setgroups([])
        os.setresgid(uid, uid, uid)
        os.setresuid(uid, uid, uid)  # from root to another uid: permitted and effective capabilities cleared
        _clear_capabilities(libc)      # and the inheritable ones
        libc.prctl(PR_SET_DUMPABLE, 1, 0, 0, 0)  # as after the exec of a program: its own /proc entries
        if install_filter is not None:
            install_filter()  # no new privileges, then the filter
    except BaseException as err:  # noqa: BLE001 - the grader then starts the child's own Python
        os.write(status, f"error the child could not be set up: {type(err).__name__}: {err}\n".encode())
        os._exit(125)
    os.close(status)
    import child

    try:
        child.serve(CHANNEL_FD)  # ends the process itself once it has answered
    finally:
        os._exit(1)


def _clear_capabilities(libc) -> None:
    class Header(ctypes.Structure):
        _fields_ = [("version", ctypes.c_uint32), ("pid", ctypes.c_int)]

    class Data(ctypes.Structure):
        _fields_ = [("effective", ctypes.c_uint32), ("permitted", ctypes.c_uint32),
                    ("inheritable", ctypes.c_uint32)]

    header, data = Header(0x20080522, 0), (Data * 2)()  # _LINUX_CAPABILITY_VERSION_3: two words of each set
    if libc.capset(ctypes.byref(header), data) != 0:
        raise OSError(ctypes.get_errno(), "capset")


if __name__ == "__main__":
    main()

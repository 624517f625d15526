"""The fork server: one process per program (vehicle or autopilot) that imports the program and
loads its kernels once, then forks each vehicle (or autopilot) of the swarm, so that N of them
start in a fraction of a second each and share the libraries' and kernels' memory.

  python -m sitl.forkserver --role vehicle|autopilot --control-fd N --swarm PREFIX

Started by the launcher (``sitl.launch.Children``; ``mav-swarm up --no-fork-server`` starts
separate interpreters instead). Each forked child is still one OS process per MAV with its own
PID, in the launcher's process group, and runs the program's own ``main(argv)`` with the argv it
would have been given on a command line: it parses it, opens its MAVLink sockets and its zenoh
session (zenoh's runtime threads start in the child, never in the server), reads its
credentials from its own inherited pipe (``--secrets-fd``, the pipe's fd passed over the control
socket; never on a command line or in the environment) and loads its kernels, already in memory.

Why a server per program, not one: the autopilot's server imports only the autopilot and its
policy (as ``mav-autopilot`` does), so an autopilot never holds the world model in memory
(``autopilot-no-world`` in pyproject.toml; ``tests/test_swarm_cli.py`` checks ``sys.modules``).

Forking is safe only from a process with one thread: the server checks it before every fork
(numba's threading layer is never started here, zenoh is never opened, and the launcher sets
``OPENBLAS_NUM_THREADS=1`` for the server, since numpy's and scipy's OpenBLAS otherwise start a
worker thread at import; neither program calls BLAS).

Lifetimes: the server dies with the launcher (its parent-death signal, ``sitl.proc``); each child
dies with the server from its first instruction (SIGTERM and SIGINT are blocked across the fork
and the child sets its parent-death signal before it unblocks them), so a launcher killed with
SIGKILL takes every child with it. On SIGTERM the server forks no more, reports its children's
exit statuses as they end and exits once none is left; the launcher signals its children itself,
and only when the launcher is gone (SIGTERM from its death, or its end of the control socket
closed) does the server pass SIGTERM to them. Ctrl-C reaches every child from the terminal
itself; the server ignores it.

Control protocol (SOCK_SEQPACKET, one JSON object a message, file descriptors as SCM_RIGHTS):
  launcher -> server  {"op": "start", "name", "argv"}  fds [log, secrets pipe (optional)]
  server -> launcher  {"op": "ready", "pid", "warm_s"}
                      {"op": "started", "name", "pid"}  fds [pidfd of the child]
                      {"op": "exited", "pid", "code"}   (code as subprocess's returncode)
                      {"op": "error", "name", "message"}
"""

from __future__ import annotations

import argparse
import array
import gc
import json
import os
import select
import signal
import socket
import subprocess
import sys
import time
import traceback
from collections.abc import Callable
from pathlib import Path

from sitl.proc import Stopped, child_preexec, die_with_parent, set_process_name

ROLES = {"vehicle": "sitl.vehicle", "autopilot": "autopilot.main"}
MESSAGE_BYTES = 1 << 20
READY_TIMEOUT_S = 600.0  # a first run compiles the kernels: minutes on a loaded two-core machine
START_REPLY_S = 10.0  # a server that has not forked a child asked for this long is hung
STATUS_LOST = 255  # a child that ended after its server: its exit status went with the server
_HELD = {signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGCHLD}


class ForkServerError(RuntimeError):
    """A fork server that could not start (its log says why)."""


# ---------------------------------------------------------------- the server
def preload(role: str) -> tuple[str, Callable[[list[str]], int]]:
    """Import ``role``'s program and load (or compile and cache) its kernels, with the argument types
    every map and every built-in controller uses. Returns its name and its ``main``."""
    if role == "vehicle":
        from maps.loader import load_map
        from sitl.geometry import build_grid
        from sitl.vehicle import main, warm_kernels

        warm_kernels(build_grid(load_map("plain")), 4)  # the argument types are those of every map
        return "mav-sitl", main
    from autopilot.main import main, warm_every_controller

    warm_every_controller()
    return "mav-autopilot", main


def _recv(sock: socket.socket, max_fds: int, flags: int = 0) -> tuple[bytes, list[int]]:
    """One message and its descriptors (``socket.recv_fds`` of Python 3.11 drops ``flags``)."""
    fds = array.array("i")
    data, anc, _, _ = sock.recvmsg(MESSAGE_BYTES, socket.CMSG_LEN(max_fds * fds.itemsize), flags)
    for level, kind, payload in anc:
        if level == socket.SOL_SOCKET and kind == socket.SCM_RIGHTS:
            fds.frombytes(payload[: len(payload) - len(payload) % fds.itemsize])
    return data, list(fds)


def _threads() -> int:
    return len(os.listdir("/proc/self/task"))


class _Server:
    def __init__(self, sock: socket.socket, prog: str, main: Callable[[list[str]], int]):
        self.sock, self.prog, self.main = sock, prog, main
        self.server_pid = os.getpid()
        self.launcher_pid = os.getppid()
        self.kids: dict[int, tuple[int, str]] = {}  # pidfd -> (pid, name)
        self.poller = select.poll()
        self.poller.register(sock, select.POLLIN)
        self.stopping = False
        self.told = False

    def _send(self, msg: dict, fds: tuple[int, ...] = ()) -> None:
        if self.sock.fileno() < 0:
            return
        try:
            socket.send_fds(self.sock, [json.dumps(msg).encode()], list(fds))
        except OSError:  # the launcher is gone: stop
            self.stopping = True

    def _stop(self, signum, frame) -> None:
        self.stopping = True

    def run(self) -> int:
        signal.signal(signal.SIGTERM, self._stop)
        signal.signal(signal.SIGHUP, self._stop)
        while True:
            # The launcher signals its children itself; only without it are they told here.
            launcher_gone = os.getppid() != self.launcher_pid or self.sock.fileno() < 0
            if self.stopping and launcher_gone and not self.told:
                for pidfd in self.kids:
                    try:
                        signal.pidfd_send_signal(pidfd, signal.SIGTERM)
                    except OSError:
                        pass
                self.told = True
            if self.stopping and not self.kids:
                return 0
            for fd, _ in self.poller.poll(200):
                if fd == self.sock.fileno():
                    self._request()
                elif fd in self.kids:
                    self._reap(fd)

    def _request(self) -> None:
        try:
            data, fds = _recv(self.sock, 4)
        except OSError:
            data, fds = b"", []
        if not data:  # the launcher closed its end (or died)
            self.poller.unregister(self.sock)
            self.sock.close()
            self.stopping = True
            return
        msg = json.loads(data)
        try:
            if self.stopping:
                self._send({"op": "error", "name": msg["name"], "message": "the fork server is stopping"})
            else:
                self._fork(msg["name"], list(msg["argv"]), fds[0], fds[1] if len(fds) > 1 else None)
        finally:
            for fd in fds:
                os.close(fd)

    def _fork(self, name: str, argv: list[str], log_fd: int, secrets_fd: int | None) -> None:
        n = _threads()
        if n != 1:  # a forked copy would hold the locks of threads that do not exist in it
            self._send(
                {
                    "op": "error",
                    "name": name,
                    "message": f"the fork server runs {n} threads, not 1 (--no-fork-server)",
                }
            )
            return
        if secrets_fd is not None:
            argv = [*argv, "--secrets-fd", str(secrets_fd)]
        sys.stdout.flush()
        sys.stderr.flush()
        old = signal.pthread_sigmask(signal.SIG_BLOCK, _HELD)
        try:
            pid = os.fork()
            if pid == 0:
                code = 1
                try:
                    code = self._child(name, argv, log_fd, old)
                finally:
                    os._exit(code)
            pidfd = os.pidfd_open(pid)
            self.kids[pidfd] = (pid, name)
            self.poller.register(pidfd, select.POLLIN)
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)
        self._send({"op": "started", "name": name, "pid": pid}, (pidfd,))

    def _reap(self, pidfd: int) -> None:
        pid, _ = self.kids.pop(pidfd)
        self.poller.unregister(pidfd)
        os.close(pidfd)
        _, status = os.waitpid(pid, 0)
        self._send({"op": "exited", "pid": pid, "code": os.waitstatus_to_exitcode(status)})

    def _child(self, name: str, argv: list[str], log_fd: int, mask) -> int:
        """In the forked child, with the stop signals still blocked: tie its life to the server's,
        drop the server's descriptors, then run the program as its command line would."""
        die_with_parent()
        if os.getppid() != self.server_pid:  # the server died before the death signal was set
            return 143
        set_process_name(name)  # ps and top show "vehicle3"
        self.sock.close()
        for fd in self.kids:  # the pidfds of its older siblings
            os.close(fd)
        null = os.open(os.devnull, os.O_RDONLY)
        os.dup2(null, 0)
        os.close(null)
        os.dup2(log_fd, 1)
        os.dup2(log_fd, 2)
        os.close(log_fd)
        # As after an exec: KeyboardInterrupt on SIGINT, the other signals at their defaults (the
        # program's run_main installs its own handlers), nothing blocked.
        signal.signal(signal.SIGINT, signal.default_int_handler)
        for sig in (signal.SIGTERM, signal.SIGHUP, signal.SIGCHLD):
            signal.signal(sig, signal.SIG_DFL)
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)
        sys.argv = [self.prog, *argv]
        try:
            code = self.main(argv)
        except SystemExit as exc:  # argparse: --help, a bad flag
            code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
        except KeyboardInterrupt:  # a second signal while the program was already stopping
            code = 130
        except Stopped:
            code = 143
        except BaseException:
            traceback.print_exc()
            code = 1
        sys.stdout.flush()
        sys.stderr.flush()
        return int(code or 0)


def main(argv: list[str] | None = None) -> int:
    die_with_parent()
    p = argparse.ArgumentParser(prog="python -m sitl.forkserver", description=__doc__.split("\n\n")[0])
    p.add_argument("--role", required=True, choices=sorted(ROLES))
    p.add_argument("--control-fd", type=int, required=True, metavar="N")
    p.add_argument("--swarm", required=True, metavar="PREFIX", help="the swarm's key prefix (ps shows it)")
    args = p.parse_args(argv)
    signal.signal(signal.SIGINT, lambda signum, frame: None)  # Ctrl-C is each child's own
    sock = socket.socket(fileno=args.control_fd)
    t0 = time.perf_counter()
    prog, program = preload(args.role)
    warm_s = time.perf_counter() - t0
    gc.collect()
    gc.freeze()  # the children's collector then never writes to the pages they share with the server
    server = _Server(sock, prog, program)
    server._send({"op": "ready", "pid": os.getpid(), "warm_s": round(warm_s, 3), "threads": _threads()})
    print(f"fork server ({args.role}): ready, kernels loaded in {warm_s:.2f} s", file=sys.stderr, flush=True)
    return server.run()


# ---------------------------------------------------------------- the launcher's side
class ForkedProcess:
    """A child of a fork server, seen from the launcher as a ``subprocess.Popen`` is: ``pid``,
    ``returncode``, ``poll``, ``wait``, ``send_signal``, ``kill``. Signals go through its pidfd
    (never to a reused PID); its exit status comes from the server, which reaps it."""

    def __init__(self, server: ForkServer, name: str):
        self.server, self.name = server, name
        self.pid: int | None = None
        self.pidfd: int | None = None
        self.returncode: int | None = None

    def _gone(self) -> bool:
        if self.pidfd is None:
            return True
        return bool(select.select([self.pidfd], [], [], 0)[0])

    def poll(self) -> int | None:
        if self.returncode is None:
            self.server.pump(0.0)
        if self.returncode is None and self.server.closed and self._gone():
            self.returncode = STATUS_LOST
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            left = 0.2 if deadline is None else min(0.2, deadline - time.monotonic())
            if left <= 0:
                raise subprocess.TimeoutExpired(self.name, timeout)
            if self.server.closed:
                select.select([self.pidfd], [], [], left)
            else:
                self.server.pump(left)
        return self.returncode

    def send_signal(self, sig: int) -> None:
        give_up = time.monotonic() + START_REPLY_S
        while self.pidfd is None and self.returncode is None and not self.server.closed:
            if time.monotonic() > give_up:
                return
            self.server.pump(0.2)  # its start is still on its way
        if self.pidfd is not None and self.returncode is None:
            try:
                signal.pidfd_send_signal(self.pidfd, sig)
            except ProcessLookupError:
                pass

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


class ForkServer:
    """The launcher's end of one fork server: the server's process, its control socket and the
    children it forked for this launcher."""

    def __init__(self, role: str, prefix: str, log):
        self.role = role
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "sitl.forkserver", "--role", role]
                + ["--control-fd", str(theirs.fileno()), "--swarm", prefix],
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=log,
                close_fds=True,
                pass_fds=(theirs.fileno(),),
                preexec_fn=child_preexec,
                env={**os.environ, "OPENBLAS_NUM_THREADS": "1"},
            )
        finally:
            theirs.close()
        self.sock = ours
        self.closed = False
        self.ready: dict | None = None
        self.by_name: dict[str, ForkedProcess] = {}
        self.by_pid: dict[int, ForkedProcess] = {}

    def wait_ready(self, log_path: Path, timeout_s: float = READY_TIMEOUT_S) -> dict:
        deadline = time.monotonic() + timeout_s
        while self.ready is None:
            code = self.proc.poll()
            if code is not None or self.closed:
                raise ForkServerError(f"the {self.role} fork server exited with status {code} ({log_path})")
            if time.monotonic() > deadline:
                raise ForkServerError(
                    f"the {self.role} fork server not ready after {timeout_s:g} s ({log_path})"
                )
            self.pump(0.2)
        return self.ready

    def start(self, name: str, argv: list[str], log_fd: int, secrets_fd: int | None) -> ForkedProcess:
        """Ask for child ``name`` running the program with ``argv``; its PID arrives later
        (``pump``), so that the server forks every child while the launcher asks for the next."""
        child = ForkedProcess(self, name)
        self.by_name[name] = child
        fds = [log_fd] + ([secrets_fd] if secrets_fd is not None else [])
        try:
            socket.send_fds(
                self.sock, [json.dumps({"op": "start", "name": name, "argv": argv}).encode()], fds
            )
        except OSError:
            self.closed = True
        return child

    def pump(self, timeout_s: float) -> None:
        """Take every message the server has sent, waiting at most ``timeout_s`` for the first."""
        if self.closed or not select.select([self.sock], [], [], max(0.0, timeout_s))[0]:
            return
        while True:
            try:
                data, fds = _recv(self.sock, 2, socket.MSG_DONTWAIT)
            except BlockingIOError:
                return
            except OSError:
                data, fds = b"", []
            if not data:
                self.closed = True
                return
            self._take(json.loads(data), fds)

    def _take(self, msg: dict, fds: list[int]) -> None:
        op = msg["op"]
        if op == "ready":
            self.ready = msg
        elif op == "started":
            child = self.by_name[msg["name"]]
            child.pid, child.pidfd = int(msg["pid"]), fds[0]
            self.by_pid[child.pid] = child
        elif op == "exited" and int(msg["pid"]) in self.by_pid:
            self.by_pid[int(msg["pid"])].returncode = int(msg["code"])
        elif op == "error":
            child = self.by_name[msg["name"]]
            print(f"mav-swarm: {child.name}: not started: {msg['message']}", file=sys.stderr, flush=True)
            child.returncode = 1

    def close(self) -> None:
        self.sock.close()
        self.closed = True
        for child in self.by_name.values():
            if child.pidfd is not None:
                os.close(child.pidfd)
                child.pidfd = None


if __name__ == "__main__":
    sys.exit(main())

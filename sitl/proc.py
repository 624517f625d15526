"""Process plumbing shared by the swarm's programs: one-line errors, clean exits on signals, and
children that do not outlive the launcher.

Signals: SIGINT (a terminal's Ctrl-C, sent to the whole process group) raises KeyboardInterrupt in
every program, even one started with SIGINT ignored (a background job of a non-interactive shell
inherits SIG_IGN, and Python then installs no handler of its own: ``restore_sigint``); SIGTERM and
SIGHUP raise ``Stopped``. Children of the launcher get SIGTERM from the kernel when the launcher
dies, from the moment they are forked (``child_preexec``), not only once their imports are done."""

from __future__ import annotations

import _signal
import contextlib
import ctypes
import os
import signal
import sys
from collections.abc import Callable, Iterator

_PR_SET_PDEATHSIG = 1
_PR_SET_NAME = 15
try:  # loaded here, in the parent, so that the forked child only makes the call
    _LIBC = ctypes.CDLL(None, use_errno=True)
except OSError:  # pragma: no cover - not Linux
    _LIBC = None


class Stopped(Exception):
    """Raised in the main thread by SIGTERM (or SIGHUP): stop now, cleanly."""


class UsageError(Exception):
    """A bad argument or file: one line on stderr, exit status 2."""


def die_with_parent() -> None:
    """Ask the kernel to send SIGTERM to this process when its parent dies (Linux), so that a
    launcher killed with SIGKILL leaves no child behind."""
    try:
        _LIBC.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    except (OSError, AttributeError):
        pass


def set_process_name(name: str) -> None:
    """This process's name as ``ps`` and ``top`` show it (Linux: 15 bytes at most)."""
    try:
        _LIBC.prctl(_PR_SET_NAME, name.encode()[:15], 0, 0, 0)
    except (OSError, AttributeError):
        pass


def child_preexec() -> None:
    """``preexec_fn`` of every child the launcher starts, run in the forked child before exec:
    the parent-death signal (kept across exec) and SIGINT back to its default disposition (an
    ignored SIGINT would be inherited across exec and leave the child deaf to Ctrl-C). Only safe
    while the launcher has no other thread (it starts its threads after the children)."""
    die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_DFL)


_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
_STOP_SIGNAL_NUMBERS = tuple(int(s) for s in _STOP_SIGNALS)


@contextlib.contextmanager
def signals_deferred() -> Iterator[None]:
    """SIGINT, SIGTERM and SIGHUP held back inside the block and delivered at its end: a step
    that has begun to change the state finishes, so what an interrupted run records is a state
    it really reached. Main thread only (as ``signal.signal``).

    Held by their Python handlers, not by the signal mask: a process with more than one thread
    (numpy's OpenBLAS thread, zenoh's runtime) has the kernel deliver a blocked signal to another
    thread, and CPython then runs the handler in the main thread all the same. Inside the block
    each stop signal's handler only notes the first signal that came (an ignored signal stays
    ignored); at its end the handlers are put back and that signal is raised again, so whatever
    handler the program has, or the default action, takes it then."""
    came: list[int] = []

    def note(signum, frame):
        if not came:
            came.append(signum)

    # The C module's calls, not ``signal``'s wrappers: the same handlers, without converting
    # each number and handler to an enum and back, which cost the arbiter about 60 us a step.
    # None: a handler set outside Python, left alone.
    old = {sig: h for sig in _STOP_SIGNAL_NUMBERS if (h := _signal.getsignal(sig)) is not None}
    for sig, handler in old.items():
        if handler != _signal.SIG_IGN:
            _signal.signal(sig, note)
    try:
        yield
    finally:
        for sig, handler in old.items():
            _signal.signal(sig, handler)
        if came:
            _signal.raise_signal(came[0])


def ignore_stop_signals() -> None:
    """From now on SIGINT, SIGTERM and SIGHUP change nothing: an interrupted program is writing
    its record of what it did and must not be cut off half-way by a second Ctrl-C or its
    launcher's SIGTERM (the launcher's SIGKILL after its grace period still ends it)."""
    for sig in _STOP_SIGNALS:
        signal.signal(sig, signal.SIG_IGN)


def restore_sigint() -> None:
    """If SIGINT is ignored (inherited from a background job's shell), take it back: Ctrl-C and
    ``kill -INT`` then raise KeyboardInterrupt as in a foreground program."""
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


def _raise_stopped(signum, frame):
    raise Stopped(signal.Signals(signum).name)


def install_stop_handlers() -> None:
    restore_sigint()
    signal.signal(signal.SIGTERM, _raise_stopped)
    signal.signal(signal.SIGHUP, _raise_stopped)


def _stop_once(signum, frame):
    ignore_stop_signals()  # before anything else runs: no window for a second signal to land in
    if signum == signal.SIGINT:
        raise KeyboardInterrupt
    raise Stopped(signal.Signals(signum).name)


def stop_once_handlers() -> None:
    """SIGINT raises KeyboardInterrupt and SIGTERM or SIGHUP ``Stopped``, as with
    ``install_stop_handlers``, but only the first of them: the handler ignores all three before it
    raises. For a program that writes its record once stopped (the arbiter, ``mav-gs fly``): a
    Ctrl-C reaches it from the terminal and again from its launcher, and a second signal landing
    between the first one's raise and the program's own ``ignore_stop_signals`` would cut the
    record off (seen once in six Ctrl-C tests on a machine at load 100)."""
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, _stop_once)


def run_main(prog: str, fn: Callable[[], int]) -> int:
    """``_run_main``, then the stop signals back at their defaults: a signal that comes while
    the interpreter shuts down (a launcher's SIGTERM after a Ctrl-C the program already took)
    ends it quietly instead of raising into its exit."""
    try:
        return _run_main(prog, fn)
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            signal.signal(sig, signal.SIG_DFL)


def _run_main(prog: str, fn: Callable[[], int]) -> int:
    """Run ``fn``; turn the errors a user can cause into one line and exit status 2, Ctrl-C into
    130 and SIGTERM into 143, never a traceback for those."""
    install_stop_handlers()
    try:
        rc = int(fn() or 0)
        sys.stdout.flush()  # a closed pipe (`mav-swarm up --json | head`) shows here, not at exit
        return rc
    except UsageError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except Stopped:
        return 143
    except ValueError as exc:  # MapError, GenomeError, ScenarioError carry user_facing = True
        if getattr(exc, "user_facing", False):
            print(f"{prog}: error: {exc}", file=sys.stderr)
            return 2
        raise
    except BrokenPipeError:  # stdout's reader went away: nothing to say (sitl.cli_errors: 141)
        from sitl.cli_errors import EXIT_BROKEN_PIPE

        try:
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except (OSError, ValueError):
            pass
        return EXIT_BROKEN_PIPE
    except OSError as exc:  # full disk, read-only, permission: exit 1, the convention of sitl.cli_errors
        from sitl.cli_errors import EXIT_RUNTIME, os_error_line

        print(f"{prog}: error: {os_error_line(exc)}", file=sys.stderr)
        return EXIT_RUNTIME
    except MemoryError as exc:
        from sitl.cli_errors import EXIT_RUNTIME, memory_error_line

        print(f"{prog}: error: {memory_error_line(exc)}", file=sys.stderr)
        return EXIT_RUNTIME


def process_start_s() -> float:
    """Seconds since this process started (for start-up measurements)."""
    try:
        with open(f"/proc/{os.getpid()}/stat") as fh:
            start_ticks = int(fh.read().rsplit(")", 1)[1].split()[19])
        with open("/proc/uptime") as fh:
            uptime = float(fh.read().split()[0])
        return uptime - start_ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return float("nan")

"""Process plumbing shared by the swarm's programs: one-line errors, clean exits on signals, and
children that do not outlive the launcher."""

from __future__ import annotations

import ctypes
import os
import signal
import sys
from collections.abc import Callable

_PR_SET_PDEATHSIG = 1


class Stopped(Exception):
    """Raised in the main thread by SIGTERM (or SIGHUP): stop now, cleanly."""


class UsageError(Exception):
    """A bad argument or file: one line on stderr, exit status 2."""


def die_with_parent() -> None:
    """Ask the kernel to send SIGTERM to this process when its parent dies (Linux), so that a
    launcher killed with SIGKILL leaves no child behind."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    except (OSError, AttributeError):
        pass


def _raise_stopped(signum, frame):
    raise Stopped(signal.Signals(signum).name)


def install_stop_handlers() -> None:
    signal.signal(signal.SIGTERM, _raise_stopped)
    signal.signal(signal.SIGHUP, _raise_stopped)


def run_main(prog: str, fn: Callable[[], int]) -> int:
    """Run ``fn``; turn the errors a user can cause into one line and exit status 2, Ctrl-C into
    130 and SIGTERM into 143, never a traceback for those."""
    install_stop_handlers()
    try:
        return int(fn() or 0)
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

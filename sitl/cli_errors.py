"""How every command-line program of the project ends when it fails: one line on stderr, never a
traceback, and an exit status that says what went wrong. ``mav-gs`` (``ground_station.cli``) and
the swarm's programs (``mav-sitl``, ``mav-autopilot``, ``mav-swarm``, through
``sitl.proc.run_main``) follow the same convention:

    0    done
    1    the command was well-formed but the machine could not carry it out: the system refused
         a read or a write (disk full, read-only file system, permission, a path that vanished;
         the line names the path) or memory ran out. Fix the cause and run it again (an
         interrupted evolution run resumes with ``--resume``).
    2    bad input: a flag, a file or a value the user gave; the line names the flag, or the file
         and its field or key (``UserError``, ``UsageError`` and the ``user_facing`` ValueErrors:
         ConfigError, GenomeError, MapError, ScenarioError, RunDirError)
    130  interrupted by Ctrl-C (SIGINT), also while the program is still importing its modules
    141  its output was cut off: stdout is a pipe whose reader closed it (``mav-gs genome show
         g.npz | head -1``). Nothing is printed, no traceback: the status a program killed by
         SIGPIPE has (128 + 13), as ``cat`` or ``yes`` have in the same pipe, so a script under
         ``set -o pipefail`` sees the cut-off output as it would theirs
    143  stopped by SIGTERM

Any other exception is a bug and keeps its traceback. This module imports nothing heavy: it runs
before and around the imports a Ctrl-C may interrupt.
"""

from __future__ import annotations

import errno
import os

EXIT_RUNTIME = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130
EXIT_BROKEN_PIPE = 141
EXIT_STOPPED = 143


def os_error_line(exc: OSError) -> str:
    """'PATH: No space left on device (ENOSPC)' for an OSError; both paths when it has two (a
    rename); the message alone when it names none."""
    reason = exc.strerror or str(exc) or type(exc).__name__
    code = errno.errorcode.get(exc.errno) if isinstance(exc.errno, int) else None
    if code and code not in reason:
        reason = f"{reason} ({code})"
    paths = [os.fsdecode(p) for p in (exc.filename, exc.filename2) if p is not None]
    if not paths:
        return reason
    return f"{' -> '.join(paths)}: {reason}"


def memory_error_line(exc: MemoryError) -> str:
    """What ran out, in numpy's words when it says (``Unable to allocate 113. GiB for an array
    with shape ...``)."""
    detail = str(exc)
    return f"out of memory{': ' + detail if detail else ''}"

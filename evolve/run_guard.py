"""What guards a run while it is active: the exclusive lock on its directory (one trainer per
run directory; ``mav-gs runs`` reads it to tell a live run) and the SIGINT guard (the first
Ctrl-C asks the run to stop after the current generation, a second one aborts at once).
"""

from __future__ import annotations

import contextlib
import fcntl
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from evolve import run_dir as rd


@contextlib.contextmanager
def dir_lock(run_dir: Path) -> Iterator[None]:
    """An exclusive lock on DIR/.lock for the run's lifetime (released by the OS on kill -9)."""
    fh = open(run_dir / rd.LOCK_FILE, "a+")  # noqa: SIM115 - held for the whole block
    try:
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise rd.RunDirError(f"{run_dir}: another mav-gs evolve is running in this directory") from None
        yield
    finally:
        fh.close()


@contextlib.contextmanager
def sigint_guard(enabled: bool, request_stop: Callable[[], None]) -> Iterator[None]:
    """While active (``enabled``, and in the main thread, the only one that may set a handler):
    the first SIGINT calls ``request_stop`` and says so on stderr, a second raises
    KeyboardInterrupt. The previous handler is restored on exit."""
    if not enabled or threading.current_thread() is not threading.main_thread():
        yield
        return
    count = 0

    def handler(signum: int, frame: Any) -> None:
        nonlocal count
        count += 1
        if count > 1:
            raise KeyboardInterrupt
        request_stop()
        print(
            "\nmav-gs evolve: finishing this generation, then stopping (Ctrl-C again to abort)",
            file=sys.stderr,
            flush=True,
        )

    old = signal.signal(signal.SIGINT, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)

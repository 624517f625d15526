"""``sitl.proc.stop_once_handlers``: the first stop signal raises, and every later one is already
ignored when it arrives, so a program writing its record (the arbiter, ``mav-gs fly``) is not cut
off by the second copy of a Ctrl-C that reaches it from the terminal and from its launcher."""

import os
import signal

import pytest

from sitl.proc import Stopped, stop_once_handlers

STOPS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


@pytest.fixture
def saved_handlers():
    old = {s: signal.getsignal(s) for s in STOPS}
    yield
    for s, h in old.items():
        signal.signal(s, h)


@pytest.mark.parametrize(
    "first, raised", [(signal.SIGINT, KeyboardInterrupt), (signal.SIGTERM, Stopped), (signal.SIGHUP, Stopped)]
)
def test_the_first_stop_raises_and_the_next_ones_change_nothing(first, raised, saved_handlers):
    stop_once_handlers()
    with pytest.raises(raised):
        os.kill(os.getpid(), first)
        signal.sigtimedwait([], 0)  # a no-op system call: Python runs the handler before it returns
    assert all(signal.getsignal(s) is signal.SIG_IGN for s in STOPS)
    for s in STOPS:  # the launcher's SIGTERM, a second Ctrl-C, a hang-up: all ignored now
        os.kill(os.getpid(), s)
    signal.sigtimedwait([], 0)

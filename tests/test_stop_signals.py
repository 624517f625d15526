"""``sitl.proc.stop_once_handlers``: the first stop signal raises, and every later one is already
ignored when it arrives, so a program writing its record (the arbiter, ``mav-gs fly``) is not cut
off by the second copy of a Ctrl-C that reaches it from the terminal and from its launcher. And
``sitl.proc.signals_deferred``: a stop signal that comes inside the block is taken at its end, in a
process with other threads too (where a signal mask on the main thread would not hold it)."""

import os
import signal
import threading
import time

import numpy as np
import pytest

from sitl.proc import Stopped, signals_deferred, stop_once_handlers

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


@pytest.mark.parametrize("stop", [signal.SIGTERM, signal.SIGINT])
def test_a_stop_signal_inside_a_deferred_block_is_taken_at_its_end(stop, saved_handlers):
    """Sent from another thread while the main thread runs the block (numpy's OpenBLAS thread is
    up too): the block runs to its end, then the program's own handler raises, once."""
    np.ones((64, 64)) @ np.ones((64, 64))  # OpenBLAS threads, as in the arbiter
    stop_once_handlers()
    steps = []
    sent = threading.Event()
    raised = KeyboardInterrupt if stop == signal.SIGINT else Stopped
    with pytest.raises(raised):
        with signals_deferred():
            threading.Thread(target=lambda: (os.kill(os.getpid(), stop), sent.set())).start()
            assert sent.wait(10)
            t_end = time.monotonic() + 0.2
            while time.monotonic() < t_end:  # bytecodes run: an undeferred handler would raise here
                steps.append(1)
            signal.sigtimedwait([], 0)
            steps.append("end")
    assert steps[-1] == "end"
    assert all(signal.getsignal(s) is signal.SIG_IGN for s in STOPS)  # the handler's own first-only rule


def test_an_ignored_signal_stays_ignored_in_a_deferred_block(saved_handlers):
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    with signals_deferred():
        os.kill(os.getpid(), signal.SIGTERM)
        signal.sigtimedwait([], 0)
    signal.sigtimedwait([], 0)
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_IGN

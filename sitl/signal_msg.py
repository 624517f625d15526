"""The signal message of the swarm's bus: what autopilot i sent its teammates at step k.

Key ``<prefix>/signal/<i>`` (``sitl.bus_config.Keys.signal``): autopilot i publishes there, and only
there (the bus's access control, ``sitl.bus_config.swarm_acl``); every autopilot subscribes to
``<prefix>/signal/*``. The arbiter never relays it: the autopilots hear one another directly
through the router, as the signal rule of the world model says (``autopilot.signals``,
``docs/MODEL.md`` "Signals"): what MAV i sends at step k its teammates hear at step k + 1.

The payload is a little-endian struct: version, step k, instance i, K, then K float64 values,
each already at wire precision (``maps.wire.signal_roundtrip``: one of 256 levels in [0, 1]).
``check`` says what is wrong with one whose values cannot be: another instance than its key's,
the wrong number of channels, a step outside the window the receiver expects, a value that is
not finite, outside [0, 1] or off the wire's levels (the batch world could never have sent it).

``SignalLog`` is what a listener that never relays them (the arbiter, which records them into its
trace and its trace rows) keeps of the signals: each step's values per autopilot, checked, once.
``SIGNAL_WAIT_S`` is how long a receiver waits for a signal that should come (the autopilots for
their teammates', the arbiter for those of the vehicles that moved) before it reads 0.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import numpy as np

from maps.wire import signal_roundtrip

VERSION = 1
# A signal missing this long reads 0, and its sender is not waited for again until it is heard:
# an autopilot that died must not slow the swarm down every step (its vehicle's failsafe,
# --command-timeout, is 2 s by default).
SIGNAL_WAIT_S = 1.0


def signals_problem(values) -> str | None:  # noqa: ANN001 - an array of any shape
    """What is wrong with ``values`` as signals that crossed the wire, or None: each must be
    finite, in [0, 1] and one of the byte's levels (what the batch world could have sent). The
    check of the signal message and of the trace row's signal field (``sitl.bus_messages.TraceRowMsg``)."""
    for v in np.asarray(values, np.float64).ravel():
        if not (math.isfinite(v) and 0.0 <= v <= 1.0):
            return "a signal is not finite or outside [0, 1]"
        if signal_roundtrip(v) != v:
            return "a signal off the wire's levels"
    return None


@dataclass
class SignalMsg:
    k: int  # the step it was sent at
    i: int  # the sender's instance
    values: np.ndarray  # (K,) float64, each at wire precision

    _HEAD = struct.Struct("<BIHB")

    def pack(self) -> bytes:
        vals = np.ascontiguousarray(self.values, np.float64)
        return self._HEAD.pack(VERSION, self.k, self.i, vals.shape[0]) + vals.tobytes()

    @classmethod
    def unpack(cls, b: bytes) -> SignalMsg | None:
        h = cls._HEAD
        if len(b) < h.size:
            return None
        ver, k, i, n_sig = h.unpack_from(b)
        if ver != VERSION or len(b) != h.size + 8 * n_sig:
            return None
        return cls(k, i, np.frombuffer(b, np.float64, n_sig, h.size))

    def check(self, i: int, n_signals: int, lo: int, hi: int) -> str | None:
        """What is wrong with this as autopilot ``i``'s signal of ``n_signals`` channels, sent at a
        step in [lo, hi], or None."""
        if self.i != i:
            return f"autopilot {self.i} on autopilot {i}'s key"
        if self.values.shape[0] != n_signals:
            return f"{self.values.shape[0]} signals, expected {n_signals}"
        if not lo <= self.k <= hi:
            return f"step {self.k}, expected {lo}" + (f" to {hi}" if hi > lo else "")
        return signals_problem(self.values)


class SignalLog:
    """The signals of a swarm of N autopilots with K channels, as a listener records them:
    ``values`` (T, N, K) row k holds what each autopilot sent at step k (0 until heard); ``moved``
    (T, N) is the listener's to fill: vehicle i moved at step k, so its autopilot sent a signal
    (``awaited`` names, of the vehicles that moved, those not yet heard). An autopilot that
    missed ``SIGNAL_WAIT_S`` once is ``unheard``: not awaited again until a signal of it comes (a
    dead autopilot, whose vehicle flies on in its failsafe, must not hold up every step)."""

    def __init__(self, prefix: str, values: np.ndarray, max_steps: int):
        self.key_head = f"{prefix}/signal/"
        self.values = values
        self.max_steps = int(max_steps)
        self.seen = np.zeros(values.shape[:2], np.bool_)
        self.moved = np.zeros(values.shape[:2], np.bool_)
        self.unheard: set[int] = set()

    def take(self, key: str, payload: bytes) -> bool | None:
        """None: ``key`` is no signal key; True: recorded; False: refused (garbage, another's key,
        a step outside the episode, a second signal of a step)."""
        if not key.startswith(self.key_head):
            return None
        n, n_sig = self.values.shape[1], self.values.shape[2]
        m = SignalMsg.unpack(payload)
        if m is None or key != f"{self.key_head}{m.i}" or not 0 <= m.i < n:
            return False
        if m.check(m.i, n_sig, 0, self.max_steps - 1) is not None or self.seen[m.k, m.i]:
            return False
        self.values[m.k, m.i] = m.values
        self.seen[m.k, m.i] = True
        self.unheard.discard(m.i)
        return True

    def awaited(self, k: int, movers) -> list[int]:  # noqa: ANN001 - instances
        """Those of the autopilots ``movers`` (whose vehicles moved at step ``k``) whose signal of
        step ``k`` is not yet in, but those ``unheard``."""
        return [int(i) for i in sorted(movers) if not self.seen[k, i] and i not in self.unheard]

    def flown(self, k: int) -> np.ndarray:
        """(N, K) what each autopilot sent at step ``k``, 0 where its vehicle did not move then (an
        autopilot whose vehicle was lost in that step may have sent one: it was never flown)."""
        return np.where(self.moved[k, :, None], self.values[k], 0.0)

    def keep_flown(self) -> None:
        """Clear every signal of a step its vehicle did not move in: the trace then holds, as the
        batch world's does, only what each MAV sent at the steps it flew."""
        self.values[~self.moved] = 0.0

"""The signal message of the swarm's bus: what autopilot i sent its teammates at step k.

Key ``<prefix>/signal/<i>`` (``sitl.bus.Keys.signal``): autopilot i publishes there, and only
there (the bus's access control, ``sitl.bus.swarm_acl``); every autopilot subscribes to
``<prefix>/signal/*``. The arbiter never relays it: the autopilots hear one another directly
through the router, as the signal rule of the world model says (``autopilot.signals``,
``docs/MODEL.md`` "Signals"): what MAV i sends at step k its teammates hear at step k + 1.

The payload is a little-endian struct: version, step k, instance i, K, then K float64 values,
each already at wire precision (``maps.wire.signal_roundtrip``: one of 256 levels in [0, 1]).
``check`` says what is wrong with one whose values cannot be: another instance than its key's,
the wrong number of channels, a step outside the window the receiver expects, a value that is
not finite, outside [0, 1] or off the wire's levels (the batch world could never have sent it).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import numpy as np

from maps.wire import signal_roundtrip

VERSION = 1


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
        for v in self.values:
            if not (math.isfinite(v) and 0.0 <= v <= 1.0):
                return "a signal is not finite or outside [0, 1]"
            if signal_roundtrip(v) != v:
                return "a signal off the wire's levels"
        return None

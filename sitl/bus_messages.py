"""The binary messages of the swarm's lockstep, as they travel on the zenoh bus (``sitl.bus``;
their keys: ``sitl.bus_config``).

Messages are little-endian structs (``StateMsg``, ``BroadcastMsg``, ``MoveMsg``, ``TraceRowMsg``);
a receiver ignores a message of another version or the wrong length, and ``check`` says what is
wrong with one whose values cannot be (a step out of sequence, a non-finite number, an unknown
code, the wrong number of MAVs), so that the receiver drops it and counts it. The final message
(``pack_final``) is the outcome JSON followed by the trace (.npz bytes).
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass

import numpy as np

from sitl.params import LOST, MAX_STEPS, MAX_TURN_RAD, SONAR_RANGE_M, TARGET_STATE_NAMES
from sitl.signal_msg import signals_problem

VERSION = 1
N_END_REASONS = LOST + 1
N_TARGET_STATES = len(TARGET_STATE_NAMES)
MAX_ABS_M = 1e7  # no position of any map is farther from its origin
MOVE_FLAGS = 0x07  # MOVE_TAG | MOVE_LATE | MOVE_FAILSAFE


# The checks run on every message a vehicle, an autopilot or the arbiter takes, so they use Python's
# builtins over ``tolist()`` (C loops, well under a microsecond for a swarm's arrays) rather than
# numpy reductions (several microseconds each, a sizeable share of a vehicle's step).
def _out_of(values: list, lo, hi) -> bool:
    """Whether a number of ``values`` is below ``lo`` or above ``hi``; NaN is out. A sum holding
    NaN is NaN (and an inf among the values is out of any finite bounds), so with it min and
    max, which NaN would fool, decide exactly what a test of every value would."""
    if not values:
        return False
    s = sum(values)
    return s != s or min(values) < lo or max(values) > hi


def _bad_positions(*arrays) -> bool:
    """Whether a value is not finite or farther than MAX_ABS_M from the origin."""
    return any(_out_of(a.tolist(), -MAX_ABS_M, MAX_ABS_M) for a in arrays)


def _bad_codes(reason, target_state) -> bool:
    return _out_of(reason.tolist(), 0, N_END_REASONS - 1) or not 0 <= int(target_state) < N_TARGET_STATES


FLAG_OVER = 0x01


@dataclass
class StateMsg:
    """State k as the arbiter resolved it: true positions (m, float64) and end reasons of all
    N MAVs, the target's true position and state. What a vehicle's sonar needs, nothing more."""

    k: int
    over: bool
    tx_m: float
    ty_m: float
    target_state: int
    x_m: np.ndarray  # (N,) float64
    y_m: np.ndarray  # (N,) float64
    reason: np.ndarray  # (N,) int8
    end_step: np.ndarray  # (N,) int32

    _HEAD = struct.Struct("<BIBddBH")

    def pack(self) -> bytes:
        n = self.x_m.shape[0]
        return (
            self._HEAD.pack(
                VERSION, self.k, FLAG_OVER if self.over else 0, self.tx_m, self.ty_m, self.target_state, n
            )
            + np.ascontiguousarray(self.x_m, np.float64).tobytes()
            + np.ascontiguousarray(self.y_m, np.float64).tobytes()
            + np.ascontiguousarray(self.reason, np.int8).tobytes()
            + np.ascontiguousarray(self.end_step, np.int32).tobytes()
        )

    @classmethod
    def unpack(cls, b: bytes) -> StateMsg | None:
        h = cls._HEAD
        if len(b) < h.size:
            return None
        ver, k, flags, tx, ty, ts, n = h.unpack_from(b)
        if ver != VERSION or len(b) != h.size + n * 21:
            return None
        o = h.size
        x = np.frombuffer(b, np.float64, n, o)
        y = np.frombuffer(b, np.float64, n, o + 8 * n)
        r = np.frombuffer(b, np.int8, n, o + 16 * n)
        e = np.frombuffer(b, np.int32, n, o + 17 * n)
        return cls(k, bool(flags & FLAG_OVER), tx, ty, ts, x, y, r, e)

    def check(self, n: int, k: int) -> str | None:
        """What is wrong with this as state ``k`` of ``n`` MAVs, or None."""
        if self.k != k:
            return f"step {self.k}, expected {k}"
        if self.x_m.shape[0] != n:
            return f"{self.x_m.shape[0]} MAVs, expected {n}"
        if _bad_positions(self.x_m, self.y_m) or _out_of([self.tx_m, self.ty_m], -MAX_ABS_M, MAX_ABS_M):
            return "a position is not finite or out of range"
        if _bad_codes(self.reason, self.target_state):
            return "an unknown end reason or target state"
        if _out_of(self.end_step.tolist(), 0, k):
            return "an end step out of range"
        return None


@dataclass
class BroadcastMsg:
    """The target broadcast of state k (position in degE7, state UNTAGGED/TAGGED/CAPTURED) with
    every MAV's own broadcast position (degE7, as the vehicle encoded it) and flying flag."""

    k: int
    over: bool
    target_lat_e7: int
    target_lon_e7: int
    target_state: int
    lat_e7: np.ndarray  # (N,) int32
    lon_e7: np.ndarray  # (N,) int32
    flying: np.ndarray  # (N,) uint8

    _HEAD = struct.Struct("<BIBiiBH")

    def pack(self) -> bytes:
        n = self.lat_e7.shape[0]
        return (
            self._HEAD.pack(
                VERSION,
                self.k,
                FLAG_OVER if self.over else 0,
                self.target_lat_e7,
                self.target_lon_e7,
                self.target_state,
                n,
            )
            + np.ascontiguousarray(self.lat_e7, np.int32).tobytes()
            + np.ascontiguousarray(self.lon_e7, np.int32).tobytes()
            + np.ascontiguousarray(self.flying, np.uint8).tobytes()
        )

    @classmethod
    def unpack(cls, b: bytes) -> BroadcastMsg | None:
        h = cls._HEAD
        if len(b) < h.size:
            return None
        ver, k, flags, tla, tlo, ts, n = h.unpack_from(b)
        if ver != VERSION or len(b) != h.size + n * 9:
            return None
        o = h.size
        return cls(
            k,
            bool(flags & FLAG_OVER),
            tla,
            tlo,
            ts,
            np.frombuffer(b, np.int32, n, o),
            np.frombuffer(b, np.int32, n, o + 4 * n),
            np.frombuffer(b, np.uint8, n, o + 8 * n),
        )

    def check(self, n: int, k: int) -> str | None:
        """What is wrong with this as broadcast ``k`` of ``n`` MAVs, or None."""
        if self.k != k:
            return f"step {self.k}, expected {k}"
        if self.lat_e7.shape[0] != n:
            return f"{self.lat_e7.shape[0]} MAVs, expected {n}"
        if not 0 <= self.target_state < N_TARGET_STATES or _out_of(self.flying.tolist(), 0, 1):
            return "an unknown target state or flying flag"
        return None


MOVE_TAG = 0x01
MOVE_LATE = 0x02
MOVE_FAILSAFE = 0x04


@dataclass
class MoveMsg:
    """Vehicle i's step k: its state after phases 2-3 (true pose, energy, own end reason),
    the tag output it received, what it sensed at state k, the turn it applied, and its own
    broadcast position (degE7) of the new state."""

    k: int
    i: int
    x_m: float
    y_m: float
    heading_rad: float
    energy: float
    reason: int
    end_step: int
    flags: int
    lat_e7: int
    lon_e7: int
    range_cm: tuple[int, int, int]
    turn_rad: float

    _S = struct.Struct("<BIHddddbiBiiHHHd")

    def pack(self) -> bytes:
        return self._S.pack(
            VERSION,
            self.k,
            self.i,
            self.x_m,
            self.y_m,
            self.heading_rad,
            self.energy,
            self.reason,
            self.end_step,
            self.flags,
            self.lat_e7,
            self.lon_e7,
            *self.range_cm,
            self.turn_rad,
        )

    @classmethod
    def unpack(cls, b: bytes) -> MoveMsg | None:
        if len(b) != cls._S.size:
            return None
        t = cls._S.unpack(b)
        if t[0] != VERSION:
            return None
        return cls(
            t[1], t[2], t[3], t[4], t[5], t[6], t[7], t[8], t[9], t[10], t[11], (t[12], t[13], t[14]), t[15]
        )

    def check(self, i: int, k: int) -> str | None:
        """What is wrong with this as vehicle ``i``'s move of step ``k``, or None."""
        if self.i != i:
            return f"vehicle {self.i} on vehicle {i}'s key"
        if self.k != k:
            return f"step {self.k}, expected {k}"
        vals = (self.x_m, self.y_m, self.heading_rad, self.energy, self.turn_rad)
        if not all(math.isfinite(v) for v in vals) or max(abs(self.x_m), abs(self.y_m)) > MAX_ABS_M:
            return "a value is not finite or out of range"
        if not 0.0 <= self.heading_rad < 2.0 * math.pi or abs(self.turn_rad) > MAX_TURN_RAD * (1 + 1e-6):
            return "a heading or turn out of range"
        if (
            not 0 <= self.reason < N_END_REASONS
            or not 0 <= self.end_step <= k + 1
            or self.flags & ~MOVE_FLAGS
        ):
            return "an unknown end reason, end step or flag"
        if max(self.range_cm) > round(SONAR_RANGE_M * 100) + 1:
            return "a sonar range out of range"
        return None


@dataclass
class TraceRowMsg:
    """One resolved step for a recorder: what step ``k - 1`` sensed and decided (ranges in cm,
    applied turn, tag fired, and with signals what each MAV sent; zeros for ``k = 0``) and state
    ``k`` (true pose, end reason, end step, energy and tag distance of every MAV, the target's
    position and state): the per-step fields of ``evolve.evaluator.Trace`` plus what an outcome
    needs, so that the ground station can write outcome.json and flight.rrd up to the last step if
    the arbiter stops answering.

    ``signal`` (N, K) exists only with signals (K >= 1): it travels after the other fields as the
    byte K and N·K float64 values, each on the wire's levels (0 for a MAV that did not fly step
    k - 1). K = 0 packs no trailer: the bytes of a trace row before there were signals."""

    k: int
    tx_m: float
    ty_m: float
    target_state: int
    x_m: np.ndarray  # (N,) float64
    y_m: np.ndarray
    heading_rad: np.ndarray
    energy: np.ndarray
    tag_distance_m: np.ndarray  # NaN where the MAV did not tag
    turn_rad: np.ndarray  # step k - 1
    reason: np.ndarray  # (N,) int8
    end_step: np.ndarray  # (N,) int32
    ranges_cm: np.ndarray  # (N, 3) int32, step k - 1
    tag: np.ndarray  # (N,) bool, step k - 1
    signal: np.ndarray | None = None  # (N, K) float64, step k - 1; None or K = 0: no signals

    _HEAD = struct.Struct("<BIddBH")
    _F64 = ("x_m", "y_m", "heading_rad", "energy", "tag_distance_m", "turn_rad")
    _PER_MAV = 8 * len(_F64) + 1 + 4 + 12 + 1  # bytes of one MAV before the signal trailer

    @property
    def n_signals(self) -> int:
        return 0 if self.signal is None else int(np.shape(self.signal)[-1])

    def pack(self) -> bytes:
        n = self.x_m.shape[0]
        parts = [self._HEAD.pack(VERSION, self.k, self.tx_m, self.ty_m, self.target_state, n)]
        parts += [np.ascontiguousarray(getattr(self, f), np.float64).tobytes() for f in self._F64]
        parts += [
            np.ascontiguousarray(self.reason, np.int8).tobytes(),
            np.ascontiguousarray(self.end_step, np.int32).tobytes(),
            np.ascontiguousarray(self.ranges_cm, np.int32).reshape(n, 3).tobytes(),
            np.ascontiguousarray(self.tag, np.bool_).tobytes(),
        ]
        if self.n_signals:
            parts += [
                struct.pack("<B", self.n_signals),
                np.ascontiguousarray(self.signal, np.float64).reshape(n, self.n_signals).tobytes(),
            ]
        return b"".join(parts)

    @classmethod
    def unpack(cls, b: bytes) -> TraceRowMsg | None:
        h = cls._HEAD
        if len(b) < h.size:
            return None
        ver, k, tx, ty, ts, n = h.unpack_from(b)
        end = h.size + n * cls._PER_MAV  # where the signal trailer starts, if any
        if ver != VERSION or len(b) < end:
            return None
        n_sig = 0  # no trailer: a row without signals
        if len(b) > end:
            n_sig = b[end]
            if not n_sig or len(b) != end + 1 + 8 * n * n_sig:
                return None
        o = h.size
        f64 = {}
        for f in cls._F64:
            f64[f] = np.frombuffer(b, np.float64, n, o)
            o += 8 * n
        reason = np.frombuffer(b, np.int8, n, o)
        end_step = np.frombuffer(b, np.int32, n, o + n)
        ranges = np.frombuffer(b, np.int32, 3 * n, o + 5 * n).reshape(n, 3)
        tag = np.frombuffer(b, np.uint8, n, o + 17 * n).astype(np.bool_)
        signal = np.frombuffer(b, np.float64, n * n_sig, end + 1).reshape(n, n_sig) if n_sig else None
        return cls(
            k, tx, ty, ts, reason=reason, end_step=end_step, ranges_cm=ranges, tag=tag, signal=signal, **f64
        )

    def check(self, n: int, n_signals: int = 0) -> str | None:
        """What is wrong with this as a trace row of ``n`` MAVs (0: any number) with ``n_signals``
        signal channels, or None."""
        if self.x_m.shape[0] != n and n:
            return f"{self.x_m.shape[0]} MAVs, expected {n}"
        if not 0 <= self.k <= MAX_STEPS:
            return f"step {self.k} out of range"
        if _bad_positions(
            self.x_m, self.y_m, self.heading_rad, self.energy, self.turn_rad, np.array([self.tx_m, self.ty_m])
        ):
            return "a value is not finite or out of range"
        if _bad_codes(self.reason, self.target_state):
            return "an unknown end reason or target state"
        if self.n_signals != n_signals:
            return f"{self.n_signals} signals, expected {n_signals}"
        if n_signals:
            return signals_problem(self.signal)
        return None


def pack_final(outcome: dict, trace_npz: bytes) -> bytes:
    head = json.dumps(outcome).encode()
    return struct.pack("<BI", VERSION, len(head)) + head + trace_npz


def unpack_final(b: bytes) -> tuple[dict, bytes] | None:
    if len(b) < 5:
        return None
    ver, n = struct.unpack_from("<BI", b)
    if ver != VERSION or len(b) < 5 + n:
        return None
    try:
        return json.loads(b[5 : 5 + n]), b[5 + n :]
    except ValueError:
        return None

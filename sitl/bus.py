"""The swarm's zenoh bus: configuration, key names and the binary messages of the lockstep.

Topology: the target process (``sitl.arbiter``) opens a zenoh *router* that listens on exactly
one endpoint, ``tcp/127.0.0.1:PORT``; every other process (vehicles, autopilots, ground
station) is a zenoh *client* that connects to that endpoint and listens on none. Multicast and
gossip scouting are off, shared memory is off (everything goes over the TCP link) and the
admin space stays closed, so nothing is reachable or reached beyond loopback. Every
publication the lockstep depends on is reliable with blocking congestion control.

Keys, under a per-swarm prefix (``mavswarm/<id>``), so two swarms can share a router:
  <p>/ready          participant -> arbiter  "role/instance/pid", repeated until the start
  <p>/state          arbiter -> vehicles     state k: true positions (float64), end reasons
  <p>/broadcast      arbiter -> autopilots   target broadcast k (degE7, state) and every MAV's
                                             own broadcast position (degE7) and flying flag
  <p>/move/<i>       vehicle i -> arbiter    what vehicle i did in step k (phases 2-3)
  <p>/final          arbiter -> anyone       outcome JSON + trace (.npz bytes) at the end
  <p>/final_ack      ground station -> arbiter, once it has stored the final message

Messages are little-endian structs (``StateMsg``, ``BroadcastMsg``, ``MoveMsg``); a receiver
ignores a message of another version or the wrong length.
"""

from __future__ import annotations

import json
import queue
import struct
import time
from dataclasses import dataclass

import numpy as np
import zenoh

VERSION = 1
DEFAULT_PREFIX = "mavswarm/default"


def router_config(port: int) -> zenoh.Config:
    c = _base_config()
    c.insert_json5("mode", '"router"')
    c.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{int(port)}"]))
    c.insert_json5("listen/exit_on_failure", "true")
    c.insert_json5("connect/endpoints", "[]")
    return c


def client_config(port: int) -> zenoh.Config:
    c = _base_config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{int(port)}"]))
    c.insert_json5("connect/timeout_ms", "60000")  # a big swarm starts slowly on two cores
    c.insert_json5("connect/exit_on_failure", "true")
    c.insert_json5("connect/retry", '{"period_init_ms": 50, "period_max_ms": 500, "period_increase_factor": 2}')
    c.insert_json5("listen/endpoints", "[]")
    return c


def _base_config() -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    c.insert_json5("scouting/delay", "0")  # nothing to scout for: do not wait in open()
    c.insert_json5("transport/shared_memory/enabled", "false")
    c.insert_json5("adminspace/enabled", "false")
    return c


class BusError(ValueError):
    """The zenoh bus could not be opened: one line for the user."""

    user_facing = True


def _first_line(exc: Exception) -> str:
    return str(exc).splitlines()[0].split(" at /")[0] if str(exc) else type(exc).__name__


class Keys:
    def __init__(self, prefix: str):
        p = prefix.rstrip("/")
        self.prefix = p
        self.ready = f"{p}/ready"
        self.state = f"{p}/state"
        self.broadcast = f"{p}/broadcast"
        self.move_all = f"{p}/move/*"
        self.final = f"{p}/final"
        self.final_ack = f"{p}/final_ack"

    def move(self, i: int) -> str:
        return f"{self.prefix}/move/{int(i)}"


class Bus:
    """One zenoh session; subscriptions deliver (key, payload bytes) into one thread-safe inbox
    (a zenoh callback puts, the process's main loop takes: the lowest-latency hand-over that
    zenoh-python offers, measured)."""

    def __init__(self, session: zenoh.Session, prefix: str):
        self.session = session
        self.keys = Keys(prefix)
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        self._subs: dict[str, zenoh.Subscriber] = {}
        self._pubs: dict[str, zenoh.Publisher] = {}

    @classmethod
    def open_router(cls, port: int, prefix: str) -> Bus:
        try:
            return cls(zenoh.open(router_config(port)), prefix)
        except zenoh.ZError as exc:
            raise BusError(f"cannot open the zenoh router on tcp/127.0.0.1:{port}: {_first_line(exc)}") from None

    @classmethod
    def open_client(cls, port: int, prefix: str) -> Bus:
        try:
            return cls(zenoh.open(client_config(port)), prefix)
        except zenoh.ZError as exc:
            raise BusError(f"cannot reach the swarm's zenoh router on tcp/127.0.0.1:{port}: "
                           f"{_first_line(exc)}") from None

    def subscribe(self, key: str) -> None:
        put = self.inbox.put

        def cb(sample, put=put):
            put((str(sample.key_expr), sample.payload.to_bytes()))

        self._subs[key] = self.session.declare_subscriber(key, cb)

    def unsubscribe(self, key: str) -> None:
        sub = self._subs.pop(key, None)
        if sub is not None:
            sub.undeclare()

    def declare(self, key: str) -> zenoh.Publisher:
        """The (reliable, blocking) publisher of ``key``; declare before the barrier so that the
        first step does not pay for it."""
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = self.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE)
        return pub

    def publish(self, key: str, payload: bytes) -> None:
        self.declare(key).put(payload)

    def get(self, timeout: float | None) -> tuple[str, bytes] | None:
        try:
            return self.inbox.get(timeout=timeout) if timeout is None or timeout > 0 else self.inbox.get_nowait()
        except queue.Empty:
            return None

    def close(self) -> None:
        try:
            for s in self._subs.values():
                s.undeclare()
            for p in self._pubs.values():
                p.undeclare()
            self.session.close()
        except Exception:  # noqa: BLE001 - closing after the peer went away must not fail the exit
            pass


# ---------------------------------------------------------------- ready barrier
def ready_payload(role: str, instance: int, pid: int) -> bytes:
    return f"{role}/{int(instance)}/{int(pid)}".encode()


def parse_ready(payload: bytes) -> tuple[str, int, int] | None:
    try:
        role, inst, pid = payload.decode().split("/")
        return role, int(inst), int(pid)
    except (ValueError, UnicodeDecodeError):
        return None


class ReadyAnnouncer:
    """Repeats a participant's ready message until the first message of the run arrives."""

    PERIOD_S = 0.2

    def __init__(self, bus: Bus, role: str, instance: int, pid: int):
        self.bus = bus
        self.payload = ready_payload(role, instance, pid)
        self.next_t = 0.0

    def tick(self) -> None:
        now = time.monotonic()
        if now >= self.next_t:
            self.bus.publish(self.bus.keys.ready, self.payload)
            self.next_t = now + self.PERIOD_S


# ---------------------------------------------------------------- lockstep messages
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
        return (self._HEAD.pack(VERSION, self.k, FLAG_OVER if self.over else 0, self.tx_m, self.ty_m,
                                self.target_state, n)
                + np.ascontiguousarray(self.x_m, np.float64).tobytes()
                + np.ascontiguousarray(self.y_m, np.float64).tobytes()
                + np.ascontiguousarray(self.reason, np.int8).tobytes()
                + np.ascontiguousarray(self.end_step, np.int32).tobytes())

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
        return (self._HEAD.pack(VERSION, self.k, FLAG_OVER if self.over else 0, self.target_lat_e7,
                                self.target_lon_e7, self.target_state, n)
                + np.ascontiguousarray(self.lat_e7, np.int32).tobytes()
                + np.ascontiguousarray(self.lon_e7, np.int32).tobytes()
                + np.ascontiguousarray(self.flying, np.uint8).tobytes())

    @classmethod
    def unpack(cls, b: bytes) -> BroadcastMsg | None:
        h = cls._HEAD
        if len(b) < h.size:
            return None
        ver, k, flags, tla, tlo, ts, n = h.unpack_from(b)
        if ver != VERSION or len(b) != h.size + n * 9:
            return None
        o = h.size
        return cls(k, bool(flags & FLAG_OVER), tla, tlo, ts, np.frombuffer(b, np.int32, n, o),
                   np.frombuffer(b, np.int32, n, o + 4 * n), np.frombuffer(b, np.uint8, n, o + 8 * n))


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
        return self._S.pack(VERSION, self.k, self.i, self.x_m, self.y_m, self.heading_rad, self.energy,
                            self.reason, self.end_step, self.flags, self.lat_e7, self.lon_e7, *self.range_cm,
                            self.turn_rad)

    @classmethod
    def unpack(cls, b: bytes) -> MoveMsg | None:
        if len(b) != cls._S.size:
            return None
        t = cls._S.unpack(b)
        if t[0] != VERSION:
            return None
        return cls(t[1], t[2], t[3], t[4], t[5], t[6], t[7], t[8], t[9], t[10], t[11], (t[12], t[13], t[14]), t[15])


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
        return json.loads(b[5:5 + n]), b[5 + n:]
    except ValueError:
        return None

"""The swarm's zenoh bus: configuration, access control, key names and the binary messages of the
lockstep.

Topology: the target process (``sitl.arbiter``) opens a zenoh *router* that listens on exactly
one endpoint, ``tcp/127.0.0.1:PORT``; every other process (vehicles, autopilots, ground
station) is a zenoh *client* that connects to that endpoint and listens on none. Multicast and
gossip scouting are off, shared memory is off (everything goes over the TCP link) and the
admin space stays closed, so nothing is reachable or reached beyond loopback. Every
publication the lockstep depends on is reliable with blocking congestion control.

A closed bus (what ``mav-swarm up`` opens, with ``sitl.credentials``): the router admits only
sessions that authenticate with a member's user and password, and its access control
(``swarm_acl``, default deny) lets each member declare subscribers on and receive only its role's
keys and publish only its own (vehicle i: state in, move/i and ready/vehicle/i out; autopilot i:
broadcast and signal/* in, ready/autopilot/i and signal/i out; ground station: trace and final in, ready/gs/0 and final_ack
out); the arbiter's own session is the router and publishes the rest. Every payload also carries
an HMAC-SHA256 tag (``TAG_BYTES``) over its key and bytes under the swarm's bus key; a receiver
drops a message whose tag does not verify and counts it (``Bus.refused``). Started by hand without
credentials, the processes use an open bus (tests that take the swarm apart; never by default).

Keys, under a per-swarm prefix (``mavswarm/<id>``), so two swarms can share a router:
  <p>/ready/<role>/<i>  participant -> arbiter  "role/instance/pid", repeated until the start
  <p>/state          arbiter -> vehicles     state k: true positions (float64), end reasons
  <p>/broadcast      arbiter -> autopilots   target broadcast k (degE7, state) and every MAV's
                                             own broadcast position (degE7) and flying flag
  <p>/move/<i>       vehicle i -> arbiter    what vehicle i did in step k (phases 2-3)
  <p>/signal/<i>     autopilot i -> autopilots  its signals of step k (``sitl.signal_msg``),
                                             with world.signals >= 1; never relayed by the arbiter,
                                             which only listens (its router's own subscriber: no
                                             member grant) to record them in its trace
  <p>/trace          arbiter -> ground station  each resolved step: what step k sensed and
                                             decided (with signals, what each MAV sent) and state
                                             k + 1 (``TraceRowMsg``), so that a recorder keeps
                                             the flight if the arbiter dies
  <p>/final          arbiter -> anyone       outcome JSON + trace (.npz bytes) at the end (also
                                             when interrupted: the outcome then says so)
  <p>/final_ack      ground station -> arbiter, once it has stored the final message

Messages are little-endian structs (``StateMsg``, ``BroadcastMsg``, ``MoveMsg``, ``TraceRowMsg``);
a receiver ignores a message of another version or the wrong length, and ``check`` says what is
wrong with one whose values cannot be (a step out of sequence, a non-finite number, an unknown
code, the wrong number of MAVs), so that the receiver drops it and counts it.
"""

from __future__ import annotations

import hmac
import json
import math
import os
import queue
import struct
import tempfile
import time
from dataclasses import dataclass

import numpy as np
import zenoh

from sitl.params import LOST, MAX_STEPS, MAX_TURN_RAD, SONAR_RANGE_M, TARGET_STATE_NAMES
from sitl.signal_msg import signals_problem

VERSION = 1
DEFAULT_PREFIX = "mavswarm/default"
TAG_BYTES = 16  # truncated HMAC-SHA256 after every payload of a closed bus
CONNECT_TIMEOUT_S = 60.0  # a big swarm starts slowly on two cores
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


def router_config(
    port: int,
    *,
    dictionary_file: str | None = None,
    acl: dict | None = None,
    user: str = "arbiter",
    password: str | None = None,
    listen: tuple[str, ...] = ("127.0.0.1",),
    connect: tuple[str, ...] = (),
    zid: str | None = None,
) -> zenoh.Config:
    """A router listening on ``port`` of each address in ``listen`` (loopback only unless a hosts
    file names another, ``sitl.hosts``), linked to the routers at ``connect`` ("ADDR:PORT", the
    arbiter host's router, with this router's user and password); ``zid``: its zenoh id, so that
    a linked router's access control can name it."""
    c = _base_config()
    c.insert_json5("mode", '"router"')
    c.insert_json5("listen/endpoints", json.dumps([f"tcp/{a}:{int(port)}" for a in listen]))
    c.insert_json5("listen/exit_on_failure", "true")
    c.insert_json5("connect/endpoints", json.dumps([f"tcp/{a}" for a in connect]))
    if connect:  # the arbiter host's router may still be starting: keep trying
        c.insert_json5("connect/exit_on_failure", "false")
        c.insert_json5(
            "connect/retry", '{"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}'
        )
    if zid is not None:
        c.insert_json5("id", json.dumps(zid))
    if dictionary_file is not None:
        c.insert_json5(
            "transport/auth/usrpwd",
            json.dumps({"user": user, "password": password or "", "dictionary_file": dictionary_file}),
        )
    if acl is not None:
        c.insert_json5("access_control", json.dumps(acl))
    return c


def client_config(
    port: int,
    *,
    user: str | None = None,
    password: str | None = None,
    connect_timeout_s: float = CONNECT_TIMEOUT_S,
) -> zenoh.Config:
    c = _base_config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{int(port)}"]))
    c.insert_json5("connect/timeout_ms", str(int(connect_timeout_s * 1000)))
    c.insert_json5("connect/exit_on_failure", "true")
    c.insert_json5(
        "connect/retry", '{"period_init_ms": 50, "period_max_ms": 500, "period_increase_factor": 2}'
    )
    c.insert_json5("listen/endpoints", "[]")
    if user is not None:
        c.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password or ""}))
    return c


def member_keys(prefix: str, role: str, i: int) -> tuple[list[str], list[str]]:
    """The keys member (``role``, ``i``) may subscribe to and those it may publish (``swarm_acl``)."""
    k = Keys(prefix)
    if role == "vehicle":
        return [k.state], [k.move(i), k.ready_of("vehicle", i)]
    if role == "autopilot":
        return [k.broadcast, k.signal_all], [k.ready_of("autopilot", i), k.signal(i)]
    return [k.trace, k.final], [k.ready_of("gs", 0), k.final_ack]


def swarm_acl(prefix: str, count: int, links: tuple = ()) -> dict:
    """The router's access control for a swarm of ``count`` under ``prefix`` (module docstring):
    default deny; per member, the keys it may subscribe to (declare, and receive) and publish.
    ``links``: (subject, {"usernames" or "zids": [...]}, subs, pubs) of linked routers
    (``sitl.hosts``), each granted only the keys of the members behind it."""
    rules, subjects, policies = [], [], []

    def grant(subject: str, users, subs: list[str], pubs: list[str], told: tuple = ()) -> None:
        # told: wider keys whose subscriber declarations the member's publishers must also see
        # (autopilot i publishes signal/i; its teammates subscribe to signal/*)
        ids = []
        for n, key in enumerate(subs):
            ids += [f"{subject}-sub{n}-decl", f"{subject}-sub{n}-recv"]
            rules.append(
                {
                    "id": ids[-2],
                    "permission": "allow",
                    "flows": ["ingress"],
                    "messages": ["declare_subscriber"],
                    "key_exprs": [key],
                }
            )
            rules.append(
                {
                    "id": ids[-1],
                    "permission": "allow",
                    "flows": ["egress"],
                    "messages": ["put"],
                    "key_exprs": [key],
                }
            )
        for n, key in enumerate(pubs):
            # The put itself, and the router's subscriber declarations on that key: a client's
            # publisher learns from them that someone listens, and drops its puts until it knows.
            ids += [f"{subject}-pub{n}", f"{subject}-pub{n}-subs"]
            rules.append(
                {
                    "id": ids[-2],
                    "permission": "allow",
                    "flows": ["ingress"],
                    "messages": ["put"],
                    "key_exprs": [key],
                }
            )
            rules.append(
                {
                    "id": ids[-1],
                    "permission": "allow",
                    "flows": ["egress"],
                    "messages": ["declare_subscriber"],
                    "key_exprs": [key],
                }
            )
        if told:
            ids.append(f"{subject}-told")
            rules.append(
                {
                    "id": ids[-1],
                    "permission": "allow",
                    "flows": ["egress"],
                    "messages": ["declare_subscriber"],
                    "key_exprs": list(told),
                }
            )
        subjects.append({"id": subject, **(users if isinstance(users, dict) else {"usernames": users})})
        policies.append({"rules": ids, "subjects": [subject]})

    told = (Keys(prefix).signal_all,)  # what an autopilot's signal publisher must see declared (above)
    for i in range(count):
        grant(f"vehicle{i}", [f"vehicle{i}"], *member_keys(prefix, "vehicle", i))
        grant(f"autopilot{i}", [f"autopilot{i}"], *member_keys(prefix, "autopilot", i), told=told)
    grant("gs", ["gs"], *member_keys(prefix, "gs", 0))
    for subject, who, subs, pubs in links:  # a linked router carries its autopilots' signals too
        grant(subject, who, subs, pubs, told=told)
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def link_grants(prefix: str, links: dict, by: str, mirror: bool = False) -> tuple:
    """``swarm_acl`` grants of linked routers: ``links`` maps a router's user name (``by`` =
    "usernames") or zenoh id ("zids") to the instances of the vehicle/autopilot pairs behind it.
    ``mirror``: the grant of the arbiter host's router as seen from a host router, which publishes
    what the members behind this router subscribe to, and the reverse."""
    out = []
    for n, (who, instances) in enumerate(sorted(links.items())):
        subs, pubs = [], []
        for i in instances:
            for role in ("vehicle", "autopilot"):
                s, p = member_keys(prefix, role, int(i))
                subs += [x for x in s if x not in subs]
                pubs += [x for x in p if x not in pubs]
        out.append((f"link{n}", {by: [who]}, *((pubs, subs) if mirror else (subs, pubs))))
    return tuple(out)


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
        self.ready = f"{p}/ready/**"
        self.state = f"{p}/state"
        self.broadcast = f"{p}/broadcast"
        self.move_all = f"{p}/move/*"
        self.signal_all = f"{p}/signal/*"
        self.trace = f"{p}/trace"
        self.final = f"{p}/final"
        self.final_ack = f"{p}/final_ack"

    def move(self, i: int) -> str:
        return f"{self.prefix}/move/{int(i)}"

    def signal(self, i: int) -> str:
        return f"{self.prefix}/signal/{int(i)}"

    def ready_of(self, role: str, i: int) -> str:
        return f"{self.prefix}/ready/{role}/{int(i)}"


class Bus:
    """One zenoh session; subscriptions deliver (key, payload bytes) into one thread-safe inbox
    (a zenoh callback puts, the process's main loop takes: the lowest-latency hand-over that
    zenoh-python offers, measured). With ``bus_key`` every publication is tagged and every
    delivery checked (module docstring); ``refused`` counts the deliveries dropped.

    ``wakeup_fd``: a descriptor that turns readable when a delivery is put in the inbox, so that a
    process that also waits on sockets (the vehicle: its MAVLink links) waits for both in one
    ``select`` instead of polling each in turn with short timeouts, which cost a real-time vehicle
    dozens of wake-ups per step. Its order: a delivery is put in the inbox, then a byte written,
    so that ``drain_wakeups`` followed by a look at the inbox misses nothing that came before it,
    and whatever comes after wakes the next ``select``."""

    def __init__(self, session: zenoh.Session, prefix: str, bus_key: bytes | None = None):
        self.session = session
        self.keys = Keys(prefix)
        self.bus_key = bus_key
        self.refused = 0
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        self._wake_r: int | None = None
        self._wake_w: int | None = None
        self._subs: dict[str, zenoh.Subscriber] = {}
        self._pubs: dict[str, zenoh.Publisher] = {}

    @classmethod
    def open_router(
        cls, port: int, prefix: str, creds=None, count: int = 0, listen: tuple[str, ...] = ("127.0.0.1",)
    ) -> Bus:
        """The swarm's router; with ``creds`` (the arbiter's ``sitl.credentials.Credentials``) a
        closed one: the members' dictionary is written to a private file only for the open. The
        routers of other hosts (``creds.swarm["links"]``, ``sitl.hosts``) connect on the addresses
        of ``listen`` beyond loopback."""
        try:
            if creds is None:
                return cls(zenoh.open(router_config(port, listen=listen)), prefix)
            fd, path = tempfile.mkstemp(prefix="mavswarm-bus-", suffix=".txt")  # mode 0600
            try:
                with os.fdopen(fd, "w") as fh:
                    fh.write(creds.dictionary or "")
                swarm = creds.swarm or {}
                cfg = router_config(
                    port,
                    dictionary_file=path,
                    acl=swarm_acl(prefix, count, link_grants(prefix, swarm.get("links", {}), "usernames")),
                    user=creds.user,
                    password=creds.password,
                    listen=listen,
                    zid=swarm.get("zid"),
                )
                return cls(zenoh.open(cfg), prefix, creds.bus_key)
            finally:
                os.unlink(path)  # zenoh has read it: nothing of the swarm's credentials stays on disk
        except zenoh.ZError as exc:
            raise BusError(
                f"cannot open the zenoh router on tcp/{'+'.join(listen)}:{port}: {_first_line(exc)}"
            ) from None

    @classmethod
    def open_client(
        cls, port: int, prefix: str, creds=None, connect_timeout_s: float = CONNECT_TIMEOUT_S
    ) -> Bus:
        try:
            user, password, key = (
                (creds.user, creds.password, creds.bus_key) if creds is not None else (None, None, None)
            )
            return cls(
                zenoh.open(
                    client_config(port, user=user, password=password, connect_timeout_s=connect_timeout_s)
                ),
                prefix,
                key,
            )
        except zenoh.ZError as exc:
            raise BusError(
                f"cannot reach the swarm's zenoh router on tcp/127.0.0.1:{port}"
                f"{' as ' + creds.user if creds is not None else ''}: {_first_line(exc)}"
            ) from None

    def _tag(self, key: str, payload: bytes) -> bytes:
        return hmac.digest(self.bus_key, key.encode() + b"\0" + payload, "sha256")[:TAG_BYTES]

    def wakeup_fd(self) -> int:
        """The read end of the wake-up pipe (class docstring); made on the first call, before any
        ``subscribe`` whose deliveries it must signal."""
        if self._wake_r is None:
            self._wake_r, self._wake_w = os.pipe()
            os.set_blocking(self._wake_r, False)
            os.set_blocking(self._wake_w, False)
        return self._wake_r

    def drain_wakeups(self) -> None:
        """Empty the wake-up pipe (then look at the inbox: class docstring)."""
        try:
            while os.read(self._wake_r, 4096):
                pass
        except BlockingIOError:
            pass

    def _deliver(self):
        """The inbox's put, followed by a wake-up byte when a pipe is in use. A full pipe already
        signals (its reader drains it and then looks at the inbox), so a write it refuses is none lost."""
        put, w = self.inbox.put, self._wake_w
        if w is None:
            return put

        def put_and_wake(item, put=put, w=w):
            put(item)
            try:
                os.write(w, b"\x01")
            except (BlockingIOError, OSError):
                pass

        return put_and_wake

    def subscribe(self, key: str) -> None:
        put = self._deliver()
        if self.bus_key is None:

            def cb(sample, put=put):
                put((str(sample.key_expr), sample.payload.to_bytes()))
        else:

            def cb(sample, put=put):
                k, b = str(sample.key_expr), sample.payload.to_bytes()
                if len(b) < TAG_BYTES or not hmac.compare_digest(
                    b[-TAG_BYTES:], self._tag(k, b[:-TAG_BYTES])
                ):
                    self.refused += 1
                    return
                put((k, b[:-TAG_BYTES]))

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
                key, congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE
            )
        return pub

    def publish(self, key: str, payload: bytes) -> None:
        if self.bus_key is not None:
            payload = payload + self._tag(key, payload)
        self.declare(key).put(payload)

    def get(self, timeout: float | None) -> tuple[str, bytes] | None:
        try:
            return (
                self.inbox.get(timeout=timeout) if timeout is None or timeout > 0 else self.inbox.get_nowait()
            )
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
            return  # the pipe stays open: a callback might still write to its (reused) number
        for fd in (self._wake_r, self._wake_w):
            if fd is not None:
                os.close(fd)
        self._wake_r = self._wake_w = None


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
        self.key = bus.keys.ready_of(role, instance)
        self.payload = ready_payload(role, instance, pid)
        self.next_t = 0.0

    def tick(self) -> None:
        now = time.monotonic()
        if now >= self.next_t:
            self.bus.publish(self.key, self.payload)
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

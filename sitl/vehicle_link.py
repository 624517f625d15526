"""The vehicle's MAVLink endpoint: its peers, per-link message rates, telemetry frames and the
answers a ground station expects (COMMAND_ACK, parameters, AUTOPILOT_VERSION, an empty mission).

Two UDP sockets on 127.0.0.1 (``sitl.mavlink_io.ports_for``): P + 10·I + 4 carries the link to
the vehicle's own autopilot and nothing else; P + 10·I carries the ground station's and the
external tools' links. Telemetry goes only to the configured peers (the autopilot, the ground
station, optional external tools), never to whoever sends something; a datagram from an address
that is no configured peer of that socket is counted and ignored. The ground-station peer
(P + 10·I + 2) is configured on every vehicle but gets telemetry only from the first valid frame
it sends (``mav-gs fly`` sends a HEARTBEAT at once), so a ground station can attach to a running
swarm and none costs nothing; the autopilot and explicit ``--peer`` addresses get it from the
start (MAVProxy's ``udpin`` waits to be spoken to first).
Each peer is a link of its own: its own sequence numbers, signing link id and message
intervals, so a ground station's SET_MESSAGE_INTERVAL or REQUEST_DATA_STREAM changes only its
own link. Steering and the tag are accepted only from the vehicle's own autopilot: its link's
address, system id I + 1, component MAV_COMP_ID_ONBOARD_COMPUTER and, with signing on, a good
signature (``sitl.vehicle`` applies them).

Signing: ``signing_key`` (the user's ``--signing-key``) covers the ground-station and external
links, so MAVProxy or QGroundControl work with the user's key. ``autopilot_key``, when given,
is the autopilot link's own key (made per swarm, never the user's): with it, a process that
takes over the autopilot's port after the autopilot died cannot steer, since its unsigned,
wrongly signed or replayed frames are refused and counted. Without it the autopilot link uses
``signing_key`` (or nothing).

Bounded work, whatever arrives (``poll``): datagrams over ``sitl.mavlink_io.DATAGRAM_LIMIT``
bytes are refused unparsed and parsing is linear (``parse_datagram``); each poll reads the
autopilot socket first, until it is empty (at most AUTOPILOT_POLL_DATAGRAMS), then the tools'
socket for at most TOOLS_POLL_DATAGRAMS datagrams or TOOLS_POLL_S seconds, leaving the rest in
the kernel's buffer for the next poll, so no ground station or tool traffic makes the
autopilot's command wait for more than one such budget. Answers to requests are rate-limited
per peer (``AnswerBudget``). Commands whose fields are non-finite or out of range are refused
and counted (``bad_commands``), never applied.

Message rates are counted in simulated steps (``sitl.mavlink_io.steps_for_interval_us``): a
message with interval n is sent with state k when k % n == 0; nothing is sent faster than once
a step, because the world has one state per step.
"""

from __future__ import annotations

import math
import socket
import time
from dataclasses import dataclass, field

import pymavlink.dialects.v20.common as mavdef

from sitl.mavlink_io import (
    AUTOPILOT_COMPID,
    DATAGRAM_LIMIT,
    MAX_BODY_YAW_RATE_RAD_S,
    MSGS,
    MSGS_BY_ID,
    STEPS_PER_SECOND,
    VEHICLE_COMPID,
    Encoder,
    Frame,
    ParseCounters,
    SignatureChecker,
    Signer,
    pack_datagrams,
    pack_payload,
    parse_datagram,
    steps_for_interval_us,
    unpack_payload,
)
from sitl.params import (
    ENERGY_PER_STEP,
    ENERGY_START,
    MAX_STEPS,
    MAX_TURN_RAD,
    SONAR_OFFSETS_RAD,
    SONAR_RANGE_CM,
    SPEED_M_S,
    STEP_LENGTH_M,
    STEP_S,
)

ALTITUDE_M = 20.0  # flight altitude above the (flat, 0 m MSL) ground: the world is 2-D
GRAVITY_M_S2 = 9.80665
SIM_EPOCH_UNIX_US = 1230768000 * 1_000_000  # simulated wall clock: 2009-01-01T00:00:00Z + sim time
FLIGHT_SW_VERSION = (0 << 24) | (1 << 16) | (0 << 8) | 255  # 0.1.0 release

# Default intervals in steps. The autopilot link carries what the network reads, every step.
AUTOPILOT_RATES = {"HEARTBEAT": STEPS_PER_SECOND, "GLOBAL_POSITION_INT": 1, "DISTANCE_SENSOR": 1}
STATUS_MSGS = ("HEARTBEAT", "SYS_STATUS", "BATTERY_STATUS", "SYSTEM_TIME")
GS_RATES = {
    "HEARTBEAT": STEPS_PER_SECOND,
    "SYS_STATUS": STEPS_PER_SECOND,
    "BATTERY_STATUS": STEPS_PER_SECOND,
    "SYSTEM_TIME": STEPS_PER_SECOND,
    "GPS_RAW_INT": 1,
    "GLOBAL_POSITION_INT": 1,
    "ATTITUDE": 1,
    "VFR_HUD": 1,
    "DISTANCE_SENSOR": 1,
}
TELEMETRY_MSGS = (
    "HEARTBEAT",
    "SYS_STATUS",
    "BATTERY_STATUS",
    "SYSTEM_TIME",
    "GPS_RAW_INT",
    "GLOBAL_POSITION_INT",
    "ATTITUDE",
    "VFR_HUD",
    "DISTANCE_SENSOR",
)
# REQUEST_DATA_STREAM groups (ArduPilot's grouping).
DATA_STREAMS = {
    mavdef.MAV_DATA_STREAM_RAW_SENSORS: (),
    mavdef.MAV_DATA_STREAM_EXTENDED_STATUS: ("SYS_STATUS", "GPS_RAW_INT"),
    mavdef.MAV_DATA_STREAM_POSITION: ("GLOBAL_POSITION_INT",),
    mavdef.MAV_DATA_STREAM_EXTRA1: ("ATTITUDE",),
    mavdef.MAV_DATA_STREAM_EXTRA2: ("VFR_HUD",),
    mavdef.MAV_DATA_STREAM_EXTRA3: ("BATTERY_STATUS", "SYSTEM_TIME", "DISTANCE_SENSOR"),
}


# Poll budgets (see the module docstring). The autopilot sends one datagram a step (two with a
# tag, a few more on repeats), so its budget only guards against a squatter on its port: 16
# datagrams of at most DATAGRAM_LIMIT bytes parse in under 30 ms even when crafted (~1.7 ms
# each). The tools' budget keeps a flood from holding a poll: a ground station sends a few
# datagrams a step.
AUTOPILOT_POLL_DATAGRAMS = 16
TOOLS_POLL_DATAGRAMS = 32
TOOLS_POLL_S = 0.002  # wall-clock s of tools' traffic per poll

# Answers per peer: a token bucket of answer frames over wall time (it protects the process's CPU
# and the loopback, not the simulation, so it runs on the wall clock even in lockstep). Answering
# costs ~35 us for COMMAND_ACK + AUTOPILOT_VERSION against ~14 us to parse and drop a request, and
# a ground station that waits for each answer asks as fast as the vehicle answers (hundreds a
# second in lockstep; tests/test_swarm_wire.py's tool does). 1,000 frames at once and 500 a second
# serve such a client and a connecting ground station (~40 frames: 9 PARAM_VALUE, the version,
# mission counts, an FTP NAK, message-interval acks) in full, and hold a flood of requests
# (the 50,000 a second, 100,000 answer frames) to 500 frames a second per peer: under 1 %
# of a core.
ANSWER_BURST_FRAMES = 1000.0
ANSWER_FRAMES_PER_S = 500.0

# Messages that ask the vehicle for something (each passes the peer's answer budget).
ANSWERED = (
    "COMMAND_LONG",
    "REQUEST_DATA_STREAM",
    "PARAM_REQUEST_LIST",
    "PARAM_REQUEST_READ",
    "PARAM_SET",
    "FILE_TRANSFER_PROTOCOL",
    "MISSION_REQUEST_LIST",
)

COMMAND_PARAMS_READ = {
    mavdef.MAV_CMD_DO_FLIGHTTERMINATION: ("param1", "param2"),
    mavdef.MAV_CMD_SET_MESSAGE_INTERVAL: ("param1", "param2"),
    mavdef.MAV_CMD_GET_MESSAGE_INTERVAL: ("param1",),
    mavdef.MAV_CMD_REQUEST_MESSAGE: ("param1",),
    mavdef.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: (),
}

FTP_NAK = 129
FTP_ERR_UNKNOWN_COMMAND = 7
FTP_ERR_FILE_NOT_FOUND = 10
FTP_OPEN_OPCODES = (4, 6, 11)  # OpenFileRO, CreateFile, OpenFileWO


def sensor_orientation(offset_rad: float) -> tuple[int, list[float]]:
    """DISTANCE_SENSOR orientation of a ray ``offset_rad`` clockwise of the nose: a
    MAV_SENSOR_ROTATION_YAW_* value where the angle is a multiple of 45°, else
    MAV_SENSOR_ROTATION_CUSTOM with the yaw quaternion (w, x, y, z)."""
    deg = math.degrees(offset_rad) % 360.0
    step = round(deg / 45.0)
    if abs(deg - 45.0 * step) < 1e-9:
        return step % 8, [0.0, 0.0, 0.0, 0.0]  # YAW_0 .. YAW_315 are 0..7
    half = math.radians(deg) / 2.0
    return mavdef.MAV_SENSOR_ROTATION_CUSTOM, [math.cos(half), 0.0, 0.0, math.sin(half)]


SONAR_ORIENTATIONS = tuple(sensor_orientation(o) for o in SONAR_OFFSETS_RAD)


# Parameters (read-only): what the vehicle is, for ground stations that ask.
def vehicle_params(instance: int, command_timeout_s: float) -> list[tuple[str, float]]:
    return [
        ("SYSID_THISMAV", float(instance + 1)),
        ("SIM_STEP_S", STEP_S),
        ("SIM_STEP_LEN_M", STEP_LENGTH_M),
        ("SIM_SPEED_MS", SPEED_M_S),
        ("SIM_MAX_TURN_DEG", math.degrees(MAX_TURN_RAD)),
        ("SIM_ENERGY_START", ENERGY_START),
        ("SIM_ENERGY_STEP", ENERGY_PER_STEP),
        ("SONAR_RANGE_CM", float(SONAR_RANGE_CM)),
        ("FS_CMD_TIMEOUT", float(command_timeout_s)),
    ]


@dataclass
class Snapshot:
    """What telemetry at state k reports (wire units computed by the vehicle with maps.wire)."""

    k: int
    time_boot_ms: int
    time_usec: int
    lat_e7: int
    lon_e7: int
    hdg_cdeg: int
    heading_rad: float
    yaw_rate_rad_s: float  # of the turn that led into this state
    energy: float
    ranges_cm: tuple[int, int, int]
    system_status: int
    errors_comm: int


@dataclass
class AnswerBudget:
    """One peer's token bucket of answer frames (wall clock). A request is answered while the
    bucket holds at least one frame; its answer's frames are then taken, even if that leaves the
    bucket below zero (an answer is never cut short), so over any interval T a peer gets at most
    ANSWER_BURST_FRAMES + ANSWER_FRAMES_PER_S·T frames plus one answer (<= 9 frames)."""

    tokens: float = ANSWER_BURST_FRAMES
    stamp: float = field(default_factory=time.monotonic)

    def allow(self, now: float) -> bool:
        self.tokens = min(ANSWER_BURST_FRAMES, self.tokens + (now - self.stamp) * ANSWER_FRAMES_PER_S)
        self.stamp = now
        return self.tokens >= 1.0


@dataclass
class Peer:
    name: str
    addr: tuple[str, int]
    encoder: Encoder
    rates: dict  # message name -> interval in steps (0 = off)
    defaults: dict
    sock: socket.socket  # the vehicle's socket this link uses
    active: bool = True  # telemetry flows; the ground-station peer waits until it is heard from
    answers: AnswerBudget = field(default_factory=AnswerBudget)


@dataclass
class LinkCounters:
    unknown_peer: int = 0  # datagrams from addresses that are no configured peer
    unsigned: int = 0  # refused: unsigned frame while signing is on
    bad_signature: int = 0  # refused: wrong signature
    replay: int = 0  # refused: timestamp not newer than the stream's last
    foreign_commands: int = 0  # steering/tag frames not from the own autopilot (ignored)
    stale_commands: int = 0  # commands for a step that is not the one awaited (repeats)
    resent: int = 0  # lockstep telemetry sent again to the autopilot (no command yet)
    acks_sent: int = 0
    bad_commands: int = 0  # refused: a command field non-finite or out of range
    rate_limited: int = 0  # requests left unanswered: the peer's answer budget was spent
    poll_budget_stops: int = 0  # socket reads that stopped on a poll budget (datagrams may be left)
    autopilot_link_refused: int = 0  # of unsigned + bad_signature + replay: on the autopilot's link

    def as_dict(self) -> dict:
        return dict(self.__dict__)


class VehicleLink:
    """The vehicle's sockets and links. ``poll`` reads what has arrived and answers requests
    itself; steering and tag frames of the own autopilot are returned to the caller.

    ``bind_port``: the tools' socket (P + 10·I); ``autopilot_bind_port``: the autopilot link's
    socket (P + 10·I + 4). ``peers``: (name, address) pairs; the one named "autopilot" is served
    on the autopilot socket, the others on the tools' socket. ``gs_from_start``: the "gs" peer
    gets telemetry from the start, like the others (the swarm's own recorder)."""

    def __init__(
        self,
        instance: int,
        bind_port: int,
        peers: list[tuple[str, tuple[str, int]]],
        signing_key: bytes | None,
        command_timeout_s: float,
        *,
        autopilot_bind_port: int,
        autopilot_key: bytes | None = None,
        gs_from_start: bool = False,
    ):
        self.instance = instance
        self.sysid = instance + 1
        self.sock = _udp_socket(bind_port)
        self.autopilot_sock = _udp_socket(autopilot_bind_port)
        self.sockets = [self.autopilot_sock, self.sock]  # for select(): a poll reads both
        self.parse = ParseCounters()
        self.counters = LinkCounters()
        self.checker = SignatureChecker(signing_key) if signing_key else None
        ap_key = autopilot_key or signing_key
        self.autopilot_checker = SignatureChecker(ap_key) if ap_key else None
        self.peers: list[Peer] = []
        self.by_addr: dict[tuple[str, int], Peer] = {}  # tools' socket
        self.autopilot_by_addr: dict[tuple[str, int], Peer] = {}  # autopilot socket
        for link_id, (name, addr) in enumerate(peers):
            addr = (socket.gethostbyname(addr[0]), int(addr[1]))
            own = name == "autopilot"
            key = ap_key if own else signing_key
            signer = Signer(key, link_id) if key else None
            defaults = AUTOPILOT_RATES if own else GS_RATES
            p = Peer(
                name,
                addr,
                Encoder(self.sysid, VEHICLE_COMPID, signer),
                dict(defaults),
                defaults,
                self.autopilot_sock if own else self.sock,
                active=name != "gs" or gs_from_start,
            )
            self.peers.append(p)
            (self.autopilot_by_addr if own else self.by_addr)[addr] = p
        self.params = vehicle_params(instance, command_timeout_s)

    def close(self) -> None:
        for s in self.sockets:
            s.close()

    # ------------------------------------------------------------ sending
    def send(self, peer: Peer, frames: list[bytes]) -> None:
        for dg in pack_datagrams(frames):
            try:
                peer.sock.sendto(dg, peer.addr)
            except OSError:  # a peer that is gone (ICMP unreachable) must not stop the vehicle
                pass

    def telemetry(
        self,
        snap: Snapshot,
        *,
        flying: bool,
        force_position: bool = False,
        prestart: bool = False,
        only: Peer | None = None,
        autopilot_snap: Snapshot | None = None,
    ) -> None:
        """State k's telemetry to every peer, by that peer's rates. Ended flights send only the
        status messages; ``force_position`` sends the position set once regardless of rates.
        ``prestart``: the once-a-second telemetry before step 0, for tools only (the autopilot
        must see state 0 only when step 0 has begun). ``autopilot_snap``: what the autopilot's
        link is sent instead (the link impairments' view, ``sitl.link_loss``)."""
        payloads = {}
        for peer in self.peers if only is None else [only]:
            if not peer.active or (prestart and peer.name == "autopilot"):
                continue
            if autopilot_snap is not None and autopilot_snap is not snap and peer.name == "autopilot":
                self.telemetry(autopilot_snap, flying=flying, force_position=force_position, only=peer)
                continue
            frames = []
            for name in TELEMETRY_MSGS:
                n = peer.rates.get(name, 0)
                due = n > 0 and snap.k % n == 0
                if name not in STATUS_MSGS:
                    if not flying and not force_position:
                        continue
                    if force_position and name in peer.defaults:
                        due = True
                if not due:
                    continue
                if name not in payloads:
                    payloads[name] = self._payloads(name, snap)
                d = MSGS[name]
                frames.extend(peer.encoder.frame_payload(d, pl) for pl in payloads[name])
            if frames:
                self.send(peer, frames)

    def _payloads(self, name: str, s: Snapshot) -> list[bytes]:
        d = MSGS[name]
        v_cm = SPEED_M_S * 100.0
        frac = max(0.0, s.energy) / ENERGY_START
        if name == "HEARTBEAT":
            return [
                pack_payload(
                    d,
                    {
                        "type": mavdef.MAV_TYPE_FIXED_WING,
                        "autopilot": mavdef.MAV_AUTOPILOT_GENERIC,
                        "base_mode": mavdef.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                        | mavdef.MAV_MODE_FLAG_GUIDED_ENABLED
                        | mavdef.MAV_MODE_FLAG_SAFETY_ARMED,
                        "custom_mode": 0,
                        "system_status": s.system_status,
                        "mavlink_version": 3,
                    },
                )
            ]
        if name == "SYS_STATUS":
            sensors = (
                mavdef.MAV_SYS_STATUS_SENSOR_3D_GYRO
                | mavdef.MAV_SYS_STATUS_SENSOR_3D_MAG
                | mavdef.MAV_SYS_STATUS_SENSOR_GPS
                | mavdef.MAV_SYS_STATUS_SENSOR_LASER_POSITION
                | mavdef.MAV_SYS_STATUS_SENSOR_BATTERY
            )
            # As ArduPilot does: the pre-arm checks pass, and the geofence (none here) is not breached.
            sensors |= mavdef.MAV_SYS_STATUS_PREARM_CHECK
            health = sensors | mavdef.MAV_SYS_STATUS_GEOFENCE
            return [
                pack_payload(
                    d,
                    {
                        "onboard_control_sensors_present": sensors,
                        "onboard_control_sensors_enabled": sensors,
                        "onboard_control_sensors_health": health,
                        "load": 0,
                        "voltage_battery": _battery_mv(frac),
                        "current_battery": -1,
                        "battery_remaining": int(100 * frac),
                        "drop_rate_comm": 0,
                        "errors_comm": min(s.errors_comm, 65535),
                    },
                )
            ]
        if name == "BATTERY_STATUS":
            return [
                pack_payload(
                    d,
                    {
                        "id": 0,
                        "battery_function": mavdef.MAV_BATTERY_FUNCTION_ALL,
                        "type": mavdef.MAV_BATTERY_TYPE_LIPO,
                        "temperature": 32767,
                        "voltages": [_battery_mv(frac)] + [65535] * 9,
                        "current_battery": -1,
                        "current_consumed": -1,
                        "energy_consumed": int(ENERGY_START - s.energy),  # 1 energy unit = 1 hJ
                        "battery_remaining": int(100 * frac),
                        "time_remaining": int(max(0.0, s.energy) / ENERGY_PER_STEP * STEP_S),
                        "charge_state": mavdef.MAV_BATTERY_CHARGE_STATE_OK
                        if frac > 0.2
                        else mavdef.MAV_BATTERY_CHARGE_STATE_LOW,
                    },
                )
            ]
        if name == "SYSTEM_TIME":
            return [
                pack_payload(
                    d, {"time_unix_usec": SIM_EPOCH_UNIX_US + s.time_usec, "time_boot_ms": s.time_boot_ms}
                )
            ]
        if name == "GPS_RAW_INT":
            return [
                pack_payload(
                    d,
                    {
                        "time_usec": s.time_usec,
                        "fix_type": mavdef.GPS_FIX_TYPE_3D_FIX,
                        "lat": s.lat_e7,
                        "lon": s.lon_e7,
                        "alt": int(ALTITUDE_M * 1000),
                        "eph": 100,
                        "epv": 100,
                        "vel": int(v_cm + 0.5),
                        "cog": s.hdg_cdeg,
                        "satellites_visible": 12,
                    },
                )
            ]
        if name == "GLOBAL_POSITION_INT":
            return [
                pack_payload(
                    d,
                    {
                        "time_boot_ms": s.time_boot_ms,
                        "lat": s.lat_e7,
                        "lon": s.lon_e7,
                        "alt": int(ALTITUDE_M * 1000),
                        "relative_alt": int(ALTITUDE_M * 1000),
                        "vx": int(round(v_cm * math.cos(s.heading_rad))),
                        "vy": int(round(v_cm * math.sin(s.heading_rad))),
                        "vz": 0,
                        "hdg": s.hdg_cdeg,
                    },
                )
            ]
        if name == "ATTITUDE":
            yaw = s.heading_rad if s.heading_rad <= math.pi else s.heading_rad - 2.0 * math.pi
            bank = math.atan(SPEED_M_S * s.yaw_rate_rad_s / GRAVITY_M_S2)  # coordinated turn
            return [
                pack_payload(
                    d,
                    {
                        "time_boot_ms": s.time_boot_ms,
                        "roll": bank,
                        "pitch": 0.0,
                        "yaw": yaw,
                        "rollspeed": 0.0,
                        "pitchspeed": 0.0,
                        "yawspeed": s.yaw_rate_rad_s,
                    },
                )
            ]
        if name == "VFR_HUD":
            return [
                pack_payload(
                    d,
                    {
                        "airspeed": SPEED_M_S,
                        "groundspeed": SPEED_M_S,
                        "heading": int(s.hdg_cdeg // 100),
                        "throttle": 50,
                        "alt": ALTITUDE_M,
                        "climb": 0.0,
                    },
                )
            ]
        if name == "DISTANCE_SENSOR":
            out = []
            for sid, ((orient, quat), r) in enumerate(zip(SONAR_ORIENTATIONS, s.ranges_cm)):
                out.append(
                    pack_payload(
                        d,
                        {
                            "time_boot_ms": s.time_boot_ms,
                            "min_distance": 0,
                            "max_distance": SONAR_RANGE_CM,
                            "current_distance": r,
                            "type": mavdef.MAV_DISTANCE_SENSOR_ULTRASOUND,
                            "id": sid,
                            "orientation": orient,
                            "covariance": 255,
                            "quaternion": quat,
                            "signal_quality": 0,
                        },
                    )
                )
            return out
        raise KeyError(name)

    def heartbeat(self, snap: Snapshot) -> None:
        """A HEARTBEAT to every active peer now (on a change of system status)."""
        d = MSGS["HEARTBEAT"]
        (pl,) = self._payloads("HEARTBEAT", snap)
        for peer in self.peers:
            if peer.active:
                self.send(peer, [peer.encoder.frame_payload(d, pl)])

    def statustext(self, severity: int, text: str) -> None:
        d = MSGS["STATUSTEXT"]
        pl = pack_payload(d, {"severity": severity, "text": text[:50]})
        for peer in self.peers:
            self.send(peer, [peer.encoder.frame_payload(d, pl)])

    # ------------------------------------------------------------ receiving
    def poll(self, snap: Snapshot | None) -> list[tuple[str, dict, Frame]]:
        """Read what has arrived, within the budgets of the module docstring: the autopilot
        socket first, then the tools' socket; answer requests; return the own autopilot's
        SET_ATTITUDE_TARGET and DO_FLIGHTTERMINATION frames as (name, fields, frame)."""
        out: list[tuple[str, dict, Frame]] = []
        self._read(
            self.autopilot_sock,
            self.autopilot_by_addr,
            self.autopilot_checker,
            AUTOPILOT_POLL_DATAGRAMS,
            None,
            snap,
            out,
        )
        self._read(self.sock, self.by_addr, self.checker, TOOLS_POLL_DATAGRAMS, TOOLS_POLL_S, snap, out)
        return out

    def _read(
        self,
        sock,
        peers: dict,
        checker: SignatureChecker | None,
        max_datagrams: int,
        max_s: float | None,
        snap: Snapshot | None,
        out: list,
    ) -> None:
        t_end = time.perf_counter() + max_s if max_s is not None else None
        for _ in range(max_datagrams):
            try:
                # One byte over the limit is enough to tell an oversize datagram (the kernel drops
                # the rest of it), which parse_datagram then refuses unparsed.
                data, addr = sock.recvfrom(DATAGRAM_LIMIT + 1)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                continue  # e.g. ECONNREFUSED left over from an ICMP error: nothing was lost
            peer = peers.get(addr)
            if peer is None:
                self.counters.unknown_peer += 1
            else:
                for fr in parse_datagram(data, self.parse):
                    if checker is not None:
                        verdict = checker.check(fr.raw, fr.sysid, fr.compid)
                        if verdict != "ok":
                            setattr(self.counters, verdict, getattr(self.counters, verdict) + 1)
                            self.counters.autopilot_link_refused += checker is self.autopilot_checker
                            continue
                    peer.active = True
                    r = self._handle(peer, fr, snap)
                    if r is not None:
                        out.append(r)
            if t_end is not None and time.perf_counter() >= t_end:
                break
        self.counters.poll_budget_stops += 1

    def is_own_autopilot(self, peer: Peer, fr: Frame) -> bool:
        return peer.name == "autopilot" and fr.sysid == self.sysid and fr.compid == AUTOPILOT_COMPID

    def _refuse(self, peer: Peer, fr: Frame, cmd: int | None = None) -> None:
        """A command with a non-finite or out-of-range field: counted, never applied; a
        COMMAND_LONG is answered MAV_RESULT_DENIED ("invalid parameters, do not retry"), within
        the peer's answer budget."""
        self.counters.bad_commands += 1
        if cmd is not None and self._may_answer(peer):
            self._answer(peer, [self._ack_frame(peer, fr, cmd, mavdef.MAV_RESULT_DENIED)])

    def _may_answer(self, peer: Peer) -> bool:
        if peer.answers.allow(time.monotonic()):
            return True
        self.counters.rate_limited += 1
        return False

    def _handle(self, peer: Peer, fr: Frame, snap: Snapshot | None):
        d = MSGS_BY_ID[fr.msgid]
        name = d.name
        if name == "HEARTBEAT":
            return None
        f = unpack_payload(d, fr.payload)
        if name == "SET_ATTITUDE_TARGET":
            if not (self.is_own_autopilot(peer, fr) and f["target_system"] == self.sysid):
                self.counters.foreign_commands += 1
                return None
            if not abs(f["body_yaw_rate"]) <= MAX_BODY_YAW_RATE_RAD_S:  # also False for NaN
                self._refuse(peer, fr)
                return None
            return name, f, fr
        if f.get("target_system", 0) not in (0, self.sysid) or name not in ANSWERED:
            return None
        if name == "COMMAND_LONG":
            cmd = f["command"]
            if not all(math.isfinite(f[p]) for p in COMMAND_PARAMS_READ.get(cmd, ())):
                self._refuse(peer, fr, cmd)
                return None
            if cmd == mavdef.MAV_CMD_DO_FLIGHTTERMINATION:
                if not self.is_own_autopilot(peer, fr):
                    self.counters.foreign_commands += 1  # answered DENIED below
                elif not 0.0 <= f["param2"] <= MAX_STEPS:  # param2 names the step
                    self._refuse(peer, fr, cmd)
                    return None
                else:
                    return name, f, fr  # the vehicle acks it (it knows the step)
        if self._may_answer(peer):
            self._answer(peer, self._answer_frames(peer, fr, name, f, snap))
        return None

    def _answer_frames(self, peer: Peer, fr: Frame, name: str, f: dict, snap: Snapshot | None) -> list[bytes]:
        """The frames that answer request ``name`` of ``peer`` (possibly none)."""
        if name == "COMMAND_LONG":
            cmd = f["command"]
            if cmd == mavdef.MAV_CMD_DO_FLIGHTTERMINATION:  # not from the own autopilot
                return [self._ack_frame(peer, fr, cmd, mavdef.MAV_RESULT_DENIED)]
            extra: list[bytes] = []
            result = self._command(peer, cmd, f, snap, extra)
            return extra + [self._ack_frame(peer, fr, cmd, result)]
        if name == "REQUEST_DATA_STREAM":
            self._data_stream(peer, f["req_stream_id"], f["req_message_rate"], f["start_stop"])
            return []
        if name == "PARAM_REQUEST_LIST":
            return [self._param_value(peer, i) for i in range(len(self.params))]
        if name in ("PARAM_REQUEST_READ", "PARAM_SET"):
            pid = f["param_id"].decode("ascii", "replace")
            idx = next((i for i, (n, _) in enumerate(self.params) if n == pid), -1)
            if name == "PARAM_REQUEST_READ" and idx < 0 and 0 <= f["param_index"] < len(self.params):
                idx = f["param_index"]
            # PARAM_SET: the parameters are read-only; the answer gives the value kept.
            return [self._param_value(peer, idx)] if idx >= 0 else []
        if name == "FILE_TRANSFER_PROTOCOL":
            return [self._ftp_nak(peer, fr, bytes(f["payload"]))]
        if name == "MISSION_REQUEST_LIST":
            return [
                peer.encoder.encode(
                    "MISSION_COUNT",
                    count=0,
                    target_system=fr.sysid,
                    target_component=fr.compid,
                    mission_type=f["mission_type"],
                )
            ]
        return []

    def _answer(self, peer: Peer, frames: list[bytes]) -> None:
        peer.answers.tokens -= len(frames)
        self.send(peer, frames)

    def ack(self, peer: Peer, fr: Frame, command: int, result: int, result_param2: int = 0) -> None:
        """COMMAND_ACK of the own autopilot's commands (``sitl.vehicle``): not rate-limited, since
        the autopilot's link carries one command a step."""
        self.send(peer, [self._ack_frame(peer, fr, command, result, result_param2)])

    def _ack_frame(self, peer: Peer, fr: Frame, command: int, result: int, result_param2: int = 0) -> bytes:
        self.counters.acks_sent += 1
        return peer.encoder.encode(
            "COMMAND_ACK",
            command=command,
            result=result,
            progress=0,
            result_param2=result_param2,
            target_system=fr.sysid,
            target_component=fr.compid,
        )

    def _command(self, peer: Peer, cmd: int, f: dict, snap: Snapshot | None, extra: list[bytes]) -> int:
        """MAV_RESULT of COMMAND_LONG ``cmd`` (its params read are finite); frames that answer
        it besides the ack go to ``extra``."""
        if cmd == mavdef.MAV_CMD_SET_MESSAGE_INTERVAL:
            d = MSGS_BY_ID.get(int(f["param1"]))
            if d is None or d.name not in TELEMETRY_MSGS:
                return mavdef.MAV_RESULT_DENIED
            interval = f["param2"]
            if interval == 0:
                peer.rates[d.name] = peer.defaults.get(d.name, 0)
            elif interval < 0:
                peer.rates[d.name] = 0
            else:
                peer.rates[d.name] = steps_for_interval_us(interval)
            return mavdef.MAV_RESULT_ACCEPTED
        if cmd == mavdef.MAV_CMD_GET_MESSAGE_INTERVAL:
            d = MSGS_BY_ID.get(int(f["param1"]))
            if d is None:
                return mavdef.MAV_RESULT_DENIED
            n = peer.rates.get(d.name, 0)
            us = int(n * STEP_S * 1e6) if n else -1
            extra.append(peer.encoder.encode("MESSAGE_INTERVAL", message_id=d.id, interval_us=us))
            return mavdef.MAV_RESULT_ACCEPTED
        if cmd == mavdef.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            extra.append(self._autopilot_version(peer))
            return mavdef.MAV_RESULT_ACCEPTED
        if cmd == mavdef.MAV_CMD_REQUEST_MESSAGE:
            d = MSGS_BY_ID.get(int(f["param1"]))
            if d is None:
                return mavdef.MAV_RESULT_DENIED
            if d.name == "AUTOPILOT_VERSION":
                extra.append(self._autopilot_version(peer))
                return mavdef.MAV_RESULT_ACCEPTED
            if d.name in TELEMETRY_MSGS and snap is not None:
                extra.extend(peer.encoder.frame_payload(d, pl) for pl in self._payloads(d.name, snap))
                return mavdef.MAV_RESULT_ACCEPTED
            return mavdef.MAV_RESULT_DENIED
        return mavdef.MAV_RESULT_UNSUPPORTED

    def _data_stream(self, peer: Peer, stream_id: int, rate_hz: int, start: int) -> None:
        groups = list(DATA_STREAMS) if stream_id == mavdef.MAV_DATA_STREAM_ALL else [stream_id]
        for g in groups:
            for msg in DATA_STREAMS.get(g, ()):
                if not start or rate_hz <= 0:
                    peer.rates[msg] = 0 if not start else peer.defaults.get(msg, 0)
                else:
                    peer.rates[msg] = steps_for_interval_us(1e6 / rate_hz)

    def _ftp_nak(self, peer: Peer, fr: Frame, req: bytes) -> bytes:
        """MAVFTP is not offered: every request gets a NAK at once (FileNotFound for an open,
        UnknownCommand otherwise), so a ground station falls back to PARAM_REQUEST_LIST at once
        instead of waiting for its FTP timeout."""
        seq = int.from_bytes(req[0:2], "little")
        opcode = req[3]
        resp = bytearray(251)
        resp[0:2] = ((seq + 1) & 0xFFFF).to_bytes(2, "little")
        resp[2] = req[2]  # session
        resp[3] = FTP_NAK
        resp[4] = 1  # data size
        resp[5] = opcode  # req_opcode
        resp[12] = FTP_ERR_FILE_NOT_FOUND if opcode in FTP_OPEN_OPCODES else FTP_ERR_UNKNOWN_COMMAND
        return peer.encoder.encode(
            "FILE_TRANSFER_PROTOCOL",
            target_network=0,
            target_system=fr.sysid,
            target_component=fr.compid,
            payload=list(resp),
        )

    def _param_value(self, peer: Peer, idx: int) -> bytes:
        name, value = self.params[idx]
        return peer.encoder.encode(
            "PARAM_VALUE",
            param_id=name,
            param_value=value,
            param_type=mavdef.MAV_PARAM_TYPE_REAL32,
            param_count=len(self.params),
            param_index=idx,
        )

    def _autopilot_version(self, peer: Peer) -> bytes:
        caps = (
            mavdef.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            | mavdef.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
            | mavdef.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
        )
        return peer.encoder.encode(
            "AUTOPILOT_VERSION",
            capabilities=caps,
            flight_sw_version=FLIGHT_SW_VERSION,
            vendor_id=0,
            product_id=0,
            uid=self.sysid,
        )

    def stats(self) -> dict:
        return {**self.parse.as_dict(), **self.counters.as_dict()}


def _udp_socket(port: int) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    s.bind(("127.0.0.1", port))
    s.setblocking(False)
    return s


def _battery_mv(frac: float) -> int:
    return int(10500 + 2100 * frac)

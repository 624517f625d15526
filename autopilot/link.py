"""The autopilot's MAVLink link to its own vehicle: decoded telemetry per step, and commands.

The autopilot is the onboard companion computer of vehicle I: system id I + 1, component
MAV_COMP_ID_ONBOARD_COMPUTER. It reads only frames that come from its vehicle's address with
the vehicle's system id and component (and, with signing on, a good signature), and keeps,
per step (named by time_boot_ms), what the network needs: GLOBAL_POSITION_INT (lat, lon in
degE7, hdg in cdeg) and the three DISTANCE_SENSOR ranges (cm). Nothing here knows the world.

Its one link has one key: ``autopilot_key`` (the swarm's own key for this link) when given, else
``signing_key``; with a key, unsigned, wrongly signed and replayed frames are refused and counted.
A poll reads at most POLL_DATAGRAMS datagrams; datagrams over ``DATAGRAM_LIMIT`` are refused
unparsed. The yaw rate it sends is always one the vehicle accepts: finite and within
``MAX_BODY_YAW_RATE_RAD_S`` (``steer``).
"""

from __future__ import annotations

import math
import select
import socket
import time
from dataclasses import dataclass, field

import pymavlink.dialects.v20.common as mavdef

from sitl.mavlink_io import (
    AUTOPILOT_COMPID,
    DATAGRAM_LIMIT,
    MAX_BODY_YAW_RATE_RAD_S,
    MSGS,
    STEPS_PER_SECOND,
    VEHICLE_COMPID,
    Encoder,
    ParseCounters,
    SignatureChecker,
    Signer,
    pack_datagrams,
    parse_datagram,
    positional,
    step_of_time_ms,
    step_time_ms,
    unpack_flat,
    unpack_payload,
)

_GPI = MSGS["GLOBAL_POSITION_INT"]
_DS = MSGS["DISTANCE_SENSOR"]
_ACK = MSGS["COMMAND_ACK"]
_SAT = MSGS["SET_ATTITUDE_TARGET"]
# Read and written every step, positionally (sitl.mavlink_messages.positional checks these orders):
# GLOBAL_POSITION_INT's time_boot_ms, lat, lon and hdg; DISTANCE_SENSOR's time_boot_ms,
# current_distance and id; the steering's SET_ATTITUDE_TARGET. The same values and bytes as the
# dict forms (tests/test_vehicle_step.py), at a fraction of their cost.
positional(
    "GLOBAL_POSITION_INT", ("time_boot_ms", "lat", "lon", "alt", "relative_alt", "vx", "vy", "vz", "hdg")
)
positional(
    "DISTANCE_SENSOR",
    ("time_boot_ms", "min_distance", "max_distance", "current_distance", "type", "id", "orientation")
    + ("covariance", "horizontal_fov", "vertical_fov", "quaternion", "signal_quality"),
)
_SAT_STRUCT = positional(
    "SET_ATTITUDE_TARGET",
    ("time_boot_ms", "q", "body_roll_rate", "body_pitch_rate", "body_yaw_rate", "thrust")
    + ("target_system", "target_component", "type_mask"),
)
STEER_TYPE_MASK = (
    mavdef.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
    | mavdef.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
    | mavdef.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE
    | mavdef.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
)
TAG_ACK_TIMEOUT_S = 0.25
TAG_RETRIES = 20
# The vehicle sends ~5 frames a step in one or two datagrams; the bound only keeps a flood from
# holding a poll (datagrams from other addresses cost a recvfrom each and are not parsed).
POLL_DATAGRAMS = 256


@dataclass
class StepTelemetry:
    """What the vehicle said about state k."""

    lat_e7: int | None = None
    lon_e7: int | None = None
    hdg_cdeg: int | None = None
    ranges_cm: dict = field(default_factory=dict)  # sensor id (0 left, 1 front, 2 right) -> cm
    copies: int = 0  # GLOBAL_POSITION_INT frames received for this step (> 1: the vehicle repeated it)

    def complete(self) -> bool:
        return self.lat_e7 is not None and len(self.ranges_cm) == 3


@dataclass
class AutopilotCounters:
    foreign: int = 0  # frames not from the own vehicle (address, system or component)
    unsigned: int = 0
    bad_signature: int = 0
    replay: int = 0
    tag_retries: int = 0
    repeats: int = 0  # commands sent again because the vehicle repeated a step's telemetry
    nonfinite_yaw_rate: int = 0  # steering the network made NaN (overflowing weights): sent as 0
    clipped_yaw_rate: int = 0  # steering beyond the largest turn: sent as that turn's rate


class AutopilotLink:
    """``vehicle_addr``: the vehicle's socket for this link (P + 10·I + 4)."""

    def __init__(
        self,
        instance: int,
        bind_port: int,
        vehicle_addr: tuple[str, int],
        signing_key: bytes | None,
        *,
        autopilot_key: bytes | None = None,
    ):
        self.sysid = instance + 1
        self.vehicle_addr = (socket.gethostbyname(vehicle_addr[0]), int(vehicle_addr[1]))
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock.bind(("127.0.0.1", bind_port))
        self.sock.setblocking(False)
        key = autopilot_key or signing_key
        self.enc = Encoder(self.sysid, AUTOPILOT_COMPID, Signer(key, 0) if key else None)
        self.checker = SignatureChecker(key) if key else None
        self.parse = ParseCounters()
        self.counters = AutopilotCounters()
        self.steps: dict[int, StepTelemetry] = {}
        self.acks: dict[int, int] = {}  # step -> MAV_RESULT of the DO_FLIGHTTERMINATION ack
        self.newest_step = -1
        self.commands: dict[int, tuple[float, bool]] = {}  # step -> (yaw rate sent, tag sent)

    def poll(self) -> None:
        for _ in range(POLL_DATAGRAMS):
            try:
                data, addr = self.sock.recvfrom(DATAGRAM_LIMIT + 1)  # longer: refused by parse_datagram
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                continue
            if addr != self.vehicle_addr:
                self.counters.foreign += 1
                continue
            for fr in parse_datagram(data, self.parse):
                if fr.sysid != self.sysid or fr.compid != VEHICLE_COMPID:
                    self.counters.foreign += 1
                    continue
                if self.checker is not None:
                    verdict = self.checker.check(fr.raw, fr.sysid, fr.compid)
                    if verdict != "ok":
                        setattr(self.counters, verdict, getattr(self.counters, verdict) + 1)
                        continue
                if fr.msgid == _GPI.id:
                    f = unpack_flat(_GPI, fr.payload)  # time_boot_ms, lat, lon, ..., hdg
                    t = self._step(step_of_time_ms(f[0]))
                    t.lat_e7, t.lon_e7, t.hdg_cdeg = f[1], f[2], f[8]
                    t.copies += 1
                elif fr.msgid == _DS.id:
                    f = unpack_flat(_DS, fr.payload)  # time_boot_ms, .., current_distance, .., id
                    if 0 <= f[5] <= 2:
                        self._step(step_of_time_ms(f[0])).ranges_cm[f[5]] = f[3]
                elif fr.msgid == _ACK.id:
                    f = unpack_payload(_ACK, fr.payload)
                    if (
                        f["command"] == mavdef.MAV_CMD_DO_FLIGHTTERMINATION
                        and f["target_system"] == self.sysid
                    ):
                        self.acks[f["result_param2"]] = f["result"]

    def _step(self, k: int) -> StepTelemetry:
        t = self.steps.get(k)
        if t is None:
            t = self.steps[k] = StepTelemetry()
            if k > self.newest_step:
                self.newest_step = k
            for old in [s for s in self.steps if s < k - 8]:
                del self.steps[old]
        return t

    def wait(self, timeout_s: float) -> None:
        try:
            select.select([self.sock], [], [], max(0.0, timeout_s))
        except InterruptedError:
            pass
        self.poll()

    def _send(self, frames: list[bytes]) -> None:
        for dg in pack_datagrams(frames):
            try:
                self.sock.sendto(dg, self.vehicle_addr)
            except OSError:
                pass

    def steer(self, k: int, yaw_rate_rad_s: float) -> None:
        """SET_ATTITUDE_TARGET for step k (time_boot_ms names the step): only the body yaw rate.

        A rate the vehicle would refuse is never sent. NaN comes from a network whose sums
        overflow (weights ~1e308: inf / (1 + inf) in the activation); it is sent as 0 (straight
        on, the middle of the turn rule's range), and a rate beyond the largest turn's is sent as
        that rate (the vehicle's own clip). A finite network's rate is always within the bound
        (``autopilot.network.decide`` keeps |turn| <= MAX_TURN_RAD), so nothing changes for it."""
        if not math.isfinite(yaw_rate_rad_s):
            self.counters.nonfinite_yaw_rate += 1
            yaw_rate_rad_s = 0.0
        elif abs(yaw_rate_rad_s) > MAX_BODY_YAW_RATE_RAD_S:
            self.counters.clipped_yaw_rate += 1
            yaw_rate_rad_s = math.copysign(MAX_BODY_YAW_RATE_RAD_S, yaw_rate_rad_s)
        self.commands[k] = (yaw_rate_rad_s, self.commands.get(k, (0.0, False))[1])
        payload = _SAT_STRUCT.pack(
            step_time_ms(k),
            1.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            yaw_rate_rad_s,
            0.0,
            self.sysid,
            VEHICLE_COMPID,
            STEER_TYPE_MASK,
        )
        frames = [self.enc.frame_payload(_SAT, payload)]
        if k % STEPS_PER_SECOND == 0:
            frames.append(
                self.enc.encode(
                    "HEARTBEAT",
                    type=mavdef.MAV_TYPE_ONBOARD_CONTROLLER,
                    autopilot=mavdef.MAV_AUTOPILOT_INVALID,
                    base_mode=0,
                    custom_mode=0,
                    system_status=mavdef.MAV_STATE_ACTIVE,
                    mavlink_version=3,
                )
            )
        self._send(frames)

    def tag(self, k: int) -> bool:
        """MAV_CMD_DO_FLIGHTTERMINATION for step k (param2 = k), repeated until acknowledged."""
        self.commands[k] = (0.0, True)
        for attempt in range(TAG_RETRIES):
            self._send(
                [
                    self.enc.encode(
                        "COMMAND_LONG",
                        target_system=self.sysid,
                        target_component=VEHICLE_COMPID,
                        command=mavdef.MAV_CMD_DO_FLIGHTTERMINATION,
                        confirmation=attempt,
                        param1=1.0,
                        param2=float(k),
                    )
                ]
            )
            deadline = time.monotonic() + TAG_ACK_TIMEOUT_S
            while time.monotonic() < deadline:
                self.wait(deadline - time.monotonic())
                if k in self.acks:
                    return self.acks[k] == mavdef.MAV_RESULT_ACCEPTED
            self.counters.tag_retries += 1
        return False

    def repeat(self, k: int) -> None:
        """Send step k's commands again (freshly framed, so that a signed repeat is no replay)."""
        yaw_rate, tagged = self.commands[k]
        if tagged:
            self._send(
                [
                    self.enc.encode(
                        "COMMAND_LONG",
                        target_system=self.sysid,
                        target_component=VEHICLE_COMPID,
                        command=mavdef.MAV_CMD_DO_FLIGHTTERMINATION,
                        param1=1.0,
                        param2=float(k),
                    )
                ]
            )
        self.steer(k, yaw_rate)
        self.counters.repeats += 1
        for old in [s for s in self.commands if s < k - 8]:
            del self.commands[old]

    def close(self) -> None:
        self.sock.close()

    def stats(self) -> dict:
        return {**self.parse.as_dict(), **self.counters.__dict__}

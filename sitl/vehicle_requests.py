"""The vehicle's answers to what a ground station asks: COMMAND_LONG results (message intervals,
AUTOPILOT_VERSION, a message on request), REQUEST_DATA_STREAM groups, the read-only parameters,
a NAK to every MAVFTP request and which messages count as requests. ``sitl.vehicle_link``
decides whether a request is answered (its source, its fields, the peer's answer budget) and
sends the frames built here.
"""

from __future__ import annotations

import math

import pymavlink.dialects.v20.common as mavdef

from sitl.mavlink_io import MSGS_BY_ID, Frame, steps_for_interval_us
from sitl.params import (
    ENERGY_PER_STEP,
    ENERGY_START,
    MAX_TURN_RAD,
    SONAR_RANGE_CM,
    SPEED_M_S,
    STEP_LENGTH_M,
    STEP_S,
)
from sitl.vehicle_peers import Peer
from sitl.vehicle_telemetry import TELEMETRY_MSGS, Snapshot, telemetry_payloads

FLIGHT_SW_VERSION = (0 << 24) | (1 << 16) | (0 << 8) | 255  # 0.1.0 release

# REQUEST_DATA_STREAM groups (ArduPilot's grouping).
DATA_STREAMS = {
    mavdef.MAV_DATA_STREAM_RAW_SENSORS: (),
    mavdef.MAV_DATA_STREAM_EXTENDED_STATUS: ("SYS_STATUS", "GPS_RAW_INT"),
    mavdef.MAV_DATA_STREAM_POSITION: ("GLOBAL_POSITION_INT",),
    mavdef.MAV_DATA_STREAM_EXTRA1: ("ATTITUDE",),
    mavdef.MAV_DATA_STREAM_EXTRA2: ("VFR_HUD",),
    mavdef.MAV_DATA_STREAM_EXTRA3: ("BATTERY_STATUS", "SYSTEM_TIME", "DISTANCE_SENSOR"),
}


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


def command_result(
    peer: Peer, sysid: int, cmd: int, f: dict, snap: Snapshot | None, extra: list[bytes]
) -> int:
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
        extra.append(autopilot_version(peer, sysid))
        return mavdef.MAV_RESULT_ACCEPTED
    if cmd == mavdef.MAV_CMD_REQUEST_MESSAGE:
        d = MSGS_BY_ID.get(int(f["param1"]))
        if d is None:
            return mavdef.MAV_RESULT_DENIED
        if d.name == "AUTOPILOT_VERSION":
            extra.append(autopilot_version(peer, sysid))
            return mavdef.MAV_RESULT_ACCEPTED
        if d.name in TELEMETRY_MSGS and snap is not None:
            extra.extend(peer.encoder.frame_payload(d, pl) for pl in telemetry_payloads(d.name, snap))
            return mavdef.MAV_RESULT_ACCEPTED
        return mavdef.MAV_RESULT_DENIED
    return mavdef.MAV_RESULT_UNSUPPORTED


def data_stream(peer: Peer, stream_id: int, rate_hz: int, start: int) -> None:
    """REQUEST_DATA_STREAM: set the rates of stream group ``stream_id`` (ALL: every group) of ``peer``."""
    groups = list(DATA_STREAMS) if stream_id == mavdef.MAV_DATA_STREAM_ALL else [stream_id]
    for g in groups:
        for msg in DATA_STREAMS.get(g, ()):
            if not start or rate_hz <= 0:
                peer.rates[msg] = 0 if not start else peer.defaults.get(msg, 0)
            else:
                peer.rates[msg] = steps_for_interval_us(1e6 / rate_hz)


def ftp_nak(peer: Peer, fr: Frame, req: bytes) -> bytes:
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


def param_value(peer: Peer, params: list[tuple[str, float]], idx: int) -> bytes:
    """PARAM_VALUE of parameter ``idx`` of ``params``."""
    name, value = params[idx]
    return peer.encoder.encode(
        "PARAM_VALUE",
        param_id=name,
        param_value=value,
        param_type=mavdef.MAV_PARAM_TYPE_REAL32,
        param_count=len(params),
        param_index=idx,
    )


def autopilot_version(peer: Peer, sysid: int) -> bytes:
    """AUTOPILOT_VERSION of vehicle ``sysid``: MAVLink 2, float parameters, SET_ATTITUDE_TARGET."""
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
        uid=sysid,
    )

"""MAVLink 2 on the swarm's UDP links: ports, simulated time, frame encoding, parsing and signing.

Shared by the vehicle (``sitl.vehicle``), its onboard autopilot (``autopilot.link``) and the
ground station (``ground_station.fly_cmd``). It imports pymavlink's message definitions (ids,
CRC extras, payload layouts) and nothing of the world model.

The layer's parts, one job each: ``sitl.mavlink_ports`` (ports, ids, addresses),
``sitl.mavlink_messages`` (message layouts, payloads, the CRC), ``sitl.mavlink_signing`` (keys,
signer, checker), ``sitl.mavlink_frames`` (the encoder, datagram packing, sizes) and
``sitl.mavlink_parse`` (datagrams parsed into frames, bounded work). This module owns simulated
time on the wire and is the layer's one import for its users: every public name of the parts is
importable from here.

Simulated time: state k of an episode is at ``step_time_us(k)`` µs after boot; every MAVLink
time field carries simulated time, and a command names its step by ``time_boot_ms``.
"""

from __future__ import annotations

import struct

from sitl.mavlink_frames import (
    DATAGRAM_LIMIT,
    MAX_DATAGRAM,
    MAX_FRAME,
    PACK_LIMIT,
    Encoder,
    pack_datagrams,
)
from sitl.mavlink_messages import (
    CRC_EXTRA,
    MSGS,
    MSGS_BY_ID,
    MsgDef,
    pack_payload,
    positional,
    unpack_flat,
    unpack_payload,
    x25crc,
)
from sitl.mavlink_parse import (
    Frame,
    ParseCounters,
    decode,
    parse_datagram,
)
from sitl.mavlink_ports import (
    AUTOPILOT_COMPID,
    DEFAULT_BASE_PORT,
    GCS_COMPID,
    GCS_PORT,
    GCS_SYSID,
    VEHICLE_COMPID,
    ZENOH_PORT_OFFSET,
    Ports,
    is_loopback,
    parse_hostport,
    ports_for,
    swarm_port_span,
    sysid_for,
    zenoh_port_for,
)
from sitl.mavlink_signing import (
    REPLAY_WINDOW_10US,
    SIGNING_EPOCH_UNIX_S,
    SignatureChecker,
    Signer,
    load_signing_key,
)
from sitl.params import MAX_TURN_RAD, STEP_S

# The parts' names, importable from here (see the module docstring), and simulated time's.
__all__ = [
    "DEFAULT_BASE_PORT",
    "GCS_PORT",
    "ZENOH_PORT_OFFSET",
    "GCS_SYSID",
    "GCS_COMPID",
    "VEHICLE_COMPID",
    "AUTOPILOT_COMPID",
    "Ports",
    "ports_for",
    "zenoh_port_for",
    "sysid_for",
    "swarm_port_span",
    "parse_hostport",
    "is_loopback",
    "x25crc",
    "MsgDef",
    "MSGS",
    "MSGS_BY_ID",
    "CRC_EXTRA",
    "pack_payload",
    "unpack_payload",
    "positional",
    "unpack_flat",
    "SIGNING_EPOCH_UNIX_S",
    "REPLAY_WINDOW_10US",
    "load_signing_key",
    "Signer",
    "SignatureChecker",
    "MAX_DATAGRAM",
    "PACK_LIMIT",
    "MAX_FRAME",
    "DATAGRAM_LIMIT",
    "Encoder",
    "pack_datagrams",
    "Frame",
    "ParseCounters",
    "parse_datagram",
    "decode",
    "STEP_US",
    "step_time_us",
    "step_time_ms",
    "step_of_time_ms",
    "steps_for_interval_us",
    "STEPS_PER_SECOND",
    "MAX_BODY_YAW_RATE_RAD_S",
]

STEP_US = STEP_S * 1e6


def step_time_us(k: int) -> int:
    """Simulated µs since boot of state k (rounded half up)."""
    return int(k * STEP_US + 0.5)


def step_time_ms(k: int) -> int:
    """Simulated ms since boot of state k: the ``time_boot_ms`` that names step k."""
    return int(k * STEP_US / 1000.0 + 0.5)


def step_of_time_ms(time_boot_ms: int) -> int:
    """Inverse of ``step_time_ms`` (steps are ~147 ms apart, so rounding is unambiguous)."""
    return int(time_boot_ms * 1000.0 / STEP_US + 0.5)


def steps_for_interval_us(interval_us: float) -> int:
    """A message interval (µs) as a whole number of steps, at least one step."""
    return max(1, int(interval_us / STEP_US + 0.5))


STEPS_PER_SECOND = steps_for_interval_us(1e6)  # 7: "1 Hz" in simulated time

# The largest |SET_ATTITUDE_TARGET.body_yaw_rate| a valid autopilot sends (rad/s): the float32 of
# MAX_TURN_RAD / STEP_S, exactly what ``maps.wire.turn_to_yaw_rate`` makes of the largest turn
# (about 2.3808 rad/s, 136.4 deg/s). The vehicle refuses anything beyond it, and anything
# non-finite; the autopilot never sends either (``autopilot.link``).
MAX_BODY_YAW_RATE_RAD_S = float(struct.unpack("<f", struct.pack("<f", MAX_TURN_RAD / STEP_S))[0])

"""The vehicle's telemetry: what state k reports (``Snapshot``), which messages each link sends
by default and how often (intervals in simulated steps), and the payloads of every telemetry
message, wire units at the edge (degE7, cdeg, mm, mV).

Message rates are counted in simulated steps (``sitl.mavlink_io.steps_for_interval_us``): a
message with interval n is sent with state k when k % n == 0; nothing is sent faster than once
a step, because the world has one state per step. ``sitl.vehicle_link`` sends them.

The two messages every link carries every step, GLOBAL_POSITION_INT and DISTANCE_SENSOR, are
packed positionally (``sitl.mavlink_messages.positional``, which checks the wire order at import)
rather than by ``pack_payload``'s walk over a dict of fields: the same bytes
(``tests/test_vehicle_step.py`` checks them against pymavlink's), a fifth of the cost, four times
every step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import pymavlink.dialects.v20.common as mavdef

from sitl.mavlink_io import MSGS, STEPS_PER_SECOND, pack_payload, positional
from sitl.params import ENERGY_PER_STEP, ENERGY_START, SONAR_OFFSETS_RAD, SONAR_RANGE_CM, SPEED_M_S, STEP_S

ALTITUDE_M = 20.0  # flight altitude above the (flat, 0 m MSL) ground: the world is 2-D
GRAVITY_M_S2 = 9.80665
SIM_EPOCH_UNIX_US = 1230768000 * 1_000_000  # simulated wall clock: 2009-01-01T00:00:00Z + sim time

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

_GPI = positional(
    "GLOBAL_POSITION_INT", ("time_boot_ms", "lat", "lon", "alt", "relative_alt", "vx", "vy", "vz", "hdg")
)
_DS = positional(
    "DISTANCE_SENSOR",
    (
        "time_boot_ms",
        "min_distance",
        "max_distance",
        "current_distance",
        "type",
        "id",
        "orientation",
        "covariance",
        "horizontal_fov",
        "vertical_fov",
        "quaternion",
        "signal_quality",
    ),
)
ALTITUDE_MM = int(ALTITUDE_M * 1000)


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


def telemetry_payloads(name: str, s: Snapshot) -> list[bytes]:
    """The payloads of telemetry message ``name`` at snapshot ``s`` (DISTANCE_SENSOR: one per ray)."""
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
                    "voltage_battery": battery_mv(frac),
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
                    "voltages": [battery_mv(frac)] + [65535] * 9,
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
    if name == "GLOBAL_POSITION_INT":  # positionally (module docstring)
        return [
            _GPI.pack(
                s.time_boot_ms,
                s.lat_e7,
                s.lon_e7,
                ALTITUDE_MM,
                ALTITUDE_MM,
                int(round(v_cm * math.cos(s.heading_rad))),
                int(round(v_cm * math.sin(s.heading_rad))),
                0,
                s.hdg_cdeg,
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
    if name == "DISTANCE_SENSOR":  # positionally; no field of view (0: unknown)
        t = s.time_boot_ms
        ultrasound = mavdef.MAV_DISTANCE_SENSOR_ULTRASOUND
        return [
            _DS.pack(t, 0, SONAR_RANGE_CM, r, ultrasound, sid, orient, 255, 0.0, 0.0, *quat, 0)
            for sid, ((orient, quat), r) in enumerate(zip(SONAR_ORIENTATIONS, s.ranges_cm))
        ]
    raise KeyError(name)


def battery_mv(frac: float) -> int:
    return int(10500 + 2100 * frac)

"""Wire units shared by every side: geodesy about a map's origin and MAVLink field precisions.

The SITL vehicle encodes with these functions, the autopilot decodes with them, and the batch
world applies the round trip, so a value near a distance level or a sector edge reads the same
everywhere (``docs/MODEL.md``, "Wire units"). All functions are numba-compiled and callable
from plain Python; they import nothing of the world model.
"""

import math

import numpy as np

from maps.constants import EARTH_RADIUS_M, MAX_TURN_RAD, SONAR_NO_HIT_CM, SONAR_RANGE_M, STEP_S
from maps.jit import kernel

_DEG_PER_RAD = 180.0 / math.pi
_RAD_PER_DEG = math.pi / 180.0
_RAD_PER_CDEG = math.pi / 18000.0


@kernel(inline=True)
def round_half_up(v):
    """floor(v + 0.5) as float64: the one rounding rule of every wire quantity."""
    return math.floor(v + 0.5)


@kernel(inline=True)
def _cos_lat0(origin_lat_deg):
    """cos(lat0 * pi / 180) in MODEL.md's operation order: (lat0 * pi) / 180, not lat0 * (pi / 180);
    the two differ in the last bit for about one latitude in seven, and so would x_wire."""
    return math.cos(origin_lat_deg * math.pi / 180.0)


@kernel(inline=True)
def metres_to_e7(x_m, y_m, origin_lat_deg, origin_lon_deg):
    """Local metres -> (lat_e7, lon_e7) integers (degrees * 1e7), equirectangular about the origin."""
    lat_deg = origin_lat_deg + (y_m / EARTH_RADIUS_M) * _DEG_PER_RAD
    lon_deg = origin_lon_deg + (x_m / (EARTH_RADIUS_M * _cos_lat0(origin_lat_deg))) * _DEG_PER_RAD
    return np.int64(round_half_up(lat_deg * 1e7)), np.int64(round_half_up(lon_deg * 1e7))


@kernel(inline=True)
def e7_to_metres(lat_e7, lon_e7, origin_lat_deg, origin_lon_deg):
    """(lat_e7, lon_e7) -> local metres (x_m, y_m)."""
    y_m = (lat_e7 / 1e7 - origin_lat_deg) * _RAD_PER_DEG * EARTH_RADIUS_M
    x_m = (lon_e7 / 1e7 - origin_lon_deg) * _RAD_PER_DEG * (EARTH_RADIUS_M * _cos_lat0(origin_lat_deg))
    return x_m, y_m


@kernel(inline=True)
def position_roundtrip_m(x_m, y_m, origin_lat_deg, origin_lon_deg):
    """What a receiver of GPS_RAW_INT / GLOBAL_POSITION_INT decodes for a true position."""
    lat_e7, lon_e7 = metres_to_e7(x_m, y_m, origin_lat_deg, origin_lon_deg)
    return e7_to_metres(lat_e7, lon_e7, origin_lat_deg, origin_lon_deg)


@kernel(inline=True)
def heading_to_cdeg(heading_rad):
    """Compass heading (rad, clockwise from north) -> GLOBAL_POSITION_INT.hdg (centidegrees, 0..35999)."""
    c = np.int64(round_half_up(heading_rad * _DEG_PER_RAD * 100.0)) % 36000
    return c


@kernel(inline=True)
def cdeg_to_heading(hdg_cdeg):
    """GLOBAL_POSITION_INT.hdg (centidegrees) -> compass heading in rad."""
    return hdg_cdeg * _RAD_PER_CDEG


@kernel(inline=True)
def heading_roundtrip_rad(heading_rad):
    return cdeg_to_heading(heading_to_cdeg(heading_rad))


@kernel(inline=True)
def range_to_cm(range_m):
    """Sonar range (m, or NaN / > range for no hit) -> DISTANCE_SENSOR.current_distance (cm)."""
    if not (range_m <= SONAR_RANGE_M):
        return np.int64(SONAR_NO_HIT_CM)
    return np.int64(round_half_up(range_m * 100.0))


@kernel(inline=True)
def turn_to_yaw_rate(turn_rad):
    """Turn for one step (rad) -> SET_ATTITUDE_TARGET.body_yaw_rate (float32, rad/s)."""
    return np.float32(turn_rad / STEP_S)


@kernel(inline=True)
def yaw_rate_to_turn(yaw_rate_rad_s):
    """SET_ATTITUDE_TARGET.body_yaw_rate (float32, rad/s) -> turn applied over one step (rad), clipped."""
    t = np.float64(np.float32(yaw_rate_rad_s)) * STEP_S
    if t > MAX_TURN_RAD:
        t = MAX_TURN_RAD
    elif t < -MAX_TURN_RAD:
        t = -MAX_TURN_RAD
    return t


@kernel(inline=True)
def turn_roundtrip_rad(turn_rad):
    """The turn a vehicle applies for the turn its autopilot computed."""
    return yaw_rate_to_turn(turn_to_yaw_rate(turn_rad))


# Signals between MAVs (docs/MODEL.md, "Signals"): each value in [0, 1] travels as one byte,
# code = round_half_up(v * SIGNAL_LEVELS), and is read as code / SIGNAL_LEVELS, in the batch world
# as on the swarm's bus.
SIGNAL_LEVELS = 255


@kernel(inline=True)
def signal_to_wire(value):
    """A controller's signal output (in [0, 1]; clipped) -> its wire code, 0 .. SIGNAL_LEVELS."""
    v = value
    if not v > 0.0:  # also NaN: a controller's output is finite, but a wire value never is NaN
        v = 0.0
    elif v > 1.0:
        v = 1.0
    return np.int64(round_half_up(v * SIGNAL_LEVELS))


@kernel(inline=True)
def signal_from_wire(code):
    """A signal's wire code -> the value every receiver reads, in [0, 1]."""
    return code / SIGNAL_LEVELS


@kernel(inline=True)
def signal_roundtrip(value):
    """What a teammate reads of a controller's signal output ``value``."""
    return signal_from_wire(signal_to_wire(value))

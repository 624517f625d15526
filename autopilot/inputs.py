"""The network's inputs, built only from wire values (``docs/MODEL.md``, "Network inputs").

Both the onboard autopilot (from decoded MAVLink and zenoh messages) and the batch evaluator
(from the world state after the wire round trip) call these functions, so the two see the same
bits. Nothing here imports the world model.
"""

import math

from sitl.jit import kernel
from sitl.params import SONAR_RANGE_CM, TEAMMATE_NEARBY_M

TWO_PI = 2.0 * math.pi
SECTOR_RAD = math.pi / 4.0
HALF_SECTOR_RAD = math.pi / 8.0
N_INPUTS_INDIVIDUAL = 7
N_INPUTS_COOPERATIVE = 9


@kernel(inline=True)
def sonar_input(range_cm):
    """1 at contact, falling to 0 at the range limit; 0 when nothing is in range."""
    if range_cm > SONAR_RANGE_CM:
        return 0.0
    return 1.0 - range_cm / SONAR_RANGE_CM


@kernel(inline=True)
def bearing_sector(own_x_m, own_y_m, heading_rad, target_x_m, target_y_m):
    """Target bearing relative to the heading as one of 8 sectors: 0 ahead, 2 right, 4 behind, 6 left."""
    dx = target_x_m - own_x_m
    dy = target_y_m - own_y_m
    rel = math.atan2(dx, dy) - heading_rad
    rel = rel - TWO_PI * math.floor((rel + math.pi) / TWO_PI)
    return int(math.floor((rel + HALF_SECTOR_RAD) / SECTOR_RAD)) % 8


@kernel(inline=True)
def encode_inputs(own_x_m, own_y_m, heading_rad, target_x_m, target_y_m, range_cm_left, range_cm_front,
                  range_cm_right, diagonal_m, cooperative, target_tagged, teammate_near, out):
    """Fill ``out`` (7 or 9 floats) from wire values: distance level, Gray-coded bearing sector
    (3 bits, most significant first), three sonar inputs, and in cooperative mode the target's
    tagged flag and the teammate-nearby flag."""
    dx = target_x_m - own_x_m
    dy = target_y_m - own_y_m
    d = math.sqrt(dx * dx + dy * dy)
    level = math.floor(d + 0.5) / diagonal_m
    out[0] = level if level < 1.0 else 1.0
    s = bearing_sector(own_x_m, own_y_m, heading_rad, target_x_m, target_y_m)
    g = s ^ (s >> 1)
    out[1] = float((g >> 2) & 1)
    out[2] = float((g >> 1) & 1)
    out[3] = float(g & 1)
    out[4] = sonar_input(range_cm_left)
    out[5] = sonar_input(range_cm_front)
    out[6] = sonar_input(range_cm_right)
    if cooperative:
        out[7] = 1.0 if target_tagged else 0.0
        out[8] = 1.0 if teammate_near else 0.0


@kernel(inline=True)
def teammate_nearby(i, x_wire_m, y_wire_m, flying):
    """True if some other flying MAV's wire position is within TEAMMATE_NEARBY_M of MAV i's."""
    for m in range(x_wire_m.shape[0]):
        if m != i and flying[m]:
            dx = x_wire_m[m] - x_wire_m[i]
            dy = y_wire_m[m] - y_wire_m[i]
            if math.sqrt(dx * dx + dy * dy) <= TEAMMATE_NEARBY_M:
                return True
    return False

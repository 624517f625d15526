"""The network's inputs, built only from wire values (``docs/MODEL.md``, "Network inputs").

Both the onboard autopilot (from decoded MAVLink and zenoh messages) and the batch evaluator
(from the world state after the wire round trip) call these functions, so the two see the same
bits. Nothing here imports the world model.
"""

import math

from maps.constants import SONAR_RANGE_CM, TEAMMATE_NEARBY_M
from maps.jit import kernel

TWO_PI = 2.0 * math.pi
SECTOR_RAD = math.pi / 4.0
HALF_SECTOR_RAD = math.pi / 8.0
TAN_PI_8 = math.tan(math.pi / 8.0)
HEADING_HINT_RAD = math.pi / 36000.0  # half a centidegree: the wire's heading rounding
BEARING_MARGIN = 2.0e-4  # relative; 0.92 * 2e-4 rad > HEADING_HINT_RAD (see bearing_sector)
N_INPUTS_INDIVIDUAL = 7
N_INPUTS_COOPERATIVE = 9


@kernel(inline=True)
def sonar_input(range_cm):
    """1 at contact, falling to 0 at the range limit; 0 when nothing is in range."""
    if range_cm > SONAR_RANGE_CM:
        return 0.0
    return 1.0 - range_cm / SONAR_RANGE_CM


@kernel(inline=True)
def bearing_sector_exact(dx_m, dy_m, heading_rad):
    """Target bearing (dx, dy = target - own) relative to the heading as one of 8 sectors: 0 ahead,
    2 right, 4 behind, 6 left. MODEL.md's formula, operation for operation."""
    rel = math.atan2(dx_m, dy_m) - heading_rad
    rel = rel - TWO_PI * math.floor((rel + math.pi) / TWO_PI)
    return int(math.floor((rel + HALF_SECTOR_RAD) / SECTOR_RAD)) % 8


@kernel(inline=True)
def bearing_sector(dx_m, dy_m, heading_rad, sin_hint, cos_hint):
    """``bearing_sector_exact(dx_m, dy_m, heading_rad)``, the same integer always, mostly without
    atan2 and its two divisions (in the batch world they took ~17 % of the time).

    (sin_hint, cos_hint) is the direction of some heading within HEADING_HINT_RAD of
    ``heading_rad``: the batch world passes the true heading's, of which ``heading_rad`` is the
    wire round trip (at most half a centidegree away); the autopilot passes the wire heading's.
    In that frame, with A = |forward| and B = |right| components of (dx, dy) and α = atan2(B, A),
    g1 = B - A·tan(π/8) = r·sin(α - π/8)/cos(π/8) and g3 = B·tan(π/8) - A = r·sin(α - 3π/8)/cos(π/8)
    (r = hypot(A, B) <= A + B). When |g1| and |g3| exceed BEARING_MARGIN·(A + B), α is farther
    than 0.92·BEARING_MARGIN = 1.85e-4 rad from both sector edges of its quadrant, more than
    the hint's error (8.8e-5 rad) plus every rounding of either path (< 1e-13 rad), so the
    comparisons name the sector the exact formula computes. Otherwise (about 1 call in 2,000,
    and a target at the own position) the exact formula runs. tests/test_inputs.py checks the
    two agree on millions of directions crowded at the edges."""
    fwd = dx_m * sin_hint + dy_m * cos_hint
    right = dx_m * cos_hint - dy_m * sin_hint
    a = abs(fwd)
    b = abs(right)
    tol = BEARING_MARGIN * (a + b)
    g1 = b - a * TAN_PI_8
    g3 = b * TAN_PI_8 - a
    if abs(g1) <= tol or abs(g3) <= tol:
        return bearing_sector_exact(dx_m, dy_m, heading_rad)
    if g1 < 0.0:
        return 0 if fwd > 0.0 else 4
    if g3 > 0.0:
        return 2 if right > 0.0 else 6
    if fwd > 0.0:
        return 1 if right > 0.0 else 7
    return 3 if right > 0.0 else 5


@kernel(inline=True)
def encode_inputs(
    own_x_m,
    own_y_m,
    heading_rad,
    sin_hint,
    cos_hint,
    target_x_m,
    target_y_m,
    range_cm_left,
    range_cm_front,
    range_cm_right,
    diagonal_m,
    cooperative,
    target_tagged,
    teammate_near,
    out,
):
    """Fill ``out`` (7 or 9 floats) from wire values: distance level, Gray-coded bearing sector
    (3 bits, most significant first), three sonar inputs, and in cooperative mode the target's
    tagged flag and the teammate-nearby flag. ``heading_rad`` is the wire heading; (sin_hint,
    cos_hint) the direction of a heading within HEADING_HINT_RAD of it (see ``bearing_sector``:
    a speed-up only, the inputs do not depend on it)."""
    dx = target_x_m - own_x_m
    dy = target_y_m - own_y_m
    d = math.sqrt(dx * dx + dy * dy)
    level = math.floor(d + 0.5) / diagonal_m
    out[0] = level if level < 1.0 else 1.0
    s = bearing_sector(dx, dy, heading_rad, sin_hint, cos_hint)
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

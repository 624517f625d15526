"""Sensor impairments: what a MAV's GPS, compass and sonars report for the true state (``docs/MODEL.md``,
"Sensor impairments").

One implementation, called by both sides of the wire: the batch evaluator in its sensing phase
and the SITL vehicle when it encodes its sensor messages, so the two report the same bits. Every
draw comes from the counter-based generator (``sitl.rng.uniform01``) keyed by (episode seed, step,
MAV, stream), the stream naming the sensor (``sitl.params.STREAM_*``): a reading depends on its key
only, never on what was drawn before or on which process draws it.

Every impairment is off at its default (``sitl.world_rules.WorldRules``: 0), and an impairment that is
off draws nothing and leaves the value untouched, so the default model keeps its bits.
"""

import math

import numpy as np

from maps.jit import kernel
from maps.wire import round_half_up
from sitl.params import (
    SONAR_NO_HIT_CM,
    SONAR_RANGE_CM,
    STREAM_COMPASS_A,
    STREAM_COMPASS_B,
    STREAM_GPS_A,
    STREAM_GPS_B,
    STREAM_SONAR_A,
    STREAM_SONAR_B,
    STREAM_SONAR_DROP,
)
from sitl.rng import uniform01

TWO_PI = 2.0 * math.pi


@kernel(inline=True)
def gaussian_pair(seed, step, mav, stream_a, stream_b):
    """Two independent standard normal draws (Box-Muller) from the uniforms of two streams.
    1 - u lies in (0, 1], so the logarithm is finite."""
    u1 = uniform01(seed, step, mav, stream_a)
    u2 = uniform01(seed, step, mav, stream_b)
    r = math.sqrt(-2.0 * math.log(1.0 - u1))
    a = TWO_PI * u2
    return r * math.cos(a), r * math.sin(a)


@kernel(inline=True)
def gps_fix_m(rules, seed, step, mav, x_m, y_m):
    """The position (m) MAV ``mav``'s GPS reports at state ``step`` for its true (x_m, y_m), before the
    wire's degE7 rounding: plus N(0, rules.gps_sigma_m) per axis (x from the pair's first draw, y from
    its second), then rounded to a multiple of rules.gps_quantum_m (half up). Both 0: unchanged."""
    sigma = rules.gps_sigma_m
    if sigma > 0.0:
        zx, zy = gaussian_pair(seed, step, mav, STREAM_GPS_A, STREAM_GPS_B)
        x_m = x_m + sigma * zx
        y_m = y_m + sigma * zy
    q = rules.gps_quantum_m
    if q > 0.0:
        x_m = q * round_half_up(x_m / q)
        y_m = q * round_half_up(y_m / q)
    return x_m, y_m


@kernel(inline=True)
def compass_heading_rad(rules, seed, step, mav, heading_rad):
    """The heading (rad, [0, 2π)) MAV ``mav``'s compass reports at state ``step`` for its true
    heading: plus N(0, rules.compass_sigma_rad), brought back into [0, 2π). 0: unchanged."""
    sigma = rules.compass_sigma_rad
    if sigma > 0.0:
        z, _ = gaussian_pair(seed, step, mav, STREAM_COMPASS_A, STREAM_COMPASS_B)
        h = heading_rad + sigma * z
        h = h - TWO_PI * math.floor(h / TWO_PI)
        if h >= TWO_PI:  # a tiny negative h rounds up to 2π
            h = 0.0
        return h
    return heading_rad


@kernel(inline=True)
def sonar_reading_cm(rules, seed, step, mav, sensor, range_cm):
    """The reading (whole cm, DISTANCE_SENSOR's unit) that sonar ``sensor`` (0 left, 1 front, 2 right)
    of MAV ``mav`` reports at state ``step`` for its true reading ``range_cm``. Range noise moves an
    echo (a reading <= SONAR_RANGE_CM) by N(0, rules.sonar_sigma_cm) rounded half up to whole cm,
    kept in [0, SONAR_RANGE_CM]: noise neither makes nor removes an echo. A dropout (probability
    rules.sonar_dropout_p) then reads as no echo, SONAR_NO_HIT_CM. Both 0: unchanged."""
    r = np.int64(range_cm)
    sigma = rules.sonar_sigma_cm
    if sigma > 0.0 and r <= SONAR_RANGE_CM:
        z, _ = gaussian_pair(seed, step, mav, STREAM_SONAR_A + sensor, STREAM_SONAR_B + sensor)
        r = r + np.int64(round_half_up(sigma * z))
        if r < 0:
            r = np.int64(0)
        elif r > SONAR_RANGE_CM:
            r = np.int64(SONAR_RANGE_CM)
    p = rules.sonar_dropout_p
    if p > 0.0 and uniform01(seed, step, mav, STREAM_SONAR_DROP + sensor) < p:
        r = np.int64(SONAR_NO_HIT_CM)
    return r


@kernel(inline=True)
def impaired(rules):
    """Whether any sensor impairment is on (the sensing phase's fast path skips them all when not)."""
    return (
        rules.gps_sigma_m > 0.0
        or rules.gps_quantum_m > 0.0
        or rules.compass_sigma_rad > 0.0
        or rules.sonar_sigma_cm > 0.0
        or rules.sonar_dropout_p > 0.0
    )

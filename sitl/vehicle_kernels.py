"""The vehicle's own world-model work of one step as two kernel calls: ``sense`` (phase 1 and the
telemetry's wire values of state k) and ``fly`` (phases 2-3 and the GPS fix of state k + 1).

Why two calls and not the world model's functions one by one: each call of a numba kernel from
Python types its arguments, and the world's records (``MapGrid``, ``EpisodeState``, ``WorldRules``:
NamedTuples of up to 20 fields) cost about 5-15 µs each to type, every call. The vehicle's step
made eleven such calls (the sonar, three sonar readings, two GPS fixes, the compass, the wire
conversions, the move), about 0.1 ms of a step. Here the same functions, unchanged, are called
from inside one kernel: numba inlines the ``inline=True`` ones and calls the others, on the same
values in the same order, without fast-math, so every result is the same to the bit
(``tests/test_swarm_parity.py`` flies the vehicles against the batch world).

Nothing here is a rule of its own: ``sitl.world``, ``sitl.sensors`` and ``maps.wire`` define them.
"""

from __future__ import annotations

from maps.jit import kernel
from maps.wire import heading_to_cdeg, metres_to_e7
from sitl.sensors import compass_heading_rad, gps_fix_m, sonar_reading_cm
from sitl.world import fly_own, sonar_ranges_cm


@kernel
def sense(grid, rules, seed, k, i, st, origin_lat_deg, origin_lon_deg, with_sonar):
    """What MAV ``i`` reports at state ``k``: (range_cm of sonars 0-2, lat_e7, lon_e7, hdg_cdeg),
    the sonar readings after the impairments (``sitl.sensors``), the GPS fix and the compass in
    wire units. Without ``with_sonar`` (a flight that has ended) the ranges read 3001, unsensed."""
    r0 = r1 = r2 = 3001
    if with_sonar:
        t0, t1, t2 = sonar_ranges_cm(grid, st, i, rules.beam_cos, rules.beam_sin)
        r0 = sonar_reading_cm(rules, seed, k, i, 0, t0)
        r1 = sonar_reading_cm(rules, seed, k, i, 1, t1)
        r2 = sonar_reading_cm(rules, seed, k, i, 2, t2)
    fx, fy = gps_fix_m(rules, seed, k, i, st.x_m[i], st.y_m[i])
    lat, lon = metres_to_e7(fx, fy, origin_lat_deg, origin_lon_deg)
    hdg = heading_to_cdeg(compass_heading_rad(rules, seed, k, i, st.heading_rad[i]))
    return r0, r1, r2, lat, lon, hdg


@kernel
def fly(grid, rules, seed, k, i, st, turn_rad, origin_lat_deg, origin_lon_deg):
    """Phases 2-3 of MAV ``i`` in step ``k`` (``sitl.world.fly_own``), then its GPS fix of state
    k + 1 in degE7, which the arbiter broadcasts to the teammates' autopilots: (lat_e7, lon_e7)."""
    fly_own(grid, k, i, st, turn_rad)
    fx, fy = gps_fix_m(rules, seed, k + 1, i, st.x_m[i], st.y_m[i])
    return metres_to_e7(fx, fy, origin_lat_deg, origin_lon_deg)

"""What the report measures of a batch of episodes, beyond the fitness terms: Table I's distance
readings, tests hit twice, where a failed evader ends, and what the sonars read at a counted tag.

Every function reads an ``EpisodeStats`` (``evolve/stats.py``; a trace of ``evolve.evaluator`` for
``hit_sensing_pct``) and returns plain floats, so ``evolve.study.summary`` can store them in
summary.json. ``OTHER_TARGETS`` are the targets a best team of an individual experiment is also
flown against on the same placements.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from evolve.study.stats import num

# Readings of Table I's two distance columns, which the paper does not define: per history
# column, (summary key, what it is). Each is in metres over the best team's fresh episodes; the
# report shows them side by side for experiment A, with our table's own reading first.
DISTANCE_READINGS: dict[str, tuple[tuple[str, str], ...]] = {
    "tag_distance_mean_m": (  # "Av. dist from target"
        (
            "closest_tag_tagged_tests_m",
            "the closest tag of each test with a tag, averaged (our table's reading)",
        ),
        ("alpha_all_tests_m", "fitness (1)'s alpha over all tests (the map diagonal where no MAV tagged)"),
        ("every_tag_m", "every tag of every MAV, averaged"),
        (
            "end_every_mav_m",
            "every MAV, from where its flight ended to the target's final position, averaged",
        ),
    ),
    "tag_distance_min_m": (  # "Min. dist from target"
        (
            "closest_tag_min_m",
            "the smallest closest tag of all episodes (our table's reading, there the "
            "smallest of the last generation's population)",
        ),
        (
            "team_min_closest_tag_m",
            "a team's smallest closest tag over one generation's tests, averaged over "
            "teams (here over the best team's blocks of tests; blocks without a tag "
            "left out)",
        ),
    ),
}


def distance_readings(stats: Any, tests: int) -> dict[str, float | None]:
    """Every reading of ``DISTANCE_READINGS`` for these episodes, blocks of ``tests`` being one
    team's evaluation (None where a reading has no episode: no tag at all)."""
    from evolve.fitness import episode_measures

    m = episode_measures(stats)  # alpha: the closest tag, or the map diagonal where nobody tagged
    tagged, alpha = m["tagged"], m["alpha"]
    td = np.asarray(stats.tag_distance_m, dtype=np.float64)  # [E, N], NaN where no tag
    did = np.isfinite(td)
    block_min = np.where(tagged, alpha, np.inf).reshape(-1, int(tests)).min(axis=1)
    block_min = block_min[np.isfinite(block_min)]
    return {
        "closest_tag_tagged_tests_m": num(alpha[tagged].mean()) if tagged.any() else None,
        "alpha_all_tests_m": num(alpha.mean()),
        "every_tag_m": num(td[did].mean()) if did.any() else None,
        "end_every_mav_m": num(np.asarray(stats.end_distance_m, dtype=np.float64).mean()),
        "closest_tag_min_m": num(alpha[tagged].min()) if tagged.any() else None,
        "team_min_closest_tag_m": num(block_min.mean()) if block_min.size else None,
    }


def two_hits_pct(stats: Any) -> float:
    """% of episodes in which two or more MAVs tagged within TAG_RADIUS_M. In cooperative mode a
    second counted tag while the target is tagged captures it (two in one step too), so such an
    episode that did not capture had its counted tags more than TAG_WINDOW_STEPS apart."""
    from sitl.params import TAG_RADIUS_M

    td = np.asarray(stats.tag_distance_m, dtype=np.float64)
    counted = np.isfinite(td) & (td <= TAG_RADIUS_M)
    return float(100.0 * np.mean(counted.sum(axis=1) >= 2))


# Target modes the best team of an individual (non-cooperative) experiment is also flown against,
# on the same fresh placements: label -> evader speed divisor (None: fixed).
OTHER_TARGETS: dict[str, float | None] = {
    "fixed": None,
    "evader /24": 24.0,
    "evader /12": 12.0,
    "evader /6": 6.0,
    "evader /3": 3.0,
    "evader /2": 2.0,
}
HIT_SENSING = ("front", "side", "none")
AT_WALL_M = 1.0  # m: an evader this near a building or the map edge is "at a wall"
EVADER_TARGETS = tuple(k for k, v in OTHER_TARGETS.items() if v is not None)
SLOW_EVADER = "evader /6"  # the slowest evader of Table I (A5), which the report's lines read


def failed_at_wall_pct(stats: Any, map_data: Any) -> float | None:
    """Of the episodes that did not capture, the % in which the target ended within AT_WALL_M of
    a building or the map edge (random placements keep TARGET_CLEARANCE_M from both, so only an
    evader can end there). None if every episode captured."""
    import shapely

    from maps.loader import buildings_union, map_rect
    from sitl.params import CAPTURED

    failed = np.asarray(stats.target_state) != CAPTURED
    if not failed.any():
        return None
    pts = shapely.points(np.asarray(stats.target_pos_m)[failed])
    d = np.minimum(
        shapely.distance(pts, buildings_union(map_data)), shapely.distance(pts, map_rect(map_data).exterior)
    )
    return float(100.0 * np.mean(d <= AT_WALL_M))


def hit_sensing_pct(stats: Any, trace: Any, sonar_beam_deg: float) -> dict[str, float] | None:
    """Of the counted tags (within TAG_RADIUS_M) of traced episodes, the % fired while the front
    sonar's reading was the target's disc, while a side sonar's was (and not the front's), and
    while no sonar's was: what the network had of the target at the tag step besides the distance
    and bearing inputs. None without a counted tag. A sonar "reads the target" when its range in
    cm equals the target disc's (ray or beam, ``sitl.geometry``)."""
    from maps.wire import range_to_cm
    from sitl.geometry import beam_disc_t, ray_disc_t
    from sitl.params import BODY_RADIUS_M, SONAR_OFFSETS_RAD, TAG, TAG_RADIUS_M
    from sitl.world import sonar_beam

    cb, sb = sonar_beam(sonar_beam_deg)
    counts = dict.fromkeys(HIT_SENSING, 0)
    td = np.asarray(stats.tag_distance_m)
    for e, i in zip(*np.nonzero((np.asarray(stats.end_reason) == TAG) & (td <= TAG_RADIUS_M)), strict=True):
        k = int(stats.end_step[e, i]) - 1  # the step whose decision fired the tag
        px, py = trace.pos_m[e, k, i]
        tx, ty = trace.target_m[e, k]
        reads = []
        for j, off in enumerate(SONAR_OFFSETS_RAD):
            h = float(trace.heading_rad[e, k, i]) + off
            dx, dy = math.sin(h), math.cos(h)
            t = (
                beam_disc_t(px, py, dx, dy, tx, ty, BODY_RADIUS_M, cb, sb)
                if sb > 0.0
                else ray_disc_t(px, py, dx, dy, tx, ty, BODY_RADIUS_M)
            )
            reads.append(int(range_to_cm(t)) == int(trace.ranges_cm[e, k, i, j]) and math.isfinite(t))
        counts["front" if reads[1] else "side" if reads[0] or reads[2] else "none"] += 1
    total = sum(counts.values())
    return {k: 100.0 * v / total for k, v in counts.items()} if total else None

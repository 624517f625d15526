"""The fast world model (``sitl.world.Episode`` with scripted steering, and the batch evaluator
with hand-built genomes) follows docs/MODEL.md rule by rule: who ends, at which step, and why.

Expected values are derived in the tests from the geometry (or, where a rule's boundary is
tested, constructed so that the quantity compared is exactly the constant); nothing is read
back from the code under test and then asserted equal to itself.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from shapely.geometry import LineString, Point, box

from evolve.evaluator import BatchEvaluator
from maps.loader import load_map
from maps.mapdata import MapData
from maps.wire import position_roundtrip_m
from sitl.geometry import build_grid
from sitl.params import (
    BUILDING,
    CAPTURED,
    COLLISION,
    EDGE,
    ENERGY,
    ENERGY_PER_STEP,
    ENERGY_START,
    EVADER_DETECT_M,
    FLYING,
    MAX_TURN_RAD,
    STEP_LENGTH_M,
    TAG,
    TAG_RADIUS_M,
    TAGGED,
    UNTAGGED,
)
from sitl.scenario import default_starts
from sitl.world import Episode
from tests.reference_world import uniform01 as ref_uniform01

L = STEP_LENGTH_M
NORTH, EAST, SOUTH, WEST = 0.0, math.pi / 2, math.pi, 3 * math.pi / 2
STEPS_OF_ENERGY = 2336  # MODEL.md: 5000 / 2.14 -> the last step flown is the 2336th


def make_map(w, h, buildings=(), enclosure=None, name="rules"):
    return MapData(
        name=name,
        path=None,
        width_m=float(w),
        height_m=float(h),
        origin_lat_deg=47.397742,
        origin_lon_deg=8.545594,
        buildings=tuple(buildings),
        enclosure=enclosure,
    )


def episode(m, starts, target=(1.0, 1.0), seed=0, **kw) -> Episode:
    return Episode(build_grid(m), seed, target, starts, **kw)


def fly(ep: Episode, turns=None, tags=None, max_steps=10_000) -> None:
    n = ep.x_m.shape[0]
    turns = [0.0] * n if turns is None else turns
    tags = [False] * n if tags is None else tags
    while not ep.over and ep.k < max_steps:
        ep.step(turns, tags)


def energy_after(steps: int) -> float:
    """Energy after ``steps`` payments, in the order the rule subtracts them."""
    e = ENERGY_START
    for _ in range(steps):
        e = e - ENERGY_PER_STEP
    return e


def straight_positions(x, y, heading, n):
    """Positions after 1..n straight steps, accumulated as the rule's x' = x + L sin(psi)."""
    s, c = math.sin(heading), math.cos(heading)
    out = []
    for _ in range(n):
        x, y = x + L * s, y + L * c
        out.append((x, y))
    return out


# --------------------------------------------------------------------------------------------
# Edge, building, energy
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "start",
    [
        (10.0, 30.0, EAST),
        (90.0, 30.0, WEST),
        (50.0, 5.0, NORTH),
        (50.0, 55.0, SOUTH),
        (20.0, 10.0, math.radians(30.0)),
        (80.0, 50.0, math.radians(200.0)),
    ],
)
def test_straight_off_the_map_ends_edge_at_the_predicted_step(start):
    w, h = 100.0, 60.0
    x0, y0, psi = start
    s, c = math.sin(psi), math.cos(psi)
    # geometry: distance along the heading to the map's boundary, first step beyond it
    run = min(
        ((w - x0) / s if s > 1e-12 else ((-x0) / s if s < -1e-12 else math.inf)),
        ((h - y0) / c if c > 1e-12 else ((-y0) / c if c < -1e-12 else math.inf)),
    )
    expected = math.floor(run / L) + 1
    assert abs(run / L - round(run / L)) > 0.05  # not a near tie between two steps
    ep = episode(make_map(w, h), [start])
    trail = []
    while not ep.over:
        ep.step([0.0], [False])
        trail.append((ep.x_m[0], ep.y_m[0]))
    assert ep.reason[0] == EDGE and ep.end_step[0] == expected == len(trail) == ep.k
    x, y = trail[-1]
    assert not (0.0 <= x <= w and 0.0 <= y <= h)
    assert all(0.0 <= px <= w and 0.0 <= py <= h for px, py in trail[:-1])
    assert ep.energy[0] == energy_after(expected)  # it paid for the fatal step


def test_landing_exactly_on_the_map_edge_is_not_off_it():
    # the map's width is where the MAV is after exactly 5 steps east: x' = W is inside
    ((x5, _),) = straight_positions(10.0, 30.0, EAST, 5)[-1:]
    ep = episode(make_map(x5, 60.0), [(10.0, 30.0, EAST)])
    fly(ep)
    assert ep.reason[0] == EDGE and ep.end_step[0] == 6


def test_into_a_building_ends_building():
    # wall at x = 50: 10 + 17 L = 48.08 < 50 <= 10 + 18 L = 50.32
    m = make_map(100, 60, [box(50, 20, 60, 40)])
    ep = episode(m, [(10.0, 30.0, EAST), (10.0, 15.0, EAST)])
    fly(ep)
    assert math.ceil((50.0 - 10.0) / L) == 18
    assert (ep.reason[0], ep.end_step[0]) == (BUILDING, 18)
    # the other MAV passes 5 m below the building and leaves the map: floor(90 / L) + 1 = 41
    assert (ep.reason[1], ep.end_step[1]) == (EDGE, 41)


def test_a_move_that_ends_on_a_wall_touches_it_and_counts():
    pos = straight_positions(10.0, 30.0, EAST, 6)
    x5 = pos[4][0]
    for wall_x, want in ((x5, (BUILDING, 5)), (math.nextafter(x5, math.inf), (BUILDING, 6))):
        ep = episode(make_map(100, 60, [box(wall_x, 20, wall_x + 10, 40)]), [(10.0, 30.0, EAST)])
        fly(ep)
        assert (ep.reason[0], ep.end_step[0]) == want


def test_edge_comes_before_building_in_the_same_step():
    # step 11 goes from 97.9 (< 98.5) to 100.14 (> 100): it crosses the building and leaves the map
    x0 = 97.9 - 10 * L
    pos = straight_positions(x0, 30.0, EAST, 11)
    b = box(98.5, 0, 100, 60)
    assert LineString([pos[9], pos[10]]).intersects(b.boundary) and pos[10][0] > 100.0
    ep = episode(make_map(100, 60, [b]), [(x0, 30.0, EAST)])
    fly(ep)
    assert (ep.reason[0], ep.end_step[0]) == (EDGE, 11)


def test_circling_forever_on_plain_ends_energy_at_2336():
    plain = load_map("plain")
    starts = [(100.0, 100.0, NORTH), (600.0, 100.0, EAST), (600.0, 650.0, SOUTH), (100.0, 650.0, WEST)]
    ep = Episode.for_map(plain, 3, target_xy=(355.0, 380.0), starts=starts)
    for _ in range(STEPS_OF_ENERGY - 1):
        ep.step([MAX_TURN_RAD] * 4, [False] * 4)
    assert ep.flying.all() and (ep.energy >= ENERGY_PER_STEP).all()  # 3.10 left: one more step
    ep.step([MAX_TURN_RAD] * 4, [False] * 4)
    assert ep.over and ep.k == STEPS_OF_ENERGY
    assert (ep.reason == ENERGY).all() and (ep.end_step == STEPS_OF_ENERGY).all()
    assert (ep.energy == energy_after(STEPS_OF_ENERGY)).all()
    assert abs(ep.energy[0] - 0.96) < 1e-9
    for i, (x, y, _) in enumerate(starts):  # they circled where they started
        assert math.hypot(ep.x_m[i] - x, ep.y_m[i] - y) < 15.0


# --------------------------------------------------------------------------------------------
# Teammate collisions
# --------------------------------------------------------------------------------------------
def test_head_on_teammates_both_collide_in_the_same_step():
    ep = episode(make_map(100, 60), [(10.0, 30.0, EAST), (90.0, 30.0, WEST)])
    # gap 80 - 2 L k; the first step that ends within 2 m: 80 - 2 L k <= 2 -> k = 18
    expected = math.ceil((80.0 - 2.0) / (2 * L))
    for _ in range(expected - 1):
        ep.step([0.0, 0.0], [False, False])
    assert ep.flying.all() and ep.x_m[1] - ep.x_m[0] > 2.0
    ep.step([0.0, 0.0], [False, False])
    assert list(ep.reason) == [COLLISION, COLLISION] and list(ep.end_step) == [expected, expected] == [18, 18]
    assert ep.over


def test_passing_2_5_m_apart_does_not_collide():
    ep = episode(make_map(100, 60), [(10.0, 30.0, EAST), (90.0, 32.5, WEST)])
    fly(ep)
    assert list(ep.reason) == [EDGE, EDGE]


@pytest.mark.parametrize("gap,collide", [(2.0, True), (math.nextafter(2.0, 3.0), False)])
def test_collision_distance_is_inclusive(gap, collide):
    # side by side flying north (sin 0 = 0: x never changes): relative motion exactly 0, closest
    # approach = the gap, exactly representable as (1 + gap) - 1 near 1..3
    assert (1.0 + gap) - 1.0 == gap
    ep = episode(make_map(100, 60), [(1.0, 10.0, NORTH), (1.0 + gap, 10.0, NORTH)])
    ep.step([0.0, 0.0], [False, False])
    assert list(ep.reason) == ([COLLISION, COLLISION] if collide else [FLYING, FLYING])


def test_all_pairs_are_tested_before_any_mav_is_removed():
    # A (east, y = 31.05) meets B (west, y = 30) and C (west, y = 32.1) in the same step; B and C
    # fly 2.1 m apart in parallel and never collide with each other. D is far away.
    starts = [(10.0, 31.05, EAST), (90.0, 30.0, WEST), (90.0, 32.1, WEST), (50.0, 5.0, EAST)]
    ep = episode(make_map(100, 60), starts)
    fly(ep, max_steps=18)
    assert list(ep.reason) == [COLLISION, COLLISION, COLLISION, FLYING]
    assert list(ep.end_step[:3]) == [18, 18, 18]


# --------------------------------------------------------------------------------------------
# Tags
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("offset,state", [(2.1, CAPTURED), (2.3, UNTAGGED)])
def test_tag_radius_individual(offset, state):
    # after one step north MAV 0 is at (50, 50 + L) = p'; the target sits `offset` beyond p'
    # (and L + offset > 2.2 beyond p: a capture proves the distance is taken from p')
    ep = episode(
        make_map(200, 200), [(50.0, 50.0, NORTH), (150.0, 50.0, NORTH)], target=(50.0, 50.0 + L + offset)
    )
    ep.step([0.0, 0.0], [True, False])
    assert ep.state == state and ep.over == (state == CAPTURED)
    assert (ep.reason[0], ep.end_step[0]) == (TAG, 1) and ep.reason[1] == FLYING
    assert ep.tag_distance_m[0] == pytest.approx(offset, abs=1e-9)
    assert math.isnan(ep.tag_distance_m[1])


def test_tag_radius_is_inclusive():
    # find a p' where (p' + 2.2) - p' is exactly 2.2, then the tag distance is exactly TAG_RADIUS_M
    y1 = next(
        v / 4
        for v in range(20, 800)
        if (v / 4 + TAG_RADIUS_M) - v / 4 == TAG_RADIUS_M and (v / 4 - L) + L == v / 4
    )
    ty = y1 + TAG_RADIUS_M
    for target_y, state in ((ty, CAPTURED), (math.nextafter(ty, math.inf), UNTAGGED)):
        ep = episode(
            make_map(200, 200), [(50.0, y1 - L, NORTH), (150.0, 50.0, NORTH)], target=(50.0, target_y)
        )
        ep.step([0.0, 0.0], [True, False])
        assert ep.state == state
        assert (ep.tag_distance_m[0] == TAG_RADIUS_M) == (state == CAPTURED)


def test_every_fired_tag_ends_the_flight_even_far_away():
    ep = episode(make_map(200, 200), [(50.0, 50.0, NORTH), (150.0, 50.0, NORTH)], target=(100.0, 150.0))
    ep.step([0.0, 0.0], [True, True])
    assert list(ep.reason) == [TAG, TAG] and ep.over and ep.state == UNTAGGED
    assert ep.tag_distance_m[0] == pytest.approx(math.hypot(50.0, 150.0 - (50.0 + L)))


def _coop(second_step: int, extra_flyer: bool = True) -> Episode:
    """MAV 0 tags at step 0, 1 m from the target; MAV 1 flies north along x = tx + 1 so that its
    p' in step ``second_step`` is 1 m from the target, and tags there."""
    tx, ty = 100.0, 100.0
    starts = [(tx - 1.0, ty - L, NORTH), (tx + 1.0, ty - (second_step + 1) * L, NORTH)]
    if extra_flyer:
        starts.append((20.0, 20.0, NORTH))
    ep = episode(make_map(200, 200), starts, target=(tx, ty), cooperative=True)
    n = len(starts)
    ep.step([0.0] * n, [True] + [False] * (n - 1))
    assert ep.state == TAGGED and ep.tagged_step == 0 and ep.tag_distance_m[0] == pytest.approx(1.0, abs=1e-9)
    return ep


def test_cooperative_second_tag_10_steps_after_the_first_captures():
    ep = _coop(10)
    for k in range(1, 10):
        ep.step([0.0] * 3, [False] * 3)
        assert ep.state == TAGGED, f"after step {k}"
    ep.step([0.0] * 3, [False, True, False])
    assert ep.k == 11 and ep.state == CAPTURED and ep.over
    assert (ep.reason[1], ep.end_step[1]) == (TAG, 11) and ep.tag_distance_m[1] <= TAG_RADIUS_M
    assert ep.reason[2] == FLYING and ep.end_step[2] == 11


def test_cooperative_second_tag_11_steps_after_the_first_is_a_new_first_tag():
    ep = _coop(11)
    for _ in range(1, 11):
        ep.step([0.0] * 3, [False] * 3)
    assert ep.k == 11 and ep.state == UNTAGGED  # the window closed at the end of step 10
    ep.step([0.0] * 3, [False, True, False])
    assert ep.tag_distance_m[1] <= TAG_RADIUS_M
    assert ep.state == TAGGED and ep.tagged_step == 11 and not ep.over


def test_cooperative_two_tags_in_one_step_capture():
    tx, ty = 100.0, 100.0
    # 2.1 m apart (no collision), each 1.05 m from the target after the step
    ep = episode(
        make_map(200, 200),
        [(tx - 1.05, ty - L, NORTH), (tx + 1.05, ty - L, NORTH), (20.0, 20.0, NORTH)],
        target=(tx, ty),
        cooperative=True,
    )
    ep.step([0.0] * 3, [True, True, False])
    assert ep.state == CAPTURED and ep.over and list(ep.reason[:2]) == [TAG, TAG]


# --------------------------------------------------------------------------------------------
# The evader
# --------------------------------------------------------------------------------------------
def test_evader_detects_at_rate_one_half_strictly_under_15_m():
    """One MAV whose p' after step 0 is 10 m (then exactly 15 m) south of the target, over 2000
    fixed seeds. Each seed's outcome must be the MODEL.md draw u(seed, 0, 0, STREAM_DETECT) < 0.5
    (computed with the oracle's separate generator); the rate over the seeds is 0.5 within
    +-0.05, 4.5 standard deviations of a fair coin (sd = sqrt(0.25 / 2000) = 0.011)."""
    grid = build_grid(make_map(200, 200))
    n = 2000
    fled = 0
    s = L / 3.0
    for seed in range(n):
        ep = Episode(grid, seed, (100.0, 100.0), [(100.0, 90.0 - L, NORTH)], evader_divisor=3.0)
        ep.step([0.0], [False])
        assert ep.y_m[0] == 90.0
        want = ref_uniform01(seed, 0, 0, 0) < 0.5
        assert (ep.fleeing_from == 0) == want, f"seed {seed}"
        if want:
            fled += 1
            # straight away from a pursuer due south: north by L / 3
            assert (ep.tx_m, ep.ty_m) == (100.0, 100.0 + s)
        else:
            assert (ep.tx_m, ep.ty_m) == (100.0, 100.0)
    assert abs(fled / n - 0.5) <= 0.05
    # exactly EVADER_DETECT_M away is not "closer than": no detection on any of the seeds that fled above
    for seed in [sd for sd in range(200) if ref_uniform01(sd, 0, 0, 0) < 0.5]:
        ep = Episode(grid, seed, (100.0, 100.0), [(100.0, 85.0 - L, NORTH)], evader_divisor=3.0)
        ep.step([0.0], [False])
        assert 100.0 - ep.y_m[0] == EVADER_DETECT_M
        assert ep.fleeing_from == -1 and (ep.tx_m, ep.ty_m) == (100.0, 100.0)


def test_evader_draws_in_mav_order_and_flees_the_first_success():
    grid = build_grid(make_map(200, 200))
    seen = set()
    for seed in range(64):
        ep = Episode(
            grid,
            seed,
            (100.0, 100.0),
            [(100.0, 90.0 - L, NORTH), (110.0 - L, 100.0, EAST)],
            evader_divisor=3.0,
        )
        ep.step([0.0, 0.0], [False, False])
        u0, u1 = ref_uniform01(seed, 0, 0, 0), ref_uniform01(seed, 0, 1, 0)
        want = 0 if u0 < 0.5 else (1 if u1 < 0.5 else -1)
        assert ep.fleeing_from == want, f"seed {seed}"
        seen.add(want)
    assert seen == {-1, 0, 1}


def _pocket_map(tx, ty):
    """A pocket open to the south around (tx, ty): roof 0.2 m above, walls 0.5 m either side,
    so all nine flee directions (within 90 degrees of north) are blocked for a step of L / 2."""
    return make_map(
        200,
        200,
        [
            box(tx - 5, ty + 0.2, tx + 5, ty + 3),
            box(tx - 5, ty - 5, tx - 0.5, ty + 0.2),
            box(tx + 0.5, ty - 5, tx + 5, ty + 0.2),
        ],
    )


def test_cornered_evader_stays_and_is_released_only_past_38_m():
    # MAV 0 flies due south along x = 100 from y = 90: p'_k = (100, y_k), y_k = y_{k-1} - L. The
    # cornered target never moves, so the release distance is exactly ty - y_k; ty is chosen so
    # that for some k it is exactly 38.0 (must not release) and the step after > 38 (releases).
    ys, y = [], 90.0
    for _ in range(30):
        y = y - L
        ys.append(y)
    k38 = next(k for k in range(12, 30) if (ys[k] + 38.0) - ys[k] == 38.0)
    tx, ty = 100.0, ys[k38] + 38.0
    assert ty - ys[0] < EVADER_DETECT_M  # detectable in step 0 (11.1 m)
    assert ty - 5.0 > 90.0  # the pocket's walls end above the MAV's start: it never touches them
    seed = next(sd for sd in range(100) if ref_uniform01(sd, 0, 0, 0) < 0.5)
    ep = Episode(build_grid(_pocket_map(tx, ty)), seed, (tx, ty), [(100.0, 90.0, SOUTH)], evader_divisor=2.0)
    ep.step([0.0], [False])
    assert ep.fleeing_from == 0 and (ep.tx_m, ep.ty_m) == (tx, ty)  # detected, nowhere to go
    distances = []
    while ep.fleeing_from == 0:
        ep.step([0.0], [False])
        assert (ep.x_m[0], ep.y_m[0]) == (100.0, ys[ep.k - 1])
        d = ty - ep.y_m[0]
        distances.append(d)
        assert (ep.tx_m, ep.ty_m) == (tx, ty)
        assert (ep.fleeing_from == 0) == (d <= 38.0), f"step {ep.k - 1}: {d} m"
    assert 38.0 in distances and distances[-1] > 38.0 and ep.reason[0] == FLYING


def test_evader_dodges_a_wall_by_the_first_free_direction():
    # wall 0.5 m north of the target; pursuer due south -> straight away is north (a = 0).
    # s = L / 2 = 1.12: 0 and +-22.5 and +-45 degrees hit the wall (s cos 45 = 0.79 > 0.5),
    # +67.5 is the first free one in MODEL.md's order.
    m = make_map(200, 200, [box(0, 100.5, 200, 120)])
    seed = next(sd for sd in range(100) if ref_uniform01(sd, 0, 0, 0) < 0.5)
    ep = episode(m, [(100.0, 90.0 - L, NORTH)], target=(100.0, 100.0), seed=seed, evader_divisor=2.0)
    ep.step([0.0], [False])
    assert ep.fleeing_from == 0
    s = L / 2.0
    a = math.radians(67.5)
    assert ep.tx_m == pytest.approx(100.0 + s * math.sin(a), abs=1e-12)
    assert ep.ty_m == pytest.approx(100.0 + s * math.cos(a), abs=1e-12)


def test_evader_clearance_keeps_it_off_walls_and_the_map_edge():
    """[world] evader_clearance_m = c: a flee step must end at least c from every building edge
    and the map edge. Wall 6 m north of the target, pursuer due south, s = L / 2 = 1.12: with
    c = 5 north and +-22.5 degrees end nearer than 5 m (6 - s cos 22.5 = 4.97), +45 degrees is
    the first that keeps 5 m (6 - s cos 45 = 5.21); with c = 0 it goes straight north. The same
    against the map's north edge (no building), and c = 4.9 lets the +22.5 degree step through."""
    seed = next(sd for sd in range(100) if ref_uniform01(sd, 0, 0, 0) < 0.5)
    s = L / 2.0
    for m in (make_map(200, 200, [box(0, 106.0, 200, 120)]), make_map(200, 106.0)):
        for clearance, deg in ((0.0, 0.0), (5.0, 45.0), (4.9, 22.5)):
            ep = episode(
                m,
                [(100.0, 90.0 - L, NORTH)],
                target=(100.0, 100.0),
                seed=seed,
                evader_divisor=2.0,
                evader_clearance_m=clearance,
            )
            ep.step([0.0], [False])
            assert ep.fleeing_from == 0
            a = math.radians(deg)
            assert (ep.tx_m, ep.ty_m) == pytest.approx(
                (100.0 + s * math.sin(a), 100.0 + s * math.cos(a)), abs=1e-12
            ), (m.width_m, m.height_m, clearance)
            assert 106.0 - ep.ty_m >= clearance
    # nowhere 5 m clear within 90 degrees of straight away: it stays (a wall 5.5 m north and
    # walls 5.5 m east and west of it)
    pocket = make_map(200, 200, [box(0, 105.5, 200, 120), box(0, 0, 94.5, 105.5), box(105.5, 0, 200, 105.5)])
    ep = episode(
        pocket,
        [(100.0, 90.0 - L, NORTH)],
        target=(100.0, 100.0),
        seed=seed,
        evader_divisor=2.0,
        evader_clearance_m=5.0,
    )
    ep.step([0.0], [False])
    assert ep.fleeing_from == 0 and (ep.tx_m, ep.ty_m) == (100.0, 100.0)
    for bad in (-0.1, 10.5):
        with pytest.raises(ValueError, match="evader clearance must be in"):
            episode(
                m, [(100.0, 90.0, NORTH)], target=(100.0, 100.0), evader_divisor=2.0, evader_clearance_m=bad
            )


def test_an_evader_faster_than_the_mavs_does_not_pass_through_a_thin_wall():
    # divisor 0.5: s = 4.48 m, longer than a MAV step. Wall y in [103, 103.5], 3 m above the
    # target's grid cell (its move list only reaches MOVE_REACH_M = 2.25 m past the cell).
    # North, +-22.5 degrees would end inside or beyond the wall; +45 degrees ends at 102.67.
    wall = box(50, 103.0, 200, 103.5)
    seed = next(sd for sd in range(100) if ref_uniform01(sd, 0, 0, 0) < 0.5)
    ep = episode(
        make_map(200, 200, [wall]),
        [(100.0, 90.0 - L, NORTH)],
        target=(100.0, 99.5),
        seed=seed,
        evader_divisor=0.5,
    )
    ep.step([0.0], [False])
    assert ep.fleeing_from == 0
    s, a = 2 * L, math.radians(45.0)
    assert (ep.tx_m, ep.ty_m) == pytest.approx((100.0 + s * math.sin(a), 99.5 + s * math.cos(a)), abs=1e-12)
    assert not LineString([(100.0, 99.5), (ep.tx_m, ep.ty_m)]).intersects(wall)


def test_evader_released_when_its_pursuer_flies_away_past_38_m():
    # MAV 0 flies north along x = 100 through the target: the target flees north ahead of it,
    # is overtaken, flees south, and is released at the first step its pursuer is > 38 m away.
    seed = 1
    ep = episode(
        make_map(200, 400), [(100.0, 100.0, NORTH)], target=(100.0, 150.0), seed=seed, evader_divisor=3.0
    )
    s = L / 3.0
    fled_steps = released_at = 0
    while not ep.over:
        before = (ep.tx_m, ep.ty_m, ep.fleeing_from)
        ep.step([0.0], [False])
        d = math.hypot(before[0] - ep.x_m[0], before[1] - ep.y_m[0])  # rules a, b: target at state k, p'
        moved = math.hypot(ep.tx_m - before[0], ep.ty_m - before[1])
        if before[2] == 0 and d > 38.0:
            assert ep.fleeing_from == -1 and moved == 0.0, f"step {ep.k - 1}: not released at {d} m"
            released_at = ep.k
        elif before[2] == 0:
            assert ep.fleeing_from == 0 and moved == pytest.approx(s, abs=1e-12), f"step {ep.k - 1}"
            fled_steps += 1
        elif ep.fleeing_from == 0:  # detected in this step
            assert d < EVADER_DETECT_M and moved == pytest.approx(s, abs=1e-12)
        else:
            assert moved == 0.0
    assert fled_steps > 10 and released_at > 0
    assert ep.reason[0] == EDGE


def test_evader_never_leaves_the_map_or_enters_a_building():
    """A scripted pursuer (pure pursuit plus a seeded jitter, no tags) chases an evader as fast
    as itself into a pocket of buildings against the map's corner, six episodes. Every target
    move stays in the map and its segment meets no building (shapely); the runs must include
    flees, dodges (a direction other than straight away) and blocked steps (it stays)."""
    buildings = [box(0, 0, 40, 20), box(0, 20, 20, 60), box(60, 50, 80, 120)]
    m = make_map(120, 120, buildings)
    rng = np.random.default_rng(7)
    stats = {"fled": 0, "dodged": 0, "blocked": 0}
    for seed in range(6):
        ep = episode(m, [(60.0, 30.0, WEST)], target=(25.0, 25.0), seed=seed, evader_divisor=1.0)
        while not ep.over:
            want = math.atan2(ep.tx_m - ep.x_m[0], ep.ty_m - ep.y_m[0])
            err = (want - ep.heading_rad[0] + math.pi) % (2 * math.pi) - math.pi
            turn = float(np.clip(err + rng.normal(0.0, 0.3), -MAX_TURN_RAD, MAX_TURN_RAD))
            t0 = (ep.tx_m, ep.ty_m)
            ep.step([turn], [False])
            t1 = (ep.tx_m, ep.ty_m)
            assert 0.0 <= t1[0] <= m.width_m and 0.0 <= t1[1] <= m.height_m
            assert not any(b.contains(Point(t1)) for b in buildings)
            if t1 != t0:
                seg = LineString([t0, t1])
                assert not any(seg.intersects(b) for b in buildings), f"seed {seed} step {ep.k - 1}"
                away = math.atan2(t0[0] - ep.x_m[0], t0[1] - ep.y_m[0])
                went = math.atan2(t1[0] - t0[0], t1[1] - t0[1])
                stats["fled"] += 1
                stats["dodged"] += abs((went - away + math.pi) % (2 * math.pi) - math.pi) > 0.1
            elif ep.fleeing_from == 0:
                stats["blocked"] += 1
    assert stats["fled"] >= 50 and stats["dodged"] >= 10 and stats["blocked"] >= 3, stats


# --------------------------------------------------------------------------------------------
# Through the batch evaluator, with hand-built genomes
# --------------------------------------------------------------------------------------------
def _genome(n_in=7, n_hidden=15, turn_bias=0.0, tag_bias=-1e9):
    g = np.zeros(n_hidden * (n_in + 1) + 2 * (n_hidden + 1))
    o0 = n_hidden * (n_in + 1)
    g[o0] = turn_bias
    g[o0 + n_hidden + 1] = tag_bias
    return g


def test_evaluator_circling_genome_never_tags_and_every_mav_ends_energy_at_2336():
    plain = load_map("plain")
    starts = np.array([(100.0, 100.0, 0.0), (600.0, 100.0, 1.0), (600.0, 650.0, 2.0), (100.0, 650.0, 3.0)])
    for coop in (False, True):
        ev = BatchEvaluator(plain, cooperative=coop, starts=starts)
        n_in, n_h = (9, 18) if coop else (7, 15)
        stats, _ = ev.evaluate(_genome(n_in, n_h, turn_bias=1e9)[None], [0, 1, 2])
        assert (stats.end_reason == ENERGY).all() and (stats.end_step == STEPS_OF_ENERGY).all()
        assert (stats.steps == STEPS_OF_ENERGY).all() and (stats.target_state == UNTAGGED).all()
        assert (stats.energy_left == energy_after(STEPS_OF_ENERGY)).all()
        assert np.isnan(stats.tag_distance_m).all()
        assert (np.hypot(*(stats.end_pos_m - starts[None, :, :2]).transpose(2, 0, 1)) < 15.0).all()


def test_evaluator_straight_genome_on_plain_all_four_collide_at_the_centre():
    plain = load_map("plain")
    starts = default_starts(plain)
    # every MAV flies straight at the centre; opposite MAVs meet head-on: the first step that
    # ends with their gap 2 (r - k L) <= 2 m, r the (equal) distance of each start to the centre
    r = math.hypot(plain.width_m / 2 - starts[0, 0], plain.height_m / 2 - starts[0, 1])
    assert all(
        math.hypot(plain.width_m / 2 - x, plain.height_m / 2 - y) == pytest.approx(r) for x, y, _ in starts
    )
    expected = math.ceil((r - 1.0) / L)
    assert abs((r - 1.0) / L - round((r - 1.0) / L)) > 0.05
    stats, _ = BatchEvaluator(plain).evaluate(_genome()[None], [0, 1])
    assert (stats.end_reason == COLLISION).all() and (stats.end_step == expected).all() and expected == 226


def test_evaluator_tag_always_genome_ends_every_mav_tag_at_step_1():
    downtown = load_map("downtown")
    ev = BatchEvaluator(downtown)
    starts = default_starts(downtown)
    stats, _ = ev.evaluate(_genome(tag_bias=1e9)[None], [4])
    tx, ty = ev.target_for_seed(4)
    assert (stats.end_reason == TAG).all() and (stats.end_step == 1).all() and stats.steps[0] == 1
    for i, (x, y, h) in enumerate(starts):
        assert stats.tag_distance_m[0, i] == pytest.approx(
            math.hypot(tx - (x + L * math.sin(h)), ty - (y + L * math.cos(h))), abs=1e-9
        )


def _tag_when_close(plain) -> tuple[np.ndarray, np.ndarray]:
    """(genome, target): output 1 high when round_half_up(wire distance) <= 3 m (hidden 0 = a
    threshold on input 1), the target 60 m straight ahead of MAV 0's start."""
    diag = math.hypot(plain.width_m, plain.height_m)
    x, y, h = default_starts(plain)[0]
    target = np.array([[x + 60.0 * math.sin(h), y + 60.0 * math.cos(h)]])
    g = _genome(tag_bias=-500.0)
    g[0], g[1] = 1e4 * 3.5 / diag, -1e4
    g[15 * 8 + 16 + 1] = 1000.0
    return g, target


def test_evaluator_tag_when_close_genome_captures_a_target_ahead():
    """Output 1 fires when round_half_up(wire distance) <= 3 m (hidden 0 = a threshold on input 1).
    With the target 60 m straight ahead of MAV 0, the state distances are 60 - k L: the first
    below 3.5 m is k = 26 (1.76 m), so the tag is in step 26 (end_step 27), 0.48 m from the target."""
    plain = load_map("plain")
    g, target = _tag_when_close(plain)
    ks = [k for k in range(40) if 60.0 - k * L < 3.5]
    assert ks[0] == 26 and 60.0 - 25 * L > 3.5 + 0.4
    # the wire round trip moves positions by < 1.2 cm, far from the 3.5 m level edge
    xw, yw = position_roundtrip_m(
        float(target[0, 0]), float(target[0, 1]), plain.origin_lat_deg, plain.origin_lon_deg
    )
    assert math.hypot(xw - target[0, 0], yw - target[0, 1]) < 0.012
    stats, _ = BatchEvaluator(plain).evaluate(g[None], [0], targets=target)
    assert stats.target_state[0] == CAPTURED and stats.steps[0] == 27
    assert (stats.end_reason[0, 0], stats.end_step[0, 0]) == (TAG, 27)
    assert stats.tag_distance_m[0, 0] == pytest.approx(abs(60.0 - 27 * L), abs=1e-6)
    assert (stats.end_reason[0, 1:] == FLYING).all() and (stats.end_step[0, 1:] == 27).all()


def test_rising_tag_trigger_fires_only_when_the_output_turns_high():
    """network.tag_trigger = "rising": an output high from the start never fires (the MAVs fly
    on, here straight into each other at the centre, as with the tag off); the tag-when-close
    genome, whose output turns high at step 26, captures exactly as with the level trigger."""
    plain = load_map("plain")
    level, rising = BatchEvaluator(plain), BatchEvaluator(plain, tag_trigger="rising")
    always = _genome(tag_bias=1e9)[None]
    s_level, _ = level.evaluate(always, [0])
    s_rising, _ = rising.evaluate(always, [0])
    s_off, _ = level.evaluate(_genome()[None], [0])
    assert (s_level.end_reason == TAG).all() and (s_level.end_step == 1).all()
    assert (s_rising.end_reason == COLLISION).all() and np.isnan(s_rising.tag_distance_m).all()
    assert (s_rising.end_step == s_off.end_step).all() and s_rising.steps[0] == s_off.steps[0] == 226
    g, target = _tag_when_close(plain)
    a, _ = level.evaluate(g[None], [0], targets=target)
    b, _ = rising.evaluate(g[None], [0], targets=target)
    assert b.target_state[0] == CAPTURED and (b.end_reason[0, 0], b.end_step[0, 0]) == (TAG, 27)
    for f in ("end_reason", "end_step", "end_pos_m", "energy_left", "tag_distance_m", "steps"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
    with pytest.raises(ValueError, match="tag_trigger"):
        BatchEvaluator(plain, tag_trigger="edge")


# ---------------------------------------------------------------- sonar beam (world.sonar_beam_deg)
def test_sonar_beam_perceives_discs_off_the_axis_and_leaves_walls_to_the_axis():
    """A MAV at (50, 50) heading north; the target 10 m away at 10 degrees off the front axis
    (1.74 m off the line, so the ray misses its 1 m disc). A 30-degree beam (half 15) reads the
    disc's nearest point, 9 m; at 20 degrees off the centre is outside the beam but the disc still
    reaches into it (its angular radius is 5.7 degrees), read along the beam's edge ray; at 25
    degrees nothing. A wall ahead reads the same with or without a beam."""
    m = make_map(200, 200, buildings=[box(0, 80, 200, 90)])
    grid = build_grid(m)

    def front_cm(off_deg, beam):
        a = math.radians(off_deg)
        ep = Episode(
            grid,
            0,
            (50 + 10 * math.sin(a), 50 + 10 * math.cos(a)),
            [(50.0, 50.0, NORTH)],
            sonar_beam_deg=beam,
        )
        return int(ep.sonar_cm(0)[1])

    assert front_cm(0, 0.0) == 900 and front_cm(0, 30.0) == 900
    assert front_cm(10, 0.0) == 3000  # the wall, 30 m ahead: the ray passes the disc
    assert front_cm(10, 30.0) == 900
    edge = front_cm(20, 30.0)
    assert 900 < edge < 1000  # along the edge ray at 15 degrees, a little beyond the nearest point
    half = math.radians(15.0)
    mx, my = 10 * math.sin(math.radians(20)), 10 * math.cos(math.radians(20))
    ex, ey = math.sin(half), math.cos(half)  # the edge ray toward the disc (clockwise of north)
    b = mx * ex + my * ey
    assert edge == round((b - math.sqrt(b * b - (mx * mx + my * my - 1.0))) * 100)
    assert front_cm(25, 30.0) == 3000 and front_cm(-25, 30.0) == 3000
    assert front_cm(-10, 30.0) == 900  # the other side alike
    with pytest.raises(ValueError, match="sonar beam"):
        Episode(grid, 0, (1.0, 1.0), [(50.0, 50.0, NORTH)], sonar_beam_deg=91.0)


def test_sonar_beam_reaches_the_batch_world_and_only_adds_disc_readings():
    """A team whose network ignores its inputs (circles, never tags) flies the same with and
    without a 45-degree beam, so the readings compare step by step: with the beam no reading is
    farther (it perceives a superset of each disc), some are nearer (teammates and the target seen
    off the axis), and a MAV far from every disc reads exactly what the rays read (walls alike)."""
    dt = load_map("downtown")
    lay = BatchEvaluator(dt).layout
    g = np.zeros(lay.genome_length)
    g[lay.n_hidden * (lay.n_in + 1)] = 0.3  # output 0's bias: a steady turn of 4.6 deg a step
    g[lay.n_hidden * (lay.n_in + 1) + lay.n_hidden + 1] = -5.0  # output 1's bias: never tag
    starts = np.array(
        [(300.0, 420.0, NORTH), (318.0, 420.0, NORTH), (309.0, 432.0, EAST), (560.0, 650.0, NORTH)]
    )
    tgt = np.array([(306.0, 426.0)])
    sr, tr = BatchEvaluator(dt, starts=starts).evaluate(g[None], [0], targets=tgt, trace_episodes=[0])
    sb, tb = BatchEvaluator(dt, starts=starts, sonar_beam_deg=45.0).evaluate(
        g[None], [0], targets=tgt, trace_episodes=[0]
    )
    assert sr.steps[0] == sb.steps[0] and (tr.pos_m == tb.pos_m).all()
    k = int(sr.steps[0])
    flying = tr.reason[0, :k] == FLYING
    ray_cm, beam_cm = tr.ranges_cm[0, :k][flying], tb.ranges_cm[0, :k][flying]
    assert (beam_cm <= ray_cm).all()
    assert (beam_cm < ray_cm).sum() >= 10
    far = np.hypot(*(tr.pos_m[0, :k, 3] - tr.pos_m[0, :k, 0]).T).min()
    assert far > 100.0
    assert (tr.ranges_cm[0, :k, 3] == tb.ranges_cm[0, :k, 3]).all()

"""Tests of the plain-Python oracle (tests/reference_world.py) against docs/MODEL.md, on hand-built
maps with scripted turns and tags. Expected values are derived here from the geometry, not read
back from the oracle."""

import json
import math
import random

import pytest
from shapely.geometry import LineString, Point, box

from maps.mapdata import MapData
from sitl.params import (
    ENERGY_PER_STEP,
    ENERGY_START,
    MAX_TURN_RAD,
    STEP_LENGTH_M,
    TARGET_CLEARANCE_M,
)
from tests.reference_world import (
    RefEpisode,
    forward,
    genome_length,
    heading_cdeg,
    heading_wire,
    position_wire,
    range_cm,
    steering_wire,
    uniform01,
)

L = STEP_LENGTH_M
EAST = math.pi / 2
WEST = 3 * math.pi / 2
H = math.sqrt(0.5)


def make_map(w, h, buildings=(), enclosure=None, name="test"):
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


def fly(ep, turns=None, tags=None, max_steps=10_000):
    """Step with constant turns (rad) and no tags until done."""
    n = len(ep.mavs)
    turns = [0.0] * n if turns is None else turns
    tags = [False] * n if tags is None else tags
    while not ep.done and ep.k < max_steps:
        ep.step(turns, tags)


def detect_seed(step=0, mav=0, want=True):
    """A seed whose evader-detection draw at (step, mav) succeeds (want=True) or fails."""
    for s in range(1000):
        if (uniform01(s, step, mav, 0) < 0.5) == want:
            return s
    raise AssertionError


# --------------------------------------------------------------------------------------------
# RNG and wire units
# --------------------------------------------------------------------------------------------
def test_rng_known_values():
    assert uniform01(0, 0, 0, 0) == 0.5919111072891152
    assert uniform01(2**63 + 5, 3, 1, 0) == 0.21567478762657688
    # keys are taken modulo 2**64
    assert uniform01(2**64 + 7, 2**64 + 1, 2, 1) == uniform01(7, 1, 2, 1)
    us = [uniform01(1, k, 0, 0) for k in range(2000)]
    assert all(0.0 <= u < 1.0 for u in us)
    assert abs(sum(us) / len(us) - 0.5) < 0.03


def test_wire_round_trips():
    for x, y in [(0.0, 0.0), (123.456, 654.321), (709.99, 759.99)]:
        xw, yw = position_wire(x, y, 47.397742, 8.545594)
        assert abs(xw - x) < 0.012 and abs(yw - y) < 0.012
    assert heading_cdeg(0.0) == 0
    assert heading_cdeg(2 * math.pi - 1e-9) == 0  # rounds up to 36000 -> 0
    assert heading_cdeg(-0.1) == 36000 + math.floor(-0.1 * 180 / math.pi * 100 + 0.5)
    assert abs(heading_wire(EAST) - EAST) < 1e-12
    assert range_cm(None) == 3001 and range_cm(10.0) == 1000 and range_cm(29.996) == 3000
    assert steering_wire(0.0) == 0.0
    assert steering_wire(1.0) == MAX_TURN_RAD and steering_wire(-1.0) == -MAX_TURN_RAD
    t = steering_wire(0.1)
    assert t != 0.1 and abs(t - 0.1) < 1e-7  # float32 on the wire


# --------------------------------------------------------------------------------------------
# Motion and deaths
# --------------------------------------------------------------------------------------------
def test_edge_at_predicted_step():
    W, x0 = 100.0, 10.0
    ep = RefEpisode(make_map(W, 60), 0, target_xy=(50.0, 5.0), starts=[(x0, 30.0, EAST)])
    fly(ep)
    expected = math.floor((W - x0) / L) + 1  # first n with x0 + n L > W
    assert x0 + (expected - 1) * L < W - 0.1 and x0 + expected * L > W + 0.1  # not a near tie
    m = ep.outcome()["mavs"][0]
    assert m["end_reason"] == "edge" and m["end_step"] == expected == ep.k == 41
    assert m["end_position_m"][0] == pytest.approx(x0 + expected * L)
    assert m["energy_left"] == pytest.approx(ENERGY_START - expected * ENERGY_PER_STEP)


def test_building_at_predicted_step():
    x0, bx = 10.0, 50.0
    ep = RefEpisode(
        make_map(100, 60, [box(bx, 20, 60, 40)]), 0, target_xy=(50.0, 5.0), starts=[(x0, 30.0, EAST)]
    )
    fly(ep)
    expected = math.ceil((bx - x0) / L)  # first n with x0 + n L >= bx
    m = ep.mavs[0]
    assert m.end_reason == "building" and m.end_step == expected == 18


def test_head_on_collision_same_step():
    gap = 80.0
    ep = RefEpisode(
        make_map(100, 60), 0, target_xy=(50.0, 5.0), starts=[(10.0, 30.0, EAST), (10.0 + gap, 30.0, WEST)]
    )
    fly(ep)
    expected = math.ceil((gap - 2.0) / (2 * L))  # first step ending within 2 m
    assert [m.end_reason for m in ep.mavs] == ["collision", "collision"]
    assert ep.mavs[0].end_step == ep.mavs[1].end_step == expected == 18
    assert ep.done


def test_passing_at_2_5_m_does_not_collide():
    ep = RefEpisode(
        make_map(100, 60), 0, target_xy=(50.0, 5.0), starts=[(10.0, 30.0, EAST), (90.0, 32.5, WEST)]
    )
    fly(ep)
    assert [m.end_reason for m in ep.mavs] == ["edge", "edge"]


def test_circling_runs_out_of_energy_at_2336():
    ep = RefEpisode(make_map(300, 300), 0, target_xy=(20.0, 20.0), starts=[(150.0, 150.0, 0.0)])
    fly(ep, turns=[MAX_TURN_RAD])
    m = ep.outcome()["mavs"][0]
    assert m["end_reason"] == "energy" and m["end_step"] == 2336 and ep.k == 2336
    assert m["energy_left"] == pytest.approx(0.96, abs=1e-6)
    assert 0.0 <= ep.mavs[0].heading < 2 * math.pi
    assert abs(ep.mavs[0].x - 150.0) < 15 and abs(ep.mavs[0].y - 150.0) < 15


def test_step_ignores_dead_mavs_and_refuses_after_done():
    ep = RefEpisode(
        make_map(100, 60),
        0,
        target_xy=(50.0, 5.0),
        starts=[(98.0, 30.0, EAST), (10.0, 30.0, EAST)],
        record=True,
    )
    ep.step([0.0, 0.0], [False, False])
    assert ep.mavs[0].end_reason == "edge" and ep.mavs[1].flying
    before = (ep.mavs[0].x, ep.mavs[0].y, ep.mavs[0].energy)
    ep.step([1.0, 0.0], [True, False])
    assert (ep.mavs[0].x, ep.mavs[0].y, ep.mavs[0].energy) == before
    assert ep.mavs[0].end_reason == "edge" and ep.mavs[0].end_step == 1
    assert len(ep.trace) == 2 and ep.trace[1]["mavs"][0][3] is False
    assert ep.trace[-1] == ep.snapshot() and ep.snapshot()["k"] == 2
    fly(ep)
    with pytest.raises(RuntimeError):
        ep.step([0.0, 0.0], [False, False])


# --------------------------------------------------------------------------------------------
# Tags
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("offset,state", [(2.1, "captured"), (2.3, "untagged")])
def test_individual_tag_radius(offset, state):
    # after one step north the MAV is at (50, 50 + L); the target sits `offset` beyond it
    ep = RefEpisode(make_map(200, 200), 0, target_xy=(50.0, 50.0 + L + offset), starts=[(50.0, 50.0, 0.0)])
    ep.step([0.0], [True])
    out = ep.outcome()
    assert ep.done and out["steps"] == 1
    assert out["target"]["state"] == state
    m = out["mavs"][0]
    assert m["end_reason"] == "tag" and m["end_step"] == 1
    assert m["tag_distance_m"] == pytest.approx(offset, abs=1e-9)


def test_tag_distance_uses_target_before_it_moves():
    # an evader fleeing in the same step: the tag is measured to its position at state k
    seed = detect_seed()
    ep = RefEpisode(
        make_map(200, 200),
        seed,
        evader_divisor=1.0,
        target_xy=(50.0, 50.0 + L + 2.0),
        starts=[(50.0, 50.0, 0.0), (150.0, 150.0, 0.0)],
    )
    ep.step([0.0, 0.0], [True, False])
    assert ep.target_state == "captured"
    assert ep.mavs[0].tag_distance == pytest.approx(2.0, abs=1e-9)
    assert (ep.target_x, ep.target_y) == (50.0, 50.0 + L + 2.0)  # captured: it does not move


def _coop_episode(second_delay):
    """MAV 0 tags at step 0 (1 m from the target); MAV 1, flying east along y = 101, reaches
    the target's x at step `second_delay` and tags there."""
    tx, ty = 100.0, 100.0
    starts = [(tx, ty - L - 1.0, 0.0), (tx - (second_delay + 1) * L, ty + 1.0, EAST)]
    ep = RefEpisode(make_map(200, 200), 0, cooperative=True, target_xy=(tx, ty), starts=starts, record=True)
    ep.step([0.0, 0.0], [True, False])
    assert ep.target_state == "tagged" and ep.tagged_step == 0
    while ep.k < second_delay:
        ep.step([0.0, 0.0], [False, False])
    ep.step([0.0, 0.0], [False, True])
    assert ep.mavs[1].end_reason == "tag" and ep.mavs[1].end_step == second_delay + 1
    assert ep.mavs[1].tag_distance == pytest.approx(1.0, abs=1e-6)
    return ep


def test_cooperative_second_tag_after_10_steps_captures():
    ep = _coop_episode(10)
    assert ep.target_state == "captured" and ep.done and ep.k == 11
    assert [t["target"][2] for t in ep.trace] == ["tagged"] * 10 + ["captured"]


def test_cooperative_second_tag_after_11_steps_is_a_new_first_tag():
    ep = _coop_episode(11)
    states = [t["target"][2] for t in ep.trace]
    # tagged at step 0; after step 10 (k - tagged_step = 10) it is untagged again
    assert states == ["tagged"] * 10 + ["untagged", "tagged"]
    assert ep.target_state == "tagged" and ep.tagged_step == 11
    assert ep.done  # no MAV flying


def test_cooperative_two_tags_in_one_step_capture():
    tx, ty = 100.0, 100.0
    # 2 m either side of the target after the step: 4 m apart, so no collision
    starts = [(tx, ty - L - 2.0, 0.0), (tx, ty + L + 2.0, math.pi)]
    ep = RefEpisode(make_map(200, 200), 0, cooperative=True, target_xy=(tx, ty), starts=starts)
    ep.step([0.0, 0.0], [True, True])
    assert [m.end_reason for m in ep.mavs] == ["tag", "tag"]
    assert ep.target_state == "captured"


def test_tag_outside_radius_still_ends_flight():
    ep = RefEpisode(
        make_map(200, 200),
        0,
        cooperative=True,
        target_xy=(100.0, 100.0),
        starts=[(50.0, 50.0, 0.0), (150.0, 50.0, 0.0)],
    )
    ep.step([0.0, 0.0], [True, False])
    assert ep.target_state == "untagged" and ep.mavs[0].end_reason == "tag" and not ep.done


# --------------------------------------------------------------------------------------------
# The evader
# --------------------------------------------------------------------------------------------
def _circling_episode(seed, divisor):
    # circle of radius ~6.45 m centred at ~(201.45, 200): always within 8 m of the target
    return RefEpisode(
        make_map(400, 400),
        seed,
        evader_divisor=divisor,
        target_xy=(200.0, 200.0),
        starts=[(195.0, 200.0, 0.0)],
        record=True,
    )


def test_evader_detection_rate_is_one_half():
    detections = draws = 0
    for seed in range(300):
        ep = _circling_episode(seed, 3.0)
        while ep.fleeing_from is None:
            tx, ty = ep.target_x, ep.target_y
            ep.step([MAX_TURN_RAD], [False])
            m = ep.mavs[0]
            assert math.sqrt((m.x - tx) ** 2 + (m.y - ty) ** 2) < 15.0
            draws += 1
        detections += 1
        # the rule itself: detected at the first step whose draw is < 0.5
        first = next(k for k in range(1000) if uniform01(seed, k, 0, 0) < 0.5)
        assert ep.k == first + 1 and ep.fleeing_from == 0
    rate = detections / draws
    # draws per detection ~ geometric(0.5): mean 2, variance 2; 300 episodes -> sd of rate ~0.02
    assert abs(rate - 0.5) < 0.08, rate


def test_evader_flees_then_stops_beyond_38_m():
    divisor = 2.0
    s = L / divisor
    ep = _circling_episode(detect_seed(), divisor)
    for _ in range(200):
        ep.step([MAX_TURN_RAD], [False])
    tr = ep.trace
    assert tr[0]["target"][3] == 0  # detected in step 0
    prev = (200.0, 200.0)
    released = None
    for k, t in enumerate(tr):
        tx, ty, _, fleeing = t["target"]
        mx, my = t["mavs"][0][:2]
        d_before = math.sqrt((prev[0] - mx) ** 2 + (prev[1] - my) ** 2)
        moved = math.sqrt((tx - prev[0]) ** 2 + (ty - prev[1]) ** 2)
        if released is None:
            if fleeing is None:
                released = k
                assert d_before > 38.0 and (tx, ty) == prev
            else:
                assert moved == pytest.approx(s, abs=1e-9)
                assert k == 0 or d_before <= 38.0
        else:
            assert fleeing is None and (tx, ty) == prev  # far away: never detected again
        prev = (tx, ty)
    assert released is not None and 20 < released < 100


def test_evader_pinned_in_a_corner_stays():
    seed = detect_seed()
    ep = RefEpisode(
        make_map(100, 100),
        seed,
        evader_divisor=1.0,
        target_xy=(0.5, 0.5),
        starts=[(5.0, 5.0, 5 * math.pi / 4)],
    )
    ep.step([0.0], [False])
    assert ep.fleeing_from == 0 and (ep.target_x, ep.target_y) == (0.5, 0.5)


def test_evader_dodges_a_wall_in_the_documented_order():
    seed = detect_seed()
    ep = RefEpisode(
        make_map(300, 200, [box(100, 0, 110, 200)]),
        seed,
        evader_divisor=1.0,
        target_xy=(99.0, 100.0),
        starts=[(90.0, 100.0, EAST)],
    )
    ep.step([0.0], [False])
    # straight away is east (into the wall); +22.5, -22.5, +45, -45 also cross x = 100;
    # +67.5 (compass 157.5 deg) is the first that stays west of the wall
    a = math.atan2(99.0 - ep.mavs[0].x, 100.0 - ep.mavs[0].y)
    th = a + 67.5 * math.pi / 180.0
    assert ep.fleeing_from == 0
    assert (ep.target_x, ep.target_y) == (99.0 + L * math.sin(th), 100.0 + L * math.cos(th))
    assert ep.target_x < 100.0


def _pursue(ep):
    turns = []
    for m in ep.mavs:
        want = math.atan2(ep.target_x - m.x, ep.target_y - m.y)
        err = (want - m.heading + math.pi) % (2 * math.pi) - math.pi
        turns.append(max(-MAX_TURN_RAD, min(MAX_TURN_RAD, err)))
    return turns


def test_evader_never_enters_a_building_or_leaves_the_map():
    buildings = [box(30, 30, 50, 50), box(70, 20, 80, 90), box(20, 70, 60, 80), box(0, 100, 10, 120)]
    mp = make_map(120, 120, buildings)
    fled = dodged = 0
    for seed in range(12):
        ep = RefEpisode(mp, seed, evader_divisor=1.0)
        while not ep.done and ep.k < 600:
            tx, ty, fleeing_before = ep.target_x, ep.target_y, ep.fleeing_from
            ep.step(_pursue(ep), [False] * 4)
            nx, ny = ep.target_x, ep.target_y
            assert 0.0 <= nx <= 120.0 and 0.0 <= ny <= 120.0
            if (nx, ny) != (tx, ty):
                seg = LineString([(tx, ty), (nx, ny)])
                assert not any(seg.intersects(b) for b in buildings)
                assert not any(b.contains(Point(nx, ny)) for b in buildings)
            if ep.fleeing_from is not None:
                fled += 1
                j = ep.mavs[ep.fleeing_from]
                a = math.atan2(tx - j.x, ty - j.y)
                straight = (tx + L * math.sin(a), ty + L * math.cos(a))
                if fleeing_before == ep.fleeing_from and (nx, ny) != straight:
                    dodged += 1
    assert fled > 50 and dodged > 5  # the checks above were not vacuous


# --------------------------------------------------------------------------------------------
# Sonar
# --------------------------------------------------------------------------------------------
def test_sonar_against_a_wall():
    ep = RefEpisode(
        make_map(200, 100, [box(60, 0, 70, 100)]), 0, target_xy=(20.0, 10.0), starts=[(50.0, 50.0, EAST)]
    )
    left, front, right = ep.sonar_ranges_m(0)
    assert front == pytest.approx(10.0, abs=1e-9)
    assert left == pytest.approx(10.0 * math.sqrt(2.0), abs=1e-9)
    assert right == pytest.approx(10.0 * math.sqrt(2.0), abs=1e-9)
    ob = ep.observe(0)
    assert ob["ranges_cm"] == [1414, 1000, 1414]
    assert ep.inputs(0)[4:7] == [1 - 1414 / 3000, 1 - 1000 / 3000, 1 - 1414 / 3000]


def test_sonar_range_limit():
    for wall_x, expected in [(79.5, 29.5), (81.0, None)]:
        ep = RefEpisode(
            make_map(200, 100, [box(wall_x, 0, 100, 100)]),
            0,
            target_xy=(20.0, 10.0),
            starts=[(50.0, 50.0, EAST)],
        )
        front = ep.sonar_ranges_m(0)[1]
        assert front == (None if expected is None else pytest.approx(expected, abs=1e-9))
    assert ep.observe(0)["ranges_cm"][1] == 3001 and ep.inputs(0)[5] == 0.0


def test_sonar_against_discs():
    # front: a teammate 20 m ahead -> 19 m; right (compass 45 deg): the target 20 m along the
    # ray, 0.5 m off it -> 20 - sqrt(1 - 0.25); left: nothing
    p = (50.0, 50.0)
    tgt = (p[0] + 20 * H + 0.5 * H, p[1] + 20 * H - 0.5 * H)
    ep = RefEpisode(make_map(200, 200), 0, target_xy=tgt, starts=[(*p, 0.0), (50.0, 70.0, 0.0)])
    left, front, right = ep.sonar_ranges_m(0)
    assert left is None
    assert front == pytest.approx(19.0, abs=1e-9)
    assert right == pytest.approx(20.0 - math.sqrt(0.75), abs=1e-9)
    # a teammate that no longer flies is not seen
    ep.mavs[1].flying = False
    assert ep.sonar_ranges_m(0)[1] is None


def test_sonar_inside_a_disc_is_zero():
    ep = RefEpisode(
        make_map(200, 200), 0, target_xy=(150.0, 150.0), starts=[(50.0, 50.0, 0.0), (50.5, 50.0, 0.0)]
    )
    assert ep.sonar_ranges_m(0) == [0.0, 0.0, 0.0]


def test_map_edge_is_not_seen():
    for start in [(3.0, 50.0, WEST), (3.0, 3.0, 5 * math.pi / 4), (97.0, 97.0, math.pi / 4)]:
        ep = RefEpisode(make_map(100, 100), 0, target_xy=(50.0, 50.0), starts=[start])
        assert ep.sonar_ranges_m(0) == [None, None, None]


# --------------------------------------------------------------------------------------------
# Inputs and network
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "target,bits",
    [
        ((100.0, 150.0), [0.0, 0.0, 0.0]),  # ahead: sector 0, Gray 000
        ((150.0, 100.0), [0.0, 1.0, 1.0]),  # right: sector 2, Gray 011
        ((100.0, 50.0), [1.0, 1.0, 0.0]),  # behind: sector 4, Gray 110
        ((50.0, 100.0), [1.0, 0.0, 1.0]),  # left: sector 6, Gray 101
        ((140.0, 140.0), [0.0, 0.0, 1.0]),  # ahead-right: sector 1, Gray 001
    ],
)
def test_inputs_distance_and_bearing(target, bits):
    mp = make_map(300, 400)
    ep = RefEpisode(mp, 0, target_xy=target, starts=[(100.0, 100.0, 0.0)])
    x = ep.inputs(0)
    assert len(x) == 7
    d = math.sqrt((target[0] - 100.0) ** 2 + (target[1] - 100.0) ** 2)
    assert x[0] == round(d) / 500.0
    assert x[1:4] == bits


def test_distance_input_saturates_at_one():
    mp = make_map(100, 100)
    ep = RefEpisode(mp, 0, target_xy=(0.0, 0.0), starts=[(100.0, 100.0, 0.0)])
    ep.mavs[0].x = ep.mavs[0].y = 200.0  # off the map, only to exercise min(., 1)
    assert ep.inputs(0)[0] == 1.0


def test_cooperative_inputs():
    mp = make_map(300, 300)
    ep = RefEpisode(
        mp,
        0,
        cooperative=True,
        target_xy=(250.0, 250.0),
        starts=[(100.0, 100.0, 0.0), (129.0, 100.0, 0.0), (10.0, 290.0, 0.0)],
    )
    x = ep.inputs(0)
    assert len(x) == 9 and x[7] == 0.0 and x[8] == 1.0
    assert ep.inputs(2)[8] == 0.0
    ep.mavs[1].flying = False
    assert ep.inputs(0)[8] == 0.0
    ep.target_state = "tagged"
    assert ep.inputs(0)[7] == 1.0 and ep.observe(0)["target_tagged"] is True
    assert len(ep.observe(0)["teammates_wire"]) == 1


def test_network():
    assert genome_length(7, 15) == 152 and genome_length(9, 18) == 218
    assert forward([0.0] * 152, 7, 15, [0.3] * 7) == (0.5, 0.5)
    # 1-1-2 by hand: h = s(0.5 + 1*1) = 0.8; o0 = s(-1 + 1*0.8) = s(-0.2); o1 = s(2 + 0*0.8) = s(2)
    o0, o1 = forward([0.5, 1.0, -1.0, 1.0, 2.0, 0.0], 1, 1, [1.0])
    assert o0 == pytest.approx(0.5 - 0.1 / 1.2, abs=1e-15)
    assert o1 == pytest.approx(0.5 + 1.0 / 3.0, abs=1e-15)
    with pytest.raises(ValueError):
        forward([0.0] * 151, 7, 15, [0.0] * 7)


def test_controller_turn_and_tag_thresholds():
    # output biases only: o0 = s(b0), o1 = s(b1); turn = (2 o0 - 1) * MAX_TURN_RAD
    ep = RefEpisode(make_map(200, 200), 0, target_xy=(20.0, 20.0), starts=[(100.0, 100.0, 0.0)])
    g = [0.0] * 152
    g[120] = 1.0  # bias of output 0 -> o0 = 0.75 -> turn = MAX/2
    g[136] = 1e-9  # bias of output 1 -> o1 just above 0.5 -> tag
    turn, tag = ep.controller(g, 0)
    assert turn == pytest.approx(MAX_TURN_RAD / 2) and tag is True
    g[136] = 0.0
    assert ep.controller(g, 0)[1] is False


# --------------------------------------------------------------------------------------------
# Placement and starts
# --------------------------------------------------------------------------------------------
def test_placement_by_seed_parity_and_clearance():
    buildings = [box(20, 20, 40, 40), box(150, 150, 180, 170), box(90, 90, 110, 110), box(0, 180, 200, 200)]
    enclosure = box(60, 60, 140, 140)
    mp = make_map(200, 200, buildings, enclosure)
    for seed in range(40):
        ep = RefEpisode(mp, seed)
        x, y = ep.target_x, ep.target_y
        pt = Point(x, y)
        assert pt.within(enclosure) == (seed % 2 == 0)
        assert all(b.distance(pt) >= TARGET_CLEARANCE_M for b in buildings)
        assert 5.0 <= x <= 195.0 and 5.0 <= y <= 195.0
        assert (RefEpisode(mp, seed).target_x, RefEpisode(mp, seed).target_y) == (x, y)
        # it is one of the seed's candidates on STREAM_PLACE
        assert any(
            uniform01(seed, a, 0, 1) * 200.0 == x and uniform01(seed, a, 1, 1) * 200.0 == y
            for a in range(2000)
        )
    assert len({RefEpisode(mp, s).target_x for s in range(40)}) == 40


def test_default_starts_and_outcome_schema():
    mp = make_map(710, 760, [box(300, 300, 320, 330)], name="m1")
    ep = RefEpisode(mp, 3, record=True)
    assert [(m.x, m.y) for m in ep.mavs] == [(10.0, 10.0), (700.0, 10.0), (700.0, 750.0), (10.0, 750.0)]
    for m in ep.mavs:
        psi = math.atan2(355.0 - m.x, 380.0 - m.y)
        assert m.heading == psi - 2 * math.pi * math.floor(psi / (2 * math.pi))  # MODEL.md wraps
        assert 0.0 <= m.heading < 2 * math.pi
    rnd = random.Random(5)
    genome = [rnd.uniform(-1, 1) for _ in range(152)]
    out = ep.run(genome, max_steps=60)
    assert set(out) == {"schema_version", "map", "seed", "cooperative", "steps", "target", "mavs"}
    assert out["schema_version"] == 1 and out["map"] == "m1" and out["seed"] == 3
    assert out["steps"] == ep.k == len(ep.trace) <= 60
    assert set(out["mavs"][0]) == {
        "id",
        "end_reason",
        "end_step",
        "end_position_m",
        "energy_left",
        "tag_distance_m",
    }
    json.dumps(out)


@pytest.mark.parametrize("cooperative,divisor", [(False, None), (True, None), (True, 3.0), (False, 2.0)])
def test_run_with_random_genomes_is_deterministic(cooperative, divisor):
    mp = make_map(150, 150, [box(60, 60, 90, 90), box(20, 100, 40, 130)], enclosure=box(50, 50, 100, 100))
    n = genome_length(9, 18) if cooperative else genome_length(7, 15)
    for gseed in range(3):
        rnd = random.Random(gseed)
        genome = [rnd.uniform(-1, 1) for _ in range(n)]
        a = RefEpisode(mp, gseed, cooperative=cooperative, evader_divisor=divisor).run(genome)
        b = RefEpisode(mp, gseed, cooperative=cooperative, evader_divisor=divisor).run(genome)
        assert a == b
        assert 1 <= a["steps"] <= 2336
        for m in a["mavs"]:
            assert m["end_reason"] in {"tag", "edge", "building", "collision", "energy", "flying"}
            assert (m["tag_distance_m"] is None) == (m["end_reason"] != "tag")
            assert m["end_step"] <= a["steps"]


def test_run_circling_genome_senses_every_step_until_energy_runs_out():
    # output 0's bias saturates the steering (o0 ~ 1: full right turn), output 1's keeps tag off;
    # the hidden layer still reads every input, so sensing runs on all 2336 steps
    mp = make_map(200, 200, [box(90, 90, 110, 110)])
    rnd = random.Random(3)
    g = [rnd.uniform(-1, 1) for _ in range(152)]
    g[120], g[136] = 1e9, -1e9
    starts = [(30.0, 30.0, 0.0), (170.0, 30.0, 0.0), (170.0, 170.0, 0.0), (30.0, 170.0, 0.0)]
    ep = RefEpisode(mp, 0, target_xy=(60.0, 100.0), starts=starts, record=True)
    out = ep.run(g)
    assert out["steps"] == 2336 == len(ep.trace)
    assert [m["end_reason"] for m in out["mavs"]] == ["energy"] * 4
    assert all(m["energy_left"] == pytest.approx(0.96, abs=1e-6) for m in out["mavs"])
    assert all(m.turn == pytest.approx(MAX_TURN_RAD, abs=1e-6) for m in ep.mavs)


def test_step_with_genome_senses_all_mavs_before_any_moves():
    mp = make_map(150, 150, [box(60, 60, 90, 90)])
    rnd = random.Random(11)
    g = [rnd.uniform(-1, 1) for _ in range(218)]
    a = RefEpisode(mp, 4, cooperative=True, record=True)
    b = RefEpisode(mp, 4, cooperative=True, record=True)
    for _ in range(5):
        if a.done:
            break
        a.step_with_genome(g)
        cmds = [b.controller(g, i) if m.flying else (0.0, False) for i, m in enumerate(b.mavs)]
        b.step([c[0] for c in cmds], [c[1] for c in cmds])
    assert a.trace == b.trace and a.outcome() == b.outcome()

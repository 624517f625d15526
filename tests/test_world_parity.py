"""The fast world (``evolve.evaluator.BatchEvaluator`` over ``sitl.world``) equals the separately
written oracle (``tests/reference_world.RefEpisode``) step by step, bit for bit.

For every episode of ``PARITY_CASES`` both sides run from the same map, seed, mode, genome,
target override and starts, and every state and step is compared with ``==`` on float64:
MAV positions and headings, flying flags, the target's position and state, what each flying
MAV sensed (sonar in cm) and decided (applied turn after the steering wire round trip, tag),
and the final outcome (end reasons, end steps, energy left, tag distances, end positions,
steps). No tolerance is used anywhere: MODEL.md writes every formula in evaluation order so
that two faithful implementations agree in every bit, and they do.

The set is built to cover every end reason, a flee, an individual and a cooperative capture, an
expired cooperative tag and an episode longer than 1,000 steps; ``test_parity_set_coverage``
checks that union on the recorded outcomes, so the set cannot silently stop covering.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cache, lru_cache

import numpy as np
import pytest
from shapely.geometry import box

from evolve.evaluator import BatchEvaluator
from maps.loader import load_map
from maps.mapdata import MapData
from maps.wire import position_roundtrip_m
from sitl.params import END_REASON_NAMES, FLYING, MAX_TURN_RAD, STEP_LENGTH_M, TARGET_STATE_NAMES
from sitl.scenario import default_starts
from tests.reference_world import RefEpisode, position_wire

L = STEP_LENGTH_M
EAST, WEST = math.pi / 2, 3 * math.pi / 2

# A latitude where R*cos(lat0*pi/180) (MODEL.md's order) and R*cos(lat0*(pi/180)) differ in the
# last bit, so x_wire differs unless the fast wire code follows MODEL.md's operation order.
LAT_ORDER_SENSITIVE = 53.514


def lat_order_map() -> MapData:
    return MapData(
        name="lat53",
        path=None,
        width_m=300.0,
        height_m=260.0,
        origin_lat_deg=LAT_ORDER_SENSITIVE,
        origin_lon_deg=-2.2,
        buildings=(box(60, 50, 120, 90), box(170, 140, 230, 200), box(40, 160, 90, 230)),
        enclosure=box(120, 90, 170, 140),
    )


# --------------------------------------------------------------------------------------------
# Hand-built genomes
# --------------------------------------------------------------------------------------------
def layout(cooperative: bool) -> tuple[int, int]:
    return (9, 18) if cooperative else (7, 15)


def out_index(cooperative: bool) -> tuple[int, int]:
    """Genome index of output 0's and output 1's bias."""
    n_in, n_h = layout(cooperative)
    o0 = n_h * (n_in + 1)
    return o0, o0 + n_h + 1


def hand_genome(
    cooperative: bool, *, turn_bias: float = 0.0, tag_at_most_m: int | None = None, diag_m: float = 1.0
) -> np.ndarray:
    """Zero weights except: output 0's bias (constant turn (2 s(b) - 1) MAX_TURN_RAD; 0 flies
    straight: s(0) = 0.5 exactly) and, with ``tag_at_most_m``, a tag whenever the distance level
    round_half_up(d) is at most that many metres (hidden neuron 0 = level <= threshold, output 1
    reads it); otherwise output 1's bias keeps the tag off."""
    n_in, n_h = layout(cooperative)
    g = np.zeros(n_h * (n_in + 1) + 2 * (n_h + 1))
    o0, o1 = out_index(cooperative)
    g[o0] = turn_bias
    if tag_at_most_m is None:
        g[o1] = -1e9
    else:
        p = 1e4  # hidden 0: a = p (thr - x1), |a| >= p * 0.5 / diag, never 0
        g[0] = p * (tag_at_most_m + 0.5) / diag_m
        g[1] = -p
        g[o1] = -500.0
        g[o1 + 1] = 1000.0
    return g


def random_genome(cooperative: bool, seed: int) -> np.ndarray:
    n_in, n_h = layout(cooperative)
    return np.random.default_rng(seed).uniform(-1.0, 1.0, n_h * (n_in + 1) + 2 * (n_h + 1))


def circling_genome(cooperative: bool, seed: int) -> np.ndarray:
    """Random hidden layer, output 0 biased to a right turn of 0.6..0.9 MAX_TURN_RAD that still
    depends on every input (weights 0.3 x U(-1, 1)), tag never: tight input-dependent circles."""
    g = random_genome(cooperative, seed)
    o0, o1 = out_index(cooperative)
    g[o0] = 6.0
    g[o0 + 1 : o1] *= 0.3
    g[o1] = -1e9
    return g


# --------------------------------------------------------------------------------------------
# The parity set
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Case:
    name: str
    map_name: str
    genome: tuple
    seed: int
    cooperative: bool = False
    divisor: float | None = None
    target: tuple[float, float] | None = None
    starts: tuple[tuple[float, float, float], ...] | None = None
    trigger: str = "level"  # network.tag_trigger
    beam: float = 0.0  # world.sonar_beam_deg
    clearance: float = 0.0  # world.evader_clearance_m


def get_map(name: str) -> MapData:
    return lat_order_map() if name == "lat53" else load_map(name)


def ahead_of(map_name: str, mav: int, dist_m: float) -> tuple[float, float]:
    """The point ``dist_m`` straight ahead of MAV ``mav``'s default start."""
    x, y, h = default_starts(get_map(map_name))[mav]
    return (float(x + dist_m * math.sin(h)), float(y + dist_m * math.cos(h)))


def _case(name, map_name, genome, seed, **kw) -> Case:
    return Case(name, map_name, tuple(float(v) for v in genome), seed, **kw)


PLAIN_INNER = ((100.0, 100.0, 0.0), (600.0, 100.0, 0.0), (600.0, 650.0, 0.0), (100.0, 650.0, 0.0))
PLAIN_CLOSE = ((300.0, 300.0, 0.0), (318.0, 300.0, 3.0), (300.0, 318.0, 1.5), (318.0, 318.0, 4.5))
# plain: MAV 0 flies west at y = 300 toward a target 12 m from the west edge, the others far off
EDGE_RUN = ((60.0, 300.0, WEST), (600.0, 100.0, 0.0), (600.0, 650.0, 0.0), (400.0, 650.0, 0.0))
# defense: each MAV circles a few metres off a building wall, so its sonar sees the wall
DEFENSE_WALLS = ((133.0, 152.0, 0.0), (460.0, 130.0, 0.0), (152.0, 340.0, 0.0), (445.0, 503.0, 0.0))


def coop_pair_starts(tx: float, ty: float, second_step: int) -> tuple:
    """MAV 0 flies north along x = tx and fires its tag (level <= 3 m) at step 21, ending 0.72 m
    from the target; MAV 1 flies west 1 m north of the target and fires at ``second_step``,
    ending about 1 m from it; MAVs 2 and 3 fly north, far away."""
    along = 2.5 + L * second_step
    return ((tx, ty - 50.0, 0.0), (tx + along, ty + 1.0, WEST), (600.0, 600.0, 0.0), (650.0, 600.0, 0.0))


def build_cases() -> list[Case]:
    cases: list[Case] = []
    # random genomes, seed placements, every map and mode
    for mi, map_name in enumerate(("plain", "downtown", "defense", "lat53")):
        for j, (coop, div) in enumerate(((False, None), (True, None), (False, 2.0), (True, 3.0))):
            for rep in range(2):
                g = random_genome(coop, 1000 + 16 * mi + 4 * j + rep)
                if rep == 1:
                    g[out_index(coop)[1]] -= 3.0  # tags less often: longer flights
                cases.append(
                    _case(
                        f"random-{map_name}-{j}-{rep}",
                        map_name,
                        g,
                        7 * mi + 2 * j + rep,
                        cooperative=coop,
                        divisor=div,
                    )
                )
    diag = {n: math.hypot(get_map(n).width_m, get_map(n).height_m) for n in ("plain", "downtown", "defense")}
    # straight flight: plain -> all four meet at the centre (collision), downtown -> buildings
    cases.append(_case("straight-plain", "plain", hand_genome(False), 0))
    cases.append(_case("straight-downtown-coop", "downtown", hand_genome(True), 1, cooperative=True))
    cases.append(_case("straight-defense-evader", "defense", hand_genome(False), 2, divisor=2.0))
    # target right ahead of MAV 0 + tag when close: individual captures (fixed and fleeing)
    for map_name in ("plain", "defense"):
        g = hand_genome(False, tag_at_most_m=3, diag_m=diag[map_name])
        cases.append(_case(f"capture-{map_name}", map_name, g, 3, target=ahead_of(map_name, 0, 60.0)))
        cases.append(
            _case(
                f"capture-evader-{map_name}", map_name, g, 4, divisor=3.0, target=ahead_of(map_name, 0, 60.0)
            )
        )
    # MAV 0 flies through the evader's position without tagging: it flees, then is released
    cases.append(
        _case(
            "flee-through-downtown",
            "downtown",
            hand_genome(False),
            5,
            divisor=2.0,
            target=ahead_of("downtown", 0, 40.0),
        )
    )
    # an evader faster than the MAVs (divisor < 1): its moves are longer than a MAV step
    cases.append(
        _case(
            "flee-fast-evader-downtown",
            "downtown",
            hand_genome(False, turn_bias=0.03),
            14,
            divisor=0.5,
            target=ahead_of("downtown", 0, 30.0),
        )
    )
    cases.append(
        _case(
            "flee-through-plain-coop",
            "plain",
            hand_genome(True, turn_bias=0.05),
            6,
            cooperative=True,
            divisor=3.0,
            target=ahead_of("plain", 0, 30.0),
        )
    )
    # cooperative: second tag 6 steps after the first (capture) and 12 steps after (expired)
    gc = hand_genome(True, tag_at_most_m=3, diag_m=diag["plain"])
    for second, tag in ((27, "capture"), (33, "expired")):
        cases.append(
            _case(
                f"coop-{tag}",
                "plain",
                gc,
                8,
                cooperative=True,
                target=(300.0, 400.0),
                starts=coop_pair_starts(300.0, 400.0, second),
            )
        )
    cases.append(
        _case(
            "coop-two-tags-evader",
            "plain",
            gc,
            9,
            cooperative=True,
            divisor=6.0,
            target=(300.0, 400.0),
            starts=coop_pair_starts(300.0, 400.0, 27),
        )
    )
    # long episodes: input-dependent circles until the energy runs out (2336 steps)
    cases.append(_case("circles-plain", "plain", circling_genome(False, 7), 10, starts=PLAIN_INNER))
    cases.append(
        _case(
            "circles-plain-coop-evader",
            "plain",
            circling_genome(True, 8),
            11,
            cooperative=True,
            divisor=3.0,
            starts=PLAIN_INNER,
        )
    )
    cases.append(
        _case("circles-defense-walls", "defense", circling_genome(False, 9), 12, starts=DEFENSE_WALLS)
    )
    # four circles 18 m apart: the sonar sees teammates, the teammate-nearby input is on
    cases.append(
        _case(
            "circles-plain-coop-teammates",
            "plain",
            circling_genome(True, 20),
            13,
            cooperative=True,
            starts=PLAIN_CLOSE,
        )
    )
    # the rising tag trigger: random genomes (their tag output is high at step 0 about half the
    # time, so a level trigger would end those flights at once) and hand-made captures
    for j, (map_name, coop, div) in enumerate(
        (("downtown", False, None), ("downtown", True, None), ("plain", False, 2.0), ("defense", True, 3.0))
    ):
        for rep in range(2):
            g = random_genome(coop, 2000 + 4 * j + rep)
            cases.append(
                _case(
                    f"rising-random-{map_name}-{j}-{rep}",
                    map_name,
                    g,
                    40 + 2 * j + rep,
                    cooperative=coop,
                    divisor=div,
                    trigger="rising",
                )
            )
    g = hand_genome(False, tag_at_most_m=3, diag_m=diag["plain"])
    cases.append(
        _case("rising-capture-plain", "plain", g, 3, target=ahead_of("plain", 0, 60.0), trigger="rising")
    )
    cases.append(
        _case(
            "rising-coop-capture",
            "plain",
            gc,
            8,
            cooperative=True,
            target=(300.0, 400.0),
            starts=coop_pair_starts(300.0, 400.0, 27),
            trigger="rising",
        )
    )
    # sonar beams: teammates and the target perceived off the sonars' axes (circles 18 m apart,
    # random flights, captures with a fixed and a fleeing target), beside walls still cast on the axis
    for beam in (30.0, 90.0):
        b = int(beam)
        cases.append(
            _case(
                f"beam{b}-circles-plain-coop-teammates",
                "plain",
                circling_genome(True, 20),
                13,
                cooperative=True,
                starts=PLAIN_CLOSE,
                beam=beam,
            )
        )
        cases.append(
            _case(
                f"beam{b}-circles-defense-walls",
                "defense",
                circling_genome(False, 9),
                12,
                starts=DEFENSE_WALLS,
                beam=beam,
            )
        )
        for j, (map_name, coop, div) in enumerate((("downtown", False, 3.0), ("lat53", True, None))):
            g = random_genome(coop, 3000 + 4 * j + b)
            g[out_index(coop)[1]] -= 3.0
            cases.append(
                _case(
                    f"beam{b}-random-{map_name}-{j}",
                    map_name,
                    g,
                    60 + j + b,
                    cooperative=coop,
                    divisor=div,
                    beam=beam,
                )
            )
        g = hand_genome(False, tag_at_most_m=3, diag_m=diag["plain"])
        cases.append(
            _case(
                f"beam{b}-capture-evader-plain",
                "plain",
                g,
                4,
                divisor=3.0,
                target=ahead_of("plain", 0, 60.0),
                beam=beam,
            )
        )
    # evader clearance: the evader flees from a MAV flying at it past buildings (slow and faster
    # than a MAV) and toward the map edge; each is also run without the clearance in the test below
    for c in (5.0, 2.0):
        tag = f"clear{c:g}"
        for mav, bias, div in ((1, 0.0, 2.0), (2, 0.0, 2.0), (1, 0.03, 2.0), (3, 0.0, 2.0), (1, 0.0, 3.0)):
            cases.append(
                _case(
                    f"{tag}-flee-downtown-mav{mav}-{bias:g}-{div:g}",
                    "downtown",
                    hand_genome(False, turn_bias=bias),
                    5,
                    divisor=div,
                    target=ahead_of("downtown", mav, 40.0),
                    clearance=c,
                )
            )
        cases.append(
            _case(
                f"{tag}-flee-fast-evader-downtown",
                "downtown",
                hand_genome(False, turn_bias=0.03),
                14,
                divisor=0.5,
                target=ahead_of("downtown", 0, 30.0),
                clearance=c,
            )
        )
        cases.append(
            _case(
                f"{tag}-flee-to-edge-plain",
                "plain",
                hand_genome(False),
                15,
                divisor=2.0,
                target=(12.0, 300.0),
                starts=EDGE_RUN,
                clearance=c,
            )
        )
    # teams of other sizes (world.team_size) at the start poses of sitl.scenario.default_starts,
    # individual and cooperative, fixed and fleeing targets; genomes picked (from seeds 3000-3039)
    # for long flights with several end reasons: 1 MAV reaches the edge at step 68 (a MAV alone at
    # a corner start has little room); 2 end on a building and the edge; 8 fly the whole 2,336 steps (building, edge, energy); 16 end on the
    # edge and in two collisions, at step 603
    for n, coop, div, kind, gseed in (
        (1, False, None, random_genome, 3019),
        (2, True, None, random_genome, 3030),
        (8, False, 3.0, random_genome, 3020),
        (16, True, 2.0, random_genome, 3016),
    ):
        starts = tuple(tuple(float(v) for v in p) for p in default_starts(get_map("downtown"), n))
        g = kind(coop, gseed)
        if kind is random_genome:
            g[out_index(coop)[1]] -= 2.0  # tags less often: longer flights, more MAV-MAV encounters
        cases.append(
            _case(
                f"team-of-{n}-downtown", "downtown", g, 40 + n, cooperative=coop, divisor=div, starts=starts
            )
        )
    return cases


PARITY_CASES = build_cases()


# --------------------------------------------------------------------------------------------
# Running both sides
# --------------------------------------------------------------------------------------------
class RecordingRefEpisode(RefEpisode):
    """The oracle, also recording per step what each flying MAV sensed and decided."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.sensed: list[dict[int, tuple]] = []
        self._obs: dict[int, dict] = {}

    def observe(self, i):
        ob = super().observe(i)
        self._obs[i] = ob
        return ob

    def step_with_genome(self, genome) -> None:
        self._obs = {}
        super().step_with_genome(genome)
        self.sensed.append(
            {i: (tuple(ob["ranges_cm"]), self.mavs[i].turn, self.mavs[i].tag) for i, ob in self._obs.items()}
        )


@lru_cache(maxsize=8)
def evaluator(
    map_name: str,
    cooperative: bool,
    divisor: float | None,
    starts,
    trigger: str,
    beam: float,
    clearance: float = 0.0,
) -> BatchEvaluator:
    st = None if starts is None else np.array(starts, dtype=np.float64)
    return BatchEvaluator(
        get_map(map_name),
        cooperative=cooperative,
        evader_divisor=divisor,
        starts=st,
        tag_trigger=trigger,
        sonar_beam_deg=beam,
        evader_clearance_m=clearance,
    )


def run_fast(case: Case):
    ev = evaluator(
        case.map_name, case.cooperative, case.divisor, case.starts, case.trigger, case.beam, case.clearance
    )
    targets = None if case.target is None else np.array([case.target], dtype=np.float64)
    return ev.evaluate(np.array([case.genome]), [case.seed], targets=targets, trace_episodes=[0])


def run_ref(case: Case) -> RecordingRefEpisode:
    ep = RecordingRefEpisode(
        get_map(case.map_name),
        case.seed,
        cooperative=case.cooperative,
        evader_divisor=case.divisor,
        target_xy=case.target,
        starts=None if case.starts is None else list(case.starts),
        record=True,
        tag_trigger=case.trigger,
        sonar_beam_deg=case.beam,
        evader_clearance_m=case.clearance,
    )
    ep.snap0 = ep.snapshot()
    ep.out = ep.run(list(case.genome))
    return ep


@cache
def run_pair(name: str):
    case = next(c for c in PARITY_CASES if c.name == name)
    stats, trace = run_fast(case)
    return case, stats, trace, run_ref(case)


def compare(case: Case, stats, trace, ref: RecordingRefEpisode) -> None:
    steps = int(stats.steps[0])
    assert steps == ref.k == len(ref.trace) == len(ref.sensed), f"{case.name}: steps differ"
    snaps = [ref.snap0, *ref.trace]
    for k, snap in enumerate(snaps):
        for i, (x, y, h, flying) in enumerate(snap["mavs"]):
            fx, fy = trace.pos_m[0, k, i]
            where = f"{case.name}: state {k}, MAV {i}"
            assert (fx, fy) == (x, y), f"{where}: position fast {(fx, fy)!r} oracle {(x, y)!r}"
            assert trace.heading_rad[0, k, i] == h, (
                f"{where}: heading {trace.heading_rad[0, k, i]!r} vs {h!r}"
            )
            assert (trace.reason[0, k, i] == FLYING) == flying, f"{where}: flying flag"
        tx, ty, tstate, _ = snap["target"]
        assert tuple(trace.target_m[0, k]) == (tx, ty), f"{case.name}: state {k}: target position"
        assert TARGET_STATE_NAMES[trace.target_state[0, k]] == tstate, f"{case.name}: state {k}: target state"
    for k, sensed in enumerate(ref.sensed):
        for i, (ranges, turn, tag) in sensed.items():
            where = f"{case.name}: step {k}, MAV {i}"
            assert tuple(int(v) for v in trace.ranges_cm[0, k, i]) == ranges, f"{where}: sonar cm"
            assert trace.turn_rad[0, k, i] == turn, f"{where}: turn {trace.turn_rad[0, k, i]!r} vs {turn!r}"
            assert bool(trace.tag[0, k, i]) == tag, f"{where}: tag output"
    out = ref.out
    assert out["steps"] == steps
    assert TARGET_STATE_NAMES[stats.target_state[0]] == out["target"]["state"]
    assert tuple(stats.target_pos_m[0]) == tuple(out["target"]["position_m"])
    for i, m in enumerate(out["mavs"]):
        where = f"{case.name}: MAV {i} outcome"
        assert END_REASON_NAMES[stats.end_reason[0, i]] == m["end_reason"], where
        assert stats.end_step[0, i] == m["end_step"], where
        assert stats.energy_left[0, i] == m["energy_left"], where
        assert tuple(stats.end_pos_m[0, i]) == tuple(m["end_position_m"]), where
        if m["tag_distance_m"] is None:
            assert math.isnan(stats.tag_distance_m[0, i]), where
        else:
            assert stats.tag_distance_m[0, i] == m["tag_distance_m"], where


@pytest.mark.parametrize("name", [c.name for c in PARITY_CASES])
def test_fast_equals_oracle_step_by_step(name):
    compare(*run_pair(name))


def test_parity_set_coverage():
    """The set covers every end reason, a flee, captures in both modes, an expired cooperative
    tag and a long episode (read from the oracle's records, which equal the fast ones)."""
    reasons: dict[str, int] = {}
    flees = captures_individual = captures_coop = expired = 0
    longest = 0
    seen = {"buildings map": 0, "plain": 0}  # sonar readings in range (< 3001 cm)
    for case in PARITY_CASES:
        _, stats, _, ref = run_pair(case.name)
        in_range = sum(r < 3001 for step in ref.sensed for ranges, _, _ in step.values() for r in ranges)
        seen["plain" if case.map_name == "plain" else "buildings map"] += in_range
        for m in ref.out["mavs"]:
            reasons[m["end_reason"]] = reasons.get(m["end_reason"], 0) + 1
        longest = max(longest, ref.out["steps"])
        captured = ref.out["target"]["state"] == "captured"
        captures_coop += captured and case.cooperative
        captures_individual += captured and not case.cooperative
        snaps = [ref.snap0, *ref.trace]
        fled = any(s["target"][3] is not None for s in snaps)
        moved = any(s["target"][:2] != snaps[0]["target"][:2] for s in snaps)
        released = any(
            a["target"][3] is not None and b["target"][3] is None
            for a, b in zip(snaps, snaps[1:], strict=False)
        )
        flees += fled and moved and released
        states = [s["target"][2] for s in snaps]
        expired += any(a == "tagged" and b == "untagged" for a, b in zip(states, states[1:], strict=False))
    print(
        f"parity set: {len(PARITY_CASES)} episodes, end reasons {reasons}, flees (with release) {flees}, "
        f"captures individual {captures_individual} cooperative {captures_coop}, expired tags {expired}, "
        f"longest {longest} steps, sonar readings in range {seen}"
    )
    for reason in ("tag", "edge", "building", "collision", "energy", "flying"):
        assert reasons.get(reason, 0) >= 1, f"no MAV in the parity set ends with {reason!r}"
    assert flees >= 1
    assert captures_individual >= 1 and captures_coop >= 1
    assert expired >= 1
    assert longest > 1000
    assert seen["buildings map"] >= 1000 and seen["plain"] >= 1000  # walls; teammates and targets


def test_parity_set_exercises_the_sonar_beam():
    """In the beam cases the oracle's beam sees discs that its rays would miss (so the beam's
    off-axis branch is what parity compares), in both widths."""
    from tests.reference_world import _ray_range

    for beam in (30.0, 90.0):
        off_axis = 0
        for case in (c for c in PARITY_CASES if c.beam == beam):
            ep = RefEpisode(
                get_map(case.map_name),
                case.seed,
                cooperative=case.cooperative,
                evader_divisor=case.divisor,
                target_xy=case.target,
                starts=None if case.starts is None else list(case.starts),
                sonar_beam_deg=beam,
            )
            for _ in range(60):
                if ep.done:
                    break
                for i, m in enumerate(ep.mavs):
                    if not m.flying:
                        continue
                    s, c = math.sin(m.heading), math.cos(m.heading)
                    front = _ray_range(
                        m.x,
                        m.y,
                        s,
                        c,
                        ep.edges,
                        [(o.x, o.y) for j, o in enumerate(ep.mavs) if j != i and o.flying]
                        + [(ep.target_x, ep.target_y)],
                    )
                    off_axis += front != ep.sonar_ranges_m(i)[1]
                ep.step_with_genome(list(case.genome))
        assert off_axis >= 20, f"beam {beam}: only {off_axis} front readings differ from the ray's"


def test_parity_set_exercises_the_evader_clearance():
    """In every clearance case the oracle's evader moves and keeps its clearance from the map edge
    and every building edge at every position it moves to, and in most the clearance changes the
    flight (the same case without it lets the evader nearer a wall), so parity compares the rule."""
    from tests.reference_world import _point_segment_d2

    changed = 0
    cases = [c for c in PARITY_CASES if c.clearance > 0]
    assert len(cases) >= 10
    for case in cases:
        runs = {}
        for clear in (case.clearance, 0.0):
            ep = RefEpisode(
                get_map(case.map_name),
                case.seed,
                evader_divisor=case.divisor,
                target_xy=case.target,
                starts=None if case.starts is None else list(case.starts),
                record=True,
                evader_clearance_m=clear,
            )
            ep.run(list(case.genome))
            runs[clear] = [s["target"][:2] for s in ep.trace]
        c = case.clearance
        start = runs[c][0]
        moved = [p for p in runs[c] if p != start]
        assert moved, f"{case.name}: the evader never moved"
        m = get_map(case.map_name)
        edges = RefEpisode(m, 0).edges
        for x, y in moved:
            assert c <= x <= m.width_m - c and c <= y <= m.height_m - c, (case.name, x, y)
            assert min((_point_segment_d2(x, y, e) for e in edges), default=math.inf) >= c * c, (
                case.name,
                x,
                y,
            )
        changed += runs[c] != runs[0.0]
    assert changed >= len(cases) // 2, f"the clearance changed only {changed} of {len(cases)} flights"


def test_wire_position_matches_oracle_at_an_order_sensitive_latitude():
    """x_wire = ... * (R * cos(lat0 * pi / 180)): the fast wire code computes the cosine's
    argument in MODEL.md's order, so it equals the oracle's at a latitude where the other order
    gives a different last bit."""
    lat0, lon0 = LAT_ORDER_SENSITIVE, -2.2
    r = 6378137.0
    assert r * math.cos(lat0 * math.pi / 180) != r * math.cos(lat0 * (math.pi / 180))
    rng = np.random.default_rng(53)
    for x, y in rng.uniform(0.0, 300.0, size=(2000, 2)):
        assert position_roundtrip_m(float(x), float(y), lat0, lon0) == position_wire(
            float(x), float(y), lat0, lon0
        )


def test_start_headings_are_wrapped_on_both_sides():
    """MODEL.md: start headings in [0, 2 pi); MAV 1's atan2 is negative before the wrap."""
    for name in ("plain", "downtown", "defense"):
        m = get_map(name)
        fast = default_starts(m)
        ref = RefEpisode(m, 0).mavs
        for i in range(4):
            assert (fast[i, 0], fast[i, 1], fast[i, 2]) == (ref[i].x, ref[i].y, ref[i].heading)
            assert 0.0 <= ref[i].heading < 2 * math.pi
        assert math.atan2(m.width_m / 2 - fast[1, 0], m.height_m / 2 - fast[1, 1]) < 0.0


@pytest.mark.parametrize("map_name", ["plain", "downtown", "defense", "lat53"])
def test_target_placement_matches_oracle(map_name):
    """sitl.scenario.place_target (prepared union of the buildings, box test for the edge) and
    the oracle's (per-building distances, distance to the boundary ring) accept the same first
    candidate for 150 seeds: even seeds inside the enclosure, odd ones outside."""
    from sitl.scenario import place_target as fast_place
    from tests.reference_world import place_target as ref_place

    m = get_map(map_name)
    for seed in range(150):
        assert fast_place(m, seed) == ref_place(m, seed), f"{map_name} seed {seed}"


def test_turn_bias_of_zero_flies_straight():
    # hand_genome's premise: s(0) = 0.5 exactly, so the turn is exactly 0
    from tests.reference_world import forward

    o0, o1 = forward(hand_genome(False), 7, 15, [0.3] * 7)
    assert (2 * o0 - 1) * MAX_TURN_RAD == 0.0 and o1 < 0.5

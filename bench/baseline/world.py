# Frozen copy of sitl/world.py as of commit a014901 (before issue 18): bench/world.py's baseline kernel, timed
# beside today's in one run. Not the model: edit sitl/ and evolve/, never this file.
"""The world model: the paper's rules as numba step functions over one episode's arrays.

This is the only implementation of the rules (``docs/MODEL.md``). ``evolve.evaluator`` runs it
over thousands of episodes at once (one episode per loop iteration, in parallel); the SITL
processes run it for a single episode, a vehicle calling the per-MAV phases for its own MAV
and the target process (step arbiter) the phases that span vehicles. ``Episode`` at the end of
the file is the same thing for plain Python callers (tests, scripted steering).

The state of one episode is one record, ``sitl.state.EpisodeState`` (its fields and units are
there), allocated by ``sitl.state.episode_state``; every function here takes it whole (``st``)
and changes it in place. The per-MAV phases (sonar, ``fly_own``) take a MAV index and touch that
MAV's fields only, so a vehicle process runs them for its own MAV.
"""

import math
from typing import NamedTuple

import numpy as np

from bench.baseline.geometry import (
    MapGrid,
    beam_disc_t,
    build_grid,
    move_hits_building,
    outside_rect,
    point_near_building,
    ray_disc_t,
    sonar_buildings_t,
)
from maps.jit import kernel
from maps.wire import range_to_cm, turn_roundtrip_rad
from sitl.params import (
    BODY_RADIUS_M,
    BUILDING,
    CAPTURED,
    COLLISION,
    COLLISION_DISTANCE_M,
    EDGE,
    ENERGY,
    ENERGY_PER_STEP,
    ENERGY_START,
    EVADER_DETECT_M,
    EVADER_DETECT_P,
    EVADER_DODGE_DEG,
    EVADER_RELEASE_M,
    FLYING,
    MAX_STEPS,
    SONAR_RANGE_M,
    STEP_LENGTH_M,
    STREAM_DETECT,
    TAG,
    TAG_RADIUS_M,
    TAG_WINDOW_STEPS,
    TAGGED,
    UNTAGGED,
)
from sitl.rng import uniform01
from sitl.settings import WorldSettings
from sitl.settings_keys import evader_clearance  # noqa: F401 - re-exported
from sitl.state import FLEEING_FROM, TAGGED_STEP, TARGET_STATE, episode_state
from sitl.world_rules import WorldRules, sonar_beam  # noqa: F401 - re-exported

TWO_PI = 2.0 * math.pi
SQRT_HALF = math.sqrt(0.5)
DODGE_RAD = np.array([d * math.pi / 180.0 for d in EVADER_DODGE_DEG], dtype=np.float64)
COLLISION_D2 = COLLISION_DISTANCE_M * COLLISION_DISTANCE_M
DISC_FAR_M2 = (SONAR_RANGE_M + BODY_RADIUS_M + 1.0) ** 2


# ---------------------------------------------------------------- phase 1: sense (per MAV)
@kernel(inline=True)
def _nearer_disc(best, px, py, dx, dy, cx, cy, beam_cos, beam_sin):
    if beam_sin > 0.0:
        t = beam_disc_t(px, py, dx, dy, cx, cy, BODY_RADIUS_M, beam_cos, beam_sin)
    else:
        t = ray_disc_t(px, py, dx, dy, cx, cy, BODY_RADIUS_M)
    return t if t < best else best


@kernel(inline=True)
def sonar_ranges_m(grid, st, i, front_sector=-1, beam_cos=1.0, beam_sin=0.0):
    """Ranges (m) of MAV i's (left, front, right) sonars at the state in ``st``
    (``sitl.state.EpisodeState``); inf = nothing in range. The sonar sees the discs of the
    teammates marked in ``st.flying`` and the target's.
    A disc whose centre is farther than SONAR_RANGE_M + BODY_RADIUS_M (+1 m of slack) cannot be
    hit within range, so its three disc tests are skipped. ``front_sector``: see
    ``sitl.geometry.sonar_buildings_t`` (an optimisation only; the ranges do not depend on it).
    ``beam_cos``, ``beam_sin``: cos and sin of half the sonar beam (``beam_half``); with
    beam_sin = 0 (the default) every sonar is a ray. A beam widens how discs (teammates, the
    target) are perceived; buildings are always cast along the sonar's axis."""
    x_m = st.x_m
    y_m = st.y_m
    flying = st.flying
    tx_m = st.target_m[0]
    ty_m = st.target_m[1]
    px = x_m[i]
    py = y_m[i]
    s = st.sin_h[i]
    c = st.cos_h[i]
    lx = (s - c) * SQRT_HALF
    ly = (c + s) * SQRT_HALF
    rx = (s + c) * SQRT_HALF
    ry = (c - s) * SQRT_HALF
    t0, t1, t2 = sonar_buildings_t(grid, px, py, s, c, SQRT_HALF, front_sector)
    for m in range(x_m.shape[0] + 1):
        if m < x_m.shape[0]:
            if m == i or not flying[m]:
                continue
            cx = x_m[m]
            cy = y_m[m]
        else:
            cx = tx_m
            cy = ty_m
        mx = cx - px
        my = cy - py
        if mx * mx + my * my > DISC_FAR_M2:
            continue
        t0 = _nearer_disc(t0, px, py, lx, ly, cx, cy, beam_cos, beam_sin)
        t1 = _nearer_disc(t1, px, py, s, c, cx, cy, beam_cos, beam_sin)
        t2 = _nearer_disc(t2, px, py, rx, ry, cx, cy, beam_cos, beam_sin)
    return (
        t0 if t0 <= SONAR_RANGE_M else np.inf,
        t1 if t1 <= SONAR_RANGE_M else np.inf,
        t2 if t2 <= SONAR_RANGE_M else np.inf,
    )


@kernel
def sonar_ranges_cm(grid, st, i, beam_cos=1.0, beam_sin=0.0):
    """The three ranges as DISTANCE_SENSOR carries them (whole cm; 3001 = nothing in range)."""
    t0, t1, t2 = sonar_ranges_m(grid, st, i, -1, beam_cos, beam_sin)
    return range_to_cm(t0), range_to_cm(t1), range_to_cm(t2)


# ---------------------------------------------------------------- phases 2-3 (per MAV)
@kernel(inline=True)
def move_mav(x_m, y_m, heading_rad, energy, turn_rad):
    """Phase 2: turn (already at wire precision), then fly one step; returns the new
    (x, y, heading, sin, cos, energy)."""
    h = heading_rad + turn_rad
    h = h - TWO_PI * math.floor(h / TWO_PI)
    s = math.sin(h)
    c = math.cos(h)
    return x_m + STEP_LENGTH_M * s, y_m + STEP_LENGTH_M * c, h, s, c, energy - ENERGY_PER_STEP


@kernel(inline=True)
def own_death(grid, x0_m, y0_m, x1_m, y1_m, energy):
    """Phase 3 for one MAV that moved p0 -> p1: its end reason code, or FLYING."""
    if outside_rect(x1_m, y1_m, grid.width_m, grid.height_m, 0.0):
        return EDGE
    if move_hits_building(grid, x0_m, y0_m, x1_m, y1_m):
        return BUILDING
    if energy < ENERGY_PER_STEP:
        return ENERGY
    return FLYING


@kernel(inline=True)
def fly_own(grid, k, i, st, turn_rad):
    """Phases 2-3 for MAV i (if flying) during step k: move, pay energy, own deaths. Keeps the
    position before the move in st.x0_m/st.y0_m for the collision phase. Touches MAV i's fields
    only, so a vehicle runs it for its own MAV."""
    st.x0_m[i] = st.x_m[i]
    st.y0_m[i] = st.y_m[i]
    if st.reason[i] != FLYING:
        return
    x1, y1, h, s, c, e = move_mav(st.x_m[i], st.y_m[i], st.heading_rad[i], st.energy[i], turn_rad)
    st.x_m[i] = x1
    st.y_m[i] = y1
    st.heading_rad[i] = h
    st.sin_h[i] = s
    st.cos_h[i] = c
    st.energy[i] = e
    r = own_death(grid, st.x0_m[i], st.y0_m[i], x1, y1, e)
    if r != FLYING:
        st.reason[i] = r
        st.end_step[i] = k + 1


# ---------------------------------------------------------------- phases 4-6 (span vehicles)
@kernel(inline=True)
def resolve_collisions(k, st):
    """Phase 4: teammates whose closest approach during the step is within COLLISION_DISTANCE_M
    both end with COLLISION. ``st.moved`` marks the MAVs that were flying at the start of the
    step; only those still flying after phase 3 take part. All pairs are tested first
    (into ``st.hit``)."""
    x0_m = st.x0_m
    y0_m = st.y0_m
    x_m = st.x_m
    y_m = st.y_m
    reason = st.reason
    moved = st.moved
    hit = st.hit
    n = x_m.shape[0]
    for i in range(n):
        hit[i] = False
    for i in range(n):
        if not (moved[i] and reason[i] == FLYING):
            continue
        for j in range(i + 1, n):
            if not (moved[j] and reason[j] == FLYING):
                continue
            px = x0_m[i] - x0_m[j]
            py = y0_m[i] - y0_m[j]
            vx = (x_m[i] - x0_m[i]) - (x_m[j] - x0_m[j])
            vy = (y_m[i] - y0_m[i]) - (y_m[j] - y0_m[j])
            vv = vx * vx + vy * vy
            t = 0.0
            if vv != 0.0:
                t = -(px * vx + py * vy) / vv
                if t < 0.0:
                    t = 0.0
                elif t > 1.0:
                    t = 1.0
            qx = px + t * vx
            qy = py + t * vy
            if qx * qx + qy * qy <= COLLISION_D2:
                hit[i] = True
                hit[j] = True
    for i in range(n):
        if hit[i]:
            reason[i] = COLLISION
            st.end_step[i] = k + 1


@kernel(inline=True)
def resolve_tags(k, cooperative, st):
    """Phase 5: every flying MAV whose tag fired (``st.tag_fired``) ends its flight here; a tag
    within TAG_RADIUS_M of the target counts. Updates the target's state and tagged_step."""
    tx_m = st.target_m[0]
    ty_m = st.target_m[1]
    state = st.target[TARGET_STATE]
    tagged_step = st.target[TAGGED_STEP]
    reason = st.reason
    for i in range(st.x_m.shape[0]):
        if reason[i] != FLYING or not st.tag_fired[i]:
            continue
        dx = tx_m - st.x_m[i]
        dy = ty_m - st.y_m[i]
        d = math.sqrt(dx * dx + dy * dy)
        reason[i] = TAG
        st.end_step[i] = k + 1
        st.tag_distance_m[i] = d
        if d <= TAG_RADIUS_M and state != CAPTURED:
            if not cooperative or state == TAGGED:
                state = CAPTURED
            else:
                state = TAGGED
                tagged_step = k
    if cooperative and state == TAGGED and k - tagged_step >= TAG_WINDOW_STEPS:
        state = UNTAGGED
    st.target[TARGET_STATE] = state
    st.target[TAGGED_STEP] = tagged_step


@kernel(inline=True)
def move_target(grid, k, seed, speed_m, clearance_m, st):
    """Phase 6 (evader): stop fleeing a pursuer that ended or got farther than EVADER_RELEASE_M;
    otherwise maybe detect a MAV closer than EVADER_DETECT_M; flee the pursuer along the free
    direction closest to straight away. A direction is free if the step stays in the map, crosses
    no building edge and, with ``clearance_m`` > 0, ends at least that far from every building
    edge and the map edge. Updates the target's position and fleeing_from in ``st``."""
    x_m = st.x_m
    y_m = st.y_m
    reason = st.reason
    tx_m = st.target_m[0]
    ty_m = st.target_m[1]
    fleeing_from = st.target[FLEEING_FROM]
    if fleeing_from >= 0:
        j = fleeing_from
        dx = tx_m - x_m[j]
        dy = ty_m - y_m[j]
        if reason[j] != FLYING or math.sqrt(dx * dx + dy * dy) > EVADER_RELEASE_M:
            fleeing_from = -1
    if fleeing_from < 0:
        for i in range(x_m.shape[0]):
            if reason[i] != FLYING:
                continue
            dx = tx_m - x_m[i]
            dy = ty_m - y_m[i]
            if math.sqrt(dx * dx + dy * dy) < EVADER_DETECT_M:
                if uniform01(seed, k, i, STREAM_DETECT) < EVADER_DETECT_P:
                    fleeing_from = i
                    break
    st.target[FLEEING_FROM] = fleeing_from
    if fleeing_from >= 0:
        j = fleeing_from
        away = math.atan2(tx_m - x_m[j], ty_m - y_m[j])
        for n in range(DODGE_RAD.shape[0]):
            a = away + DODGE_RAD[n]
            nx = tx_m + speed_m * math.sin(a)
            ny = ty_m + speed_m * math.cos(a)
            if outside_rect(nx, ny, grid.width_m, grid.height_m, clearance_m):
                continue
            if move_hits_building(grid, tx_m, ty_m, nx, ny):
                continue
            if clearance_m > 0.0 and point_near_building(grid, nx, ny, clearance_m):
                continue
            st.target_m[0] = nx
            st.target_m[1] = ny
            return


@kernel(inline=True)
def any_flying(reason):
    for i in range(reason.shape[0]):
        if reason[i] == FLYING:
            return True
    return False


# ---------------------------------------------------------------- state 0, phases 4-6, the end
# Not inlined (a call, once per episode), and for a reason: inlined into the evaluator's episode
# kernel after the controller's ``prepare`` (a numba overload inlined at the typed level), its
# writes through the record's fields were dropped as dead code: the episode started from zeros.
# A call's writes are the callee's side effects, which no pass of the caller removes.
@kernel
def initial_state(st, starts, tx_m, ty_m):
    """State 0 into ``st`` (every field): each MAV from its start pose (``starts`` (N, 3):
    x_m, y_m, heading_rad), the heading brought into [0, 2π), full energy, flying; the target
    untagged at (tx_m, ty_m), fleeing nobody; no turn, no tag. The batch evaluator, ``Episode``,
    the vehicle and the arbiter all start here."""
    for i in range(starts.shape[0]):
        st.x_m[i] = starts[i, 0]
        st.y_m[i] = starts[i, 1]
        h = starts[i, 2]
        h = h - TWO_PI * math.floor(h / TWO_PI)
        st.heading_rad[i] = h
        st.sin_h[i] = math.sin(h)
        st.cos_h[i] = math.cos(h)
        st.energy[i] = ENERGY_START
        st.reason[i] = FLYING
        st.end_step[i] = 0
        st.tag_distance_m[i] = np.nan
        st.flying[i] = True
        st.turn_rad[i] = 0.0
        st.tag_fired[i] = False
        st.x0_m[i] = st.x_m[i]
        st.y0_m[i] = st.y_m[i]
        st.moved[i] = False
        st.hit[i] = False
    st.target_m[0] = tx_m
    st.target_m[1] = ty_m
    st.target[TARGET_STATE] = UNTAGGED
    st.target[TAGGED_STEP] = -1
    st.target[FLEEING_FROM] = -1


@kernel(inline=True)
def resolve_step(grid, rules, k, seed, st):
    """Phases 4-6 of step k, once every MAV has run phases 2-3 (``fly_own``): teammate
    collisions, tags and capture (``st.tag_fired``), the evader's move
    (``rules.evader_speed_m`` > 0 and not captured). The batch world (``world_step``) and the
    swarm's arbiter both call this. ``st.moved``: the MAVs flying at the start of the step.
    Returns whether the episode is over (captured, or nobody flying)."""
    resolve_collisions(k, st)
    resolve_tags(k, rules.cooperative, st)
    if rules.evader_speed_m > 0.0 and st.target[TARGET_STATE] != CAPTURED:
        move_target(grid, k, seed, rules.evader_speed_m, rules.evader_clearance_m, st)
    return st.target[TARGET_STATE] == CAPTURED or not any_flying(st.reason)


@kernel  # not inlined, as initial_state: once per episode, and a call's writes cannot be dropped
def end_flights(k, st):
    """The episode ended at state k (captured, nobody flying, the step limit, or stopped): a
    flight still going ends there, having flown k steps (its reason stays FLYING)."""
    for i in range(st.reason.shape[0]):
        if st.reason[i] == FLYING:
            st.end_step[i] = k


# ---------------------------------------------------------------- one whole step
@kernel(inline=True)
def world_step(grid, rules, k, seed, st):
    """Phases 2-6 of step k for one episode, given each MAV's turn (``st.turn_rad``, already at
    wire precision) and tag (``st.tag_fired``); ``rules``: ``sitl.world_rules.WorldRules``.
    Returns whether the episode is over."""
    for i in range(st.x_m.shape[0]):
        st.moved[i] = st.reason[i] == FLYING
        fly_own(grid, k, i, st, st.turn_rad[i])
    return resolve_step(grid, rules, k, seed, st)


# ---------------------------------------------------------------- the trace schema
class TraceArrays(NamedTuple):
    """Per-step record of S episodes of N MAVs, T = MAX_STEPS + 1 slots (``trace_arrays``)."""

    pos_m: np.ndarray  # (S, T, N, 2) float64 m
    heading_rad: np.ndarray  # (S, T, N)
    reason: np.ndarray  # (S, T, N) int8: end reason as of that state (FLYING while flying)
    ranges_cm: np.ndarray  # (S, T, N, 3) int32: sonar left/front/right sensed at step k
    turn_rad: np.ndarray  # (S, T, N): applied turn (after the wire round trip)
    tag: np.ndarray  # (S, T, N) bool: the tag fired at step k (after the tag trigger)
    target_m: np.ndarray  # (S, T, 2)
    target_state: np.ndarray  # (S, T) int8
    signal: np.ndarray  # (S, T, N, K): the signals sent at step k, at wire precision (K = 0: none)

    @classmethod
    def empty(cls, episodes: int, n: int, signals: int = 0) -> "TraceArrays":
        return trace_arrays(episodes, n, signals)


# Trace fields that exist only with signals on: a file of a world without them (the arbiter's
# trace.npz) leaves them out, so that its bytes and keys are those of a world before signals.
SIGNAL_TRACE_FIELDS = ("signal",)


def trace_arrays(episodes: int, n: int, signals: int = 0) -> TraceArrays:
    """Zeroed per-step record of ``episodes`` episodes of N MAVs: the one trace schema (the
    evaluator's ``Trace``, the arbiter's trace.npz, the ground station's record). State slots
    k = 0..steps hold state k (``trace_state``); step slots k = 0..steps-1 hold what was sensed
    and decided at step k; ``signals`` = K channels of ``signal`` (0: an empty last axis)."""
    s, t = episodes, MAX_STEPS + 1
    return TraceArrays(
        pos_m=np.zeros((s, t, n, 2)),
        heading_rad=np.zeros((s, t, n)),
        reason=np.zeros((s, t, n), np.int8),
        ranges_cm=np.zeros((s, t, n, 3), np.int32),
        turn_rad=np.zeros((s, t, n)),
        tag=np.zeros((s, t, n), np.bool_),
        target_m=np.zeros((s, t, 2)),
        target_state=np.zeros((s, t), np.int8),
        signal=np.zeros((s, t, n, int(signals))),
    )


TRACE_FIELDS = TraceArrays._fields


@kernel
def trace_state(s, k, st, tr):
    """State k of ``st`` into the state fields of episode slot ``s`` of ``tr`` (``TraceArrays``)."""
    for i in range(st.x_m.shape[0]):
        tr.pos_m[s, k, i, 0] = st.x_m[i]
        tr.pos_m[s, k, i, 1] = st.y_m[i]
        tr.heading_rad[s, k, i] = st.heading_rad[i]
        tr.reason[s, k, i] = st.reason[i]
    tr.target_m[s, k, 0] = st.target_m[0]
    tr.target_m[s, k, 1] = st.target_m[1]
    tr.target_state[s, k] = st.target[TARGET_STATE]


# ---------------------------------------------------------------- plain-Python driver
class Episode:
    """One episode for Python callers (tests, scripted steering). Same functions as the batch
    evaluator; turns are taken *before* the steering wire round trip, as an autopilot computes them.
    The world keys come as ``world`` (``sitl.settings.WorldSettings``; its map is ``grid``'s) or as
    keywords of ``WorldSettings.of``. The state is ``st`` (``sitl.state.EpisodeState``); its
    fields are also attributes of the episode (``ep.x_m``, ``ep.reason``, ``ep.state``, ...)."""

    def __init__(
        self, grid: MapGrid, seed: int, target_xy, starts, *, world: WorldSettings | None = None, **keys
    ):
        starts = np.ascontiguousarray(starts, dtype=np.float64)
        self.grid = grid
        self.seed = np.uint64(seed)
        self.world = world if world is not None else WorldSettings.of(**keys)
        self.rules = self.world.rules()
        self.st = episode_state(starts.shape[0])
        initial_state(self.st, starts, float(target_xy[0]), float(target_xy[1]))
        self.k = 0
        self.over = False

    @classmethod
    def for_map(cls, map_name_or_data, seed: int, target_xy=None, starts=None, **kw) -> "Episode":
        from maps.loader import load_map
        from sitl.scenario import default_starts, place_target

        m = load_map(map_name_or_data) if isinstance(map_name_or_data, str) else map_name_or_data
        tgt = place_target(m, seed) if target_xy is None else target_xy
        st = default_starts(m) if starts is None else starts
        return cls(build_grid(m), seed, tgt, st, **kw)

    def __getattr__(self, name: str):
        # The record's fields and values (x_m, reason, tx_m, fleeing_from, ...), read through the
        # episode.
        st = self.__dict__.get("st")
        if st is not None and name != "target" and hasattr(st, name) and not name.startswith("_"):
            return getattr(st, name)
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    @property
    def state(self) -> int:
        return self.st.target_state

    @property
    def cooperative(self) -> bool:
        return self.world.cooperative

    @property
    def flying(self) -> np.ndarray:
        return self.st.reason == FLYING

    def sonar_cm(self, i: int) -> np.ndarray:
        r, st = self.rules, self.st
        np.equal(st.reason, FLYING, out=st.flying)
        return np.array(sonar_ranges_cm(self.grid, st, i, r.beam_cos, r.beam_sin), dtype=np.int64)

    def step(self, turns_rad, tags) -> None:
        if self.over:
            raise RuntimeError("the episode is over")
        st = self.st
        st.turn_rad[:] = [turn_roundtrip_rad(float(t)) for t in turns_rad]
        st.tag_fired[:] = np.asarray(tags, dtype=np.bool_)
        self.over = bool(world_step(self.grid, self.rules, self.k, self.seed, st))
        self.k += 1
        if self.over:
            end_flights(self.k, st)

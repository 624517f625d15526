"""The batch evaluator: world model + network + input encoding over many episodes at once.

One numba kernel runs each episode start to finish in a parallel loop over episodes (threads
share nothing but read-only inputs), so an episode's result never depends on the batch it is in
or on the thread count. Each step is the contract of ``docs/MODEL.md``: sense (wire round trip,
sonar in cm) -> controller -> steering wire round trip -> ``sitl.world.world_step``. The
controller is a part (``autopilot.controller``): the kernel calls only its generic ``alloc``,
``prepare`` and ``step``, and numba compiles one kernel per controller (the paper's network,
``feedforward``, by default).

Episodes are team-major: with T teams and ``tests`` seeds, episode e = team * tests + test and
every team sees the same seeds (the same target placements and random draws).
"""

import math
from dataclasses import dataclass

import numba as nb
import numpy as np

from autopilot import controller as ctl
from autopilot.controller import Controller, make_controller
from autopilot.inputs import encode_inputs, teammate_nearby
from autopilot.network import decide, layout_for, padded_team, tag_fires
from evolve.stats import EpisodeStats
from maps.jit import kernel, parallel_kernel
from maps.mapdata import MapData
from maps.wire import heading_roundtrip_rad, position_roundtrip_m, range_to_cm, turn_roundtrip_rad
from sitl.geometry import MapGrid, build_grid, heading_sector
from sitl.params import FLYING, MAX_STEPS, TAGGED, UNTAGGED
from sitl.scenario import default_starts, place_target
from sitl.settings import WorldSettings
from sitl.world import end_flights, initial_state, sonar_ranges_m, trace_arrays, trace_state, world_step

TWO_PI = 2.0 * math.pi
PARALLEL_CHUNK = 4  # episodes per work item of the parallel loop


@kernel
def _episode(
    grid,
    rules,
    genome,
    seed,
    tx0,
    ty0,
    starts,
    spec,
    out_reason,
    out_end_step,
    out_end_pos,
    out_energy,
    out_tagdist,
    tr_slot,
    tr_pos,
    tr_heading,
    tr_reason,
    tr_ranges,
    tr_turn,
    tr_tag,
    tr_target,
    tr_tstate,
    fs,
    flags,
    cstate,
    inp,
    o0s,
    o1s,
    row_mav,
):
    """Run one episode to its end; returns (steps, target state, tx, ty). ``rules``: the world
    settings as the kernels read them (``sitl.settings.WorldRules``: cooperative, the evader's
    speed and clearance, the sonar beam, the tag trigger). Trace arrays are written at index
    ``tr_slot`` when it is >= 0. ``spec`` and ``cstate``: the controller's constants and its
    arrays (``autopilot.controller.alloc``). Scratch (no allocation in a kernel):
    fs float64 (11, N), flags bool (5, N), and for the controller's step inp (M, n_in) (zeros),
    o0s, o1s (M,) and row_mav (M,) int64 (the MAV of each row: only flying MAVs get one), with
    M = padded_team(N)."""
    n = starts.shape[0]
    lat0 = grid.origin_lat_deg
    lon0 = grid.origin_lon_deg
    cooperative = rules.cooperative
    ctl.prepare(spec, genome, cstate)
    x = fs[0]
    y = fs[1]
    hd = fs[2]
    sh = fs[3]
    ch = fs[4]
    energy = fs[5]
    xw = fs[6]
    yw = fs[7]
    turns = fs[8]
    x0 = fs[9]
    y0 = fs[10]
    flying = flags[0]
    tags = flags[1]
    moved = flags[2]
    hit = flags[3]
    prev_high = flags[4]  # each MAV's tag output at its previous step (rising trigger)
    reason = out_reason
    end_step = out_end_step
    tagdist = out_tagdist
    initial_state(starts, x, y, hd, sh, ch, energy, reason, end_step, tagdist)
    for i in range(n):
        turns[i] = 0.0
        tags[i] = False
        prev_high[i] = True  # no previous output: counted as high, so rising cannot fire at step 0
    tx = tx0
    ty = ty0
    state = UNTAGGED
    tagged_step = -1
    fleeing = -1
    k = 0
    while True:
        # Phase 1: sense and decide, from state k, through the wire.
        for i in range(n):
            flying[i] = reason[i] == FLYING
            if flying[i]:
                xw[i], yw[i] = position_roundtrip_m(x[i], y[i], lat0, lon0)
        txw, tyw = position_roundtrip_m(tx, ty, lat0, lon0)
        rows = 0
        for i in range(n):
            if not flying[i]:
                tags[i] = False
                continue
            m0, m1, m2 = sonar_ranges_m(
                grid, i, x, y, sh, ch, flying, tx, ty, heading_sector(hd[i]), rules.beam_cos, rules.beam_sin
            )
            r0 = range_to_cm(m0)
            r1 = range_to_cm(m1)
            r2 = range_to_cm(m2)
            near = cooperative and teammate_nearby(i, xw, yw, flying)
            encode_inputs(
                xw[i],
                yw[i],
                heading_roundtrip_rad(hd[i]),
                sh[i],
                ch[i],
                txw,
                tyw,
                r0,
                r1,
                r2,
                grid.diagonal_m,
                cooperative,
                state == TAGGED,
                near,
                inp[rows],
            )
            row_mav[rows] = i
            rows += 1
            if tr_slot >= 0:
                tr_ranges[tr_slot, k, i, 0] = r0
                tr_ranges[tr_slot, k, i, 1] = r1
                tr_ranges[tr_slot, k, i, 2] = r2
        # The flying MAVs' controllers at once, one row each.
        ctl.step(spec, cstate, rows, row_mav, inp, o0s, o1s)
        for r in range(rows):
            i = row_mav[r]
            turn, high = decide(o0s[r], o1s[r])
            tag = tag_fires(high, prev_high[i], rules.tag_rising)
            prev_high[i] = high
            turns[i] = turn_roundtrip_rad(turn)
            tags[i] = tag
            if tr_slot >= 0:
                tr_turn[tr_slot, k, i] = turns[i]
                tr_tag[tr_slot, k, i] = tag
        if tr_slot >= 0:
            trace_state(
                tr_slot,
                k,
                x,
                y,
                hd,
                reason,
                tx,
                ty,
                state,
                tr_pos,
                tr_heading,
                tr_reason,
                tr_target,
                tr_tstate,
            )
        # Phases 2-6.
        tx, ty, state, tagged_step, fleeing, over = world_step(
            grid,
            rules,
            k,
            seed,
            x,
            y,
            hd,
            sh,
            ch,
            energy,
            reason,
            end_step,
            tagdist,
            turns,
            tags,
            x0,
            y0,
            moved,
            hit,
            tx,
            ty,
            state,
            tagged_step,
            fleeing,
        )
        k += 1
        if over or k >= MAX_STEPS:
            break
    end_flights(k, reason, end_step)
    for i in range(n):
        out_end_pos[i, 0] = x[i]
        out_end_pos[i, 1] = y[i]
        out_energy[i] = energy[i]
    if tr_slot >= 0:
        trace_state(
            tr_slot, k, x, y, hd, reason, tx, ty, state, tr_pos, tr_heading, tr_reason, tr_target, tr_tstate
        )
    return k, state, tx, ty


@parallel_kernel
def _run_batch(
    grid,
    rules,
    genomes,
    team_of,
    seeds,
    targets,
    starts,
    spec,
    n_in,
    m_pad,
    o_reason,
    o_end_step,
    o_end_pos,
    o_energy,
    o_tagdist,
    o_tstate,
    o_tpos,
    o_steps,
    trace_slot,
    tr_pos,
    tr_heading,
    tr_reason,
    tr_ranges,
    tr_turn,
    tr_tag,
    tr_target,
    tr_tstate,
):
    n = starts.shape[0]
    for e in nb.prange(seeds.shape[0]):
        fs = np.empty((11, n))
        flags = np.empty((5, n), dtype=np.bool_)
        cstate = ctl.alloc(spec, n, m_pad)
        inp = np.zeros((m_pad, n_in))
        row_mav = np.empty(m_pad, dtype=np.int64)
        o0s = np.empty(m_pad)
        o1s = np.empty(m_pad)
        k, state, tx, ty = _episode(
            grid,
            rules,
            genomes[team_of[e]],
            seeds[e],
            targets[e, 0],
            targets[e, 1],
            starts,
            spec,
            o_reason[e],
            o_end_step[e],
            o_end_pos[e],
            o_energy[e],
            o_tagdist[e],
            trace_slot[e],
            tr_pos,
            tr_heading,
            tr_reason,
            tr_ranges,
            tr_turn,
            tr_tag,
            tr_target,
            tr_tstate,
            fs,
            flags,
            cstate,
            inp,
            o0s,
            o1s,
            row_mav,
        )
        o_steps[e] = k
        o_tstate[e] = state
        o_tpos[e, 0] = tx
        o_tpos[e, 1] = ty


_PLUGIN_BATCH = None


def _batch_kernel(spec):
    """``_run_batch`` for a built-in controller (cached); for a plugin, uncached copies of it and
    of ``_episode`` (``autopilot.controller``, "Caching")."""
    global _PLUGIN_BATCH
    if ctl.is_built_in(spec):
        return _run_batch
    if _PLUGIN_BATCH is None:
        _PLUGIN_BATCH = ctl.uncached(_run_batch, _episode=ctl.uncached(_episode))
    return _PLUGIN_BATCH


@dataclass
class Trace:
    """Per-step record of traced episodes (S of them), T = MAX_STEPS + 1 state slots: the fields
    of ``sitl.world.trace_arrays`` (the one trace schema). State slots k = 0..steps hold state k;
    step slots k = 0..steps-1 hold what was sensed and decided at step k. Beyond an episode's
    ``steps`` the arrays hold zeros."""

    pos_m: np.ndarray  # (S, T, N, 2) float64
    heading_rad: np.ndarray  # (S, T, N)
    reason: np.ndarray  # (S, T, N) int8, end reason as of that state (FLYING while flying)
    ranges_cm: np.ndarray  # (S, T, N, 3) int32: sonar left/front/right sensed at step k
    turn_rad: np.ndarray  # (S, T, N): applied turn (after the wire round trip)
    tag: np.ndarray  # (S, T, N) bool: the tag fired at step k (after the tag trigger)
    target_m: np.ndarray  # (S, T, 2)
    target_state: np.ndarray  # (S, T) int8

    @classmethod
    def empty(cls, s: int, n: int) -> "Trace":
        return cls(**trace_arrays(s, n))


class BatchEvaluator:
    """Evaluates genomes in one world (``sitl.settings.WorldSettings``). ``evaluate`` is the hot path.

    ``world``: the settings, or a loaded map with the world keys as keywords
    (``WorldSettings.of``: ``cooperative=True``, ``evader_divisor=3.0``, ...). The team is
    ``world.team_size`` MAVs at ``default_starts``; ``team_size`` or ``starts`` given override it
    (and ``self.world`` then says so)."""

    def __init__(
        self,
        world: WorldSettings | MapData,
        *,
        n_hidden: int | None = None,
        team_size: int | None = None,
        starts: np.ndarray | None = None,
        controller: Controller | str = "feedforward",
        **keys,
    ):
        if isinstance(world, WorldSettings):
            if keys:
                raise TypeError(f"BatchEvaluator: give the world keys in the settings, not as {sorted(keys)}")
        else:
            world = WorldSettings.of(world, **keys)
        if starts is not None:
            team_size = len(starts)
        if team_size is not None and team_size != world.team_size:  # the settings say what flew
            world = world.replace(team_size=team_size)
        self.world = world
        self.rules = world.rules()
        self.map_data = world.load_map()
        self.grid: MapGrid = build_grid(self.map_data)
        lay = layout_for(world.cooperative, n_hidden)
        self.controller: Controller = (
            make_controller(controller, lay.n_in, lay.n_hidden) if isinstance(controller, str) else controller
        )
        if self.controller.n_in != lay.n_in:
            raise ValueError(
                f"{self.controller.describe()} takes {self.controller.n_in} inputs; "
                f"{'cooperative' if world.cooperative else 'individual'} mode gives {lay.n_in}"
            )
        self.layout = self.controller  # genome_length, neuron_slices, describe
        self.starts = np.ascontiguousarray(
            default_starts(self.map_data, world.team_size) if starts is None else starts, dtype=np.float64
        )
        self.team_size = self.starts.shape[0]
        self._targets: dict[int, tuple[float, float]] = {}

    @property
    def cooperative(self) -> bool:
        return self.world.cooperative

    def target_for_seed(self, seed: int) -> tuple[float, float]:
        t = self._targets.get(int(seed))
        if t is None:
            t = self._targets[int(seed)] = place_target(self.map_data, int(seed))
        return t

    def evaluate(
        self, genomes: np.ndarray, seeds, *, targets: np.ndarray | None = None, trace_episodes=()
    ) -> tuple[EpisodeStats, Trace | None]:
        """Run every team of ``genomes`` (T, G) on every seed of ``seeds`` (tests,): E = T * tests
        episodes, team-major. ``targets`` (tests, 2) overrides the seeds' placements.
        ``trace_episodes``: episode indices to record step by step (returned Trace, in that order)."""
        genomes = np.ascontiguousarray(np.atleast_2d(genomes), dtype=np.float64)
        if genomes.shape[1] != self.layout.genome_length:
            raise ValueError(
                f"genomes have {genomes.shape[1]} genes; layout {self.layout.describe()} "
                f"needs {self.layout.genome_length}"
            )
        seeds = np.asarray(seeds, dtype=np.uint64).ravel()
        n_teams, tests, n = genomes.shape[0], seeds.shape[0], self.team_size
        e_count = n_teams * tests
        if targets is None:
            targets = np.array([self.target_for_seed(int(s)) for s in seeds], dtype=np.float64).reshape(
                tests, 2
            )
        targets = np.asarray(targets, dtype=np.float64).reshape(tests, 2)
        team_of = np.repeat(np.arange(n_teams, dtype=np.int64), tests)
        ep_seeds = np.tile(seeds, n_teams)
        ep_targets = np.ascontiguousarray(np.tile(targets, (n_teams, 1)))
        trace_slot = np.full(e_count, -1, dtype=np.int64)
        for s, e in enumerate(trace_episodes):
            trace_slot[int(e)] = s
        trace = Trace.empty(len(trace_episodes), n) if len(trace_episodes) else Trace.empty(0, n)
        o_reason = np.zeros((e_count, n), np.int8)
        o_end_step = np.zeros((e_count, n), np.int32)
        o_end_pos = np.zeros((e_count, n, 2))
        o_energy = np.zeros((e_count, n))
        o_tagdist = np.zeros((e_count, n))
        o_tstate = np.zeros(e_count, np.int8)
        o_tpos = np.zeros((e_count, 2))
        o_steps = np.zeros(e_count, np.int32)
        # Episodes differ in length by 100x: small dynamic chunks keep both threads busy (numba's
        # default static split can leave one thread idle for a large part of a generation).
        previous = nb.set_parallel_chunksize(PARALLEL_CHUNK)
        try:
            _batch_kernel(self.controller.spec)(
                self.grid,
                self.rules,
                genomes,
                team_of,
                ep_seeds,
                ep_targets,
                self.starts,
                self.controller.spec,
                self.controller.n_in,
                padded_team(n),
                o_reason,
                o_end_step,
                o_end_pos,
                o_energy,
                o_tagdist,
                o_tstate,
                o_tpos,
                o_steps,
                trace_slot,
                trace.pos_m,
                trace.heading_rad,
                trace.reason,
                trace.ranges_cm,
                trace.turn_rad,
                trace.tag,
                trace.target_m,
                trace.target_state,
            )
        finally:
            nb.set_parallel_chunksize(previous)
        start_d = np.hypot(
            self.starts[None, :, 0] - ep_targets[:, None, 0], self.starts[None, :, 1] - ep_targets[:, None, 1]
        )
        end_d = np.hypot(o_end_pos[..., 0] - o_tpos[:, None, 0], o_end_pos[..., 1] - o_tpos[:, None, 1])
        stats = EpisodeStats(
            end_reason=o_reason,
            end_step=o_end_step,
            end_pos_m=o_end_pos,
            energy_left=o_energy,
            tag_distance_m=o_tagdist,
            start_distance_m=start_d,
            end_distance_m=end_d,
            target_state=o_tstate,
            target_pos_m=o_tpos,
            steps=o_steps,
            diagonal_m=self.grid.diagonal_m,
        )
        return stats, (trace if len(trace_episodes) else None)

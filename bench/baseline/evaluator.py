# Frozen copy of evolve/evaluator.py as of commit a014901 (before issue 18): bench/world.py's baseline kernel, timed
# beside today's in one run. Not the model: edit sitl/ and evolve/, never this file.
"""The batch evaluator: world model + network + input encoding over many episodes at once.

One numba kernel runs each episode start to finish in a parallel loop over episodes (threads
share nothing but read-only inputs), so an episode's result never depends on the batch it is in
or on the thread count. Each step is the contract of ``docs/MODEL.md``: sense (the sensors'
impairments, ``sitl.sensors``, then the wire round trip, sonar in cm; with signals, what the
teammates sent at the step before, ``autopilot.signals``) -> the sensor link (``sitl.link_loss``)
-> controller -> steering wire round trip (and its signals at one byte) -> the command link ->
``sitl.world.world_step``. The controller is a part (``autopilot.controller``):
the kernel calls only its generic ``alloc``, ``prepare`` and ``step``, and numba compiles one
kernel per controller (the paper's network, ``feedforward``, by default).

Episodes are team-major: with T teams and ``tests`` seeds, episode e = team * tests + test and
every team sees the same seeds (the same target placements and random draws).
"""

import math
from typing import NamedTuple

import numba as nb
import numpy as np

from autopilot import controller as ctl
from autopilot.controller import Controller, make_controller
from autopilot.inputs import encode_inputs, teammate_nearby
from autopilot.network import decide, layout_for, padded_team, tag_fires
from autopilot.signals import heard_signals
from bench.baseline.geometry import MapGrid, build_grid, heading_sector
from bench.baseline.world import (
    TraceArrays,
    end_flights,
    initial_state,
    sonar_ranges_m,
    trace_state,
    world_step,
)
from evolve.stats import EpisodeStats
from maps.jit import allocating_kernel, kernel, parallel_kernel
from maps.mapdata import MapData
from maps.wire import (
    heading_roundtrip_rad,
    position_roundtrip_m,
    range_to_cm,
    signal_roundtrip,
    turn_roundtrip_rad,
)
from sitl.link_loss import command_delivered, command_link_on, link_state, sensor_delivered, sensor_link_on
from sitl.params import FLYING, MAX_STEPS, TAGGED
from sitl.scenario import default_starts, place_target
from sitl.sensors import compass_heading_rad, gps_fix_m, sonar_reading_cm
from sitl.settings import WorldSettings
from sitl.state import TARGET_STATE, episode_state

TWO_PI = 2.0 * math.pi
PARALLEL_CHUNK = 4  # episodes per work item of the parallel loop


class Decide(NamedTuple):
    """The evaluator's own per-episode scratch for phase 1 (sense and decide), beside the
    episode's ``sitl.state.EpisodeState``; M = padded_team(N) rows for the controller's step."""

    xw_m: np.ndarray  # (N,) each MAV's position after the wire round trip (its inputs' view)
    yw_m: np.ndarray  # (N,)
    prev_high: np.ndarray  # (N,) bool: each MAV's tag output at its previous step (rising trigger)
    inp: np.ndarray  # (M, n_in) the controller's inputs, one row per flying MAV (zeros past them)
    out0: np.ndarray  # (M,) its outputs
    out1: np.ndarray  # (M,)
    row_mav: np.ndarray  # (M,) int64: the MAV of each row
    sent: np.ndarray  # (N, K) the signals each MAV sent at its last step, at wire precision (K = 0: none)


class Outcomes(NamedTuple):
    """What ``_run_batch`` keeps of each episode e (row e of each array)."""

    reason: np.ndarray  # (E, N) int8
    end_step: np.ndarray  # (E, N) int32
    end_pos_m: np.ndarray  # (E, N, 2)
    energy: np.ndarray  # (E, N)
    tag_distance_m: np.ndarray  # (E, N)
    target_state: np.ndarray  # (E,) int8
    target_pos_m: np.ndarray  # (E, 2)
    steps: np.ndarray  # (E,) int32


@allocating_kernel
def _decide_scratch(n, m_pad, n_in, n_sig):
    return Decide(
        np.zeros(n),
        np.zeros(n),
        np.zeros(n, dtype=np.bool_),
        np.zeros((m_pad, n_in)),
        np.zeros(m_pad),
        np.zeros(m_pad),
        np.zeros(m_pad, dtype=np.int64),
        np.zeros((n, n_sig)),
    )


@kernel
def _episode(
    grid, rules, genome, seed, target_xy, starts, spec, cstate, st, dec, ln, tr_slot, tr, ovr, ovr_slot
):
    """Run one episode in ``st`` (``sitl.state.EpisodeState``, any content) from state 0 to its
    end; returns its steps. ``rules``: the world settings as the kernels read them
    (``sitl.settings.WorldRules``: cooperative, the evader's speed and clearance, the sonar beam,
    the tag trigger). ``spec`` and ``cstate``: the controller's constants and its arrays
    (``autopilot.controller.alloc``); ``dec``: ``Decide`` scratch (no allocation in a kernel);
    ``ln``: the link's messages (``sitl.link_loss.LinkState``, read only with a link impairment on).
    Trace arrays ``tr`` (``sitl.world.TraceArrays``) are written at index ``tr_slot`` when it
    is >= 0. ``ovr_slot`` >= 0 (a study's ablation, ``BatchEvaluator.evaluate`` ``sent_override``):
    at step k each MAV hears the signal rule applied to ``ovr[ovr_slot, k - 1]`` (N, K) in place
    of what its teammates sent at step k - 1; -1 (always, outside the study): what they sent."""
    n = starts.shape[0]
    lat0 = grid.origin_lat_deg
    lon0 = grid.origin_lon_deg
    cooperative = rules.cooperative
    sensor_link = sensor_link_on(rules)
    command_link = command_link_on(rules)
    ctl.prepare(spec, genome, cstate)
    x = st.x_m
    y = st.y_m
    hd = st.heading_rad
    sh = st.sin_h
    ch = st.cos_h
    reason = st.reason
    flying = st.flying
    turns = st.turn_rad
    tags = st.tag_fired
    xw = dec.xw_m
    yw = dec.yw_m
    prev_high = dec.prev_high
    inp = dec.inp
    row_mav = dec.row_mav
    initial_state(st, starts, target_xy[0], target_xy[1])
    for i in range(n):
        prev_high[i] = True  # no previous output: counted as high, so rising cannot fire at step 0
    # Signals (autopilot.signals): nothing is heard at step 0.
    sent = dec.sent
    n_sig = sent.shape[1]
    n_base = inp.shape[1] - n_sig
    for i in range(n):
        for c in range(n_sig):
            sent[i, c] = 0.0
    k = 0
    while True:
        # Phase 1: sense and decide, from state k, through the wire.
        tx = st.target_m[0]
        ty = st.target_m[1]
        tagged = st.target[TARGET_STATE] == TAGGED
        for i in range(n):
            flying[i] = reason[i] == FLYING
            if flying[i]:
                # The GPS fix (sitl.sensors; the true position when its impairments are off).
                gx, gy = gps_fix_m(rules, seed, k, i, x[i], y[i])
                xw[i], yw[i] = position_roundtrip_m(gx, gy, lat0, lon0)
        txw, tyw = position_roundtrip_m(tx, ty, lat0, lon0)
        rows = 0
        for i in range(n):
            if not flying[i]:
                tags[i] = False
                continue
            m0, m1, m2 = sonar_ranges_m(grid, st, i, heading_sector(hd[i]), rules.beam_cos, rules.beam_sin)
            r0 = sonar_reading_cm(rules, seed, k, i, 0, range_to_cm(m0))
            r1 = sonar_reading_cm(rules, seed, k, i, 1, range_to_cm(m1))
            r2 = sonar_reading_cm(rules, seed, k, i, 2, range_to_cm(m2))
            near = cooperative and teammate_nearby(i, xw, yw, flying)
            sin_hint = sh[i]
            cos_hint = ch[i]
            h_compass = hd[i]
            if rules.compass_sigma_rad > 0.0:  # the bearing's hint must be near the reported heading
                h_compass = compass_heading_rad(rules, seed, k, i, hd[i])
                sin_hint = math.sin(h_compass)
                cos_hint = math.cos(h_compass)
            own_x, own_y, q0, q1, q2 = xw[i], yw[i], r0, r1, r2
            if sensor_link:  # the message the autopilot holds (sitl.link_loss): maybe an older one
                own_x, own_y, h_compass, q0, q1, q2 = sensor_delivered(
                    rules, seed, k, i, ln, own_x, own_y, h_compass, r0, r1, r2
                )
                sin_hint = math.sin(h_compass)
                cos_hint = math.cos(h_compass)
                if cooperative:  # its own position as held, the teammates' as broadcast now
                    now_x, now_y = xw[i], yw[i]
                    xw[i], yw[i] = own_x, own_y
                    near = teammate_nearby(i, xw, yw, flying)
                    xw[i], yw[i] = now_x, now_y
            encode_inputs(
                own_x,
                own_y,
                heading_roundtrip_rad(h_compass),
                sin_hint,
                cos_hint,
                txw,
                tyw,
                q0,
                q1,
                q2,
                grid.diagonal_m,
                cooperative,
                tagged,
                near,
                inp[rows],
            )
            if n_sig:  # what the teammates flying now sent at step k - 1
                if ovr_slot >= 0 and k > 0:  # the ablation's stand-in for it (off by default)
                    heard_signals(
                        i, ovr[ovr_slot, k - 1], flying, xw, yw, rules.signal_range_m, inp[rows], n_base
                    )
                else:
                    heard_signals(i, sent, flying, xw, yw, rules.signal_range_m, inp[rows], n_base)
            row_mav[rows] = i
            rows += 1
            if tr_slot >= 0:
                tr.ranges_cm[tr_slot, k, i, 0] = r0
                tr.ranges_cm[tr_slot, k, i, 1] = r1
                tr.ranges_cm[tr_slot, k, i, 2] = r2
        # The flying MAVs' controllers at once, one row each.
        ctl.step(spec, cstate, rows, row_mav, inp, dec.out0, dec.out1)
        for r in range(rows):
            i = row_mav[r]
            turn, high = decide(dec.out0[r], dec.out1[r])
            tag = tag_fires(high, prev_high[i], rules.tag_rising)
            prev_high[i] = high
            turns[i] = turn_roundtrip_rad(turn)
            tags[i] = tag
            if n_sig:  # what MAV i sends at step k, at wire precision
                ctl.read_signals(spec, cstate, r, sent[i])
                for c in range(n_sig):
                    sent[i, c] = signal_roundtrip(sent[i, c])
                    if tr_slot >= 0:
                        tr.signal[tr_slot, k, i, c] = sent[i, c]
            if command_link:  # the command the vehicle applies (sitl.link_loss): maybe an older one
                turns[i], tags[i] = command_delivered(rules, seed, k, i, ln, turns[i], tag)
            if tr_slot >= 0:
                tr.turn_rad[tr_slot, k, i] = turns[i]
                tr.tag[tr_slot, k, i] = tags[i]
        if tr_slot >= 0:
            trace_state(tr_slot, k, st, tr)
        # Phases 2-6.
        over = world_step(grid, rules, k, seed, st)
        k += 1
        if over or k >= MAX_STEPS:
            break
    end_flights(k, st)
    if tr_slot >= 0:
        trace_state(tr_slot, k, st, tr)
    return k


@kernel
def _store_outcome(e, k, st, out):
    """Episode e's end (state k in ``st``) into row e of ``out`` (``Outcomes``)."""
    for i in range(st.x_m.shape[0]):
        out.reason[e, i] = st.reason[i]
        out.end_step[e, i] = st.end_step[i]
        out.end_pos_m[e, i, 0] = st.x_m[i]
        out.end_pos_m[e, i, 1] = st.y_m[i]
        out.energy[e, i] = st.energy[i]
        out.tag_distance_m[e, i] = st.tag_distance_m[i]
    out.target_state[e] = st.target[TARGET_STATE]
    out.target_pos_m[e, 0] = st.target_m[0]
    out.target_pos_m[e, 1] = st.target_m[1]
    out.steps[e] = k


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
    out,
    trace_slot,
    tr,
    ovr,
    ovr_slot,
):
    # Every array an episode writes is allocated here, in the loop body, by calls to jitted
    # functions (one record per episode, never shared between threads); the phase functions
    # run inside _episode and _store_outcome, never in this body (see sitl/state.py, "Why this
    # form").
    n = starts.shape[0]
    for e in nb.prange(seeds.shape[0]):
        st = episode_state(n)
        dec = _decide_scratch(n, m_pad, n_in, rules.signals)
        cstate = ctl.alloc(spec, n, m_pad)
        ln = link_state(n, rules.sensor_link_delay_steps, rules.command_link_delay_steps)
        k = _episode(
            grid,
            rules,
            genomes[team_of[e]],
            seeds[e],
            targets[e],
            starts,
            spec,
            cstate,
            st,
            dec,
            ln,
            trace_slot[e],
            tr,
            ovr,
            ovr_slot[e],
        )
        _store_outcome(e, k, st, out)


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


# The evaluator's trace is the one trace schema (``sitl.world.TraceArrays``): S traced episodes,
# T = MAX_STEPS + 1 state slots. State slots k = 0..steps hold state k; step slots k = 0..steps-1
# hold what was sensed and decided at step k. Beyond an episode's ``steps`` the arrays hold zeros.
Trace = TraceArrays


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
        lay = layout_for(world.cooperative, n_hidden, world.signals)
        self.controller: Controller = (
            make_controller(controller, lay.n_in, lay.n_hidden, lay.n_out)
            if isinstance(controller, str)
            else controller
        )
        if (self.controller.n_in, self.controller.n_out) != (lay.n_in, lay.n_out):
            raise ValueError(
                f"{self.controller.describe()} takes {self.controller.n_in} inputs and has "
                f"{self.controller.n_out} outputs; {'cooperative' if world.cooperative else 'individual'} "
                f"mode with {world.signals} signals gives {lay.n_in} and {lay.n_out}"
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
        self,
        genomes: np.ndarray,
        seeds,
        *,
        targets: np.ndarray | None = None,
        trace_episodes=(),
        sent_override: np.ndarray | None = None,
    ) -> tuple[EpisodeStats, Trace | None]:
        """Run every team of ``genomes`` (T, G) on every seed of ``seeds`` (tests,): E = T * tests
        episodes, team-major. ``targets`` (tests, 2) overrides the seeds' placements.
        ``trace_episodes``: episode indices to record step by step (returned Trace, in that order).
        ``sent_override`` (E, MAX_STEPS + 1, N, K), with signals only: what each MAV hears at step
        k is the signal rule applied to row k - 1 of its episode in place of what its teammates
        sent (a study's ablation: ``evolve.study.signal_info``); None (the default) changes nothing."""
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
        n_sig = self.world.signals
        trace = Trace.empty(len(trace_episodes), n, n_sig)
        ovr_slot = np.full(e_count, -1, dtype=np.int64)
        if sent_override is None:
            ovr = np.zeros((0, 1, n, n_sig))
        else:
            ovr = np.ascontiguousarray(sent_override, dtype=np.float64)
            if n_sig == 0 or ovr.shape != (e_count, MAX_STEPS + 1, n, n_sig):
                raise ValueError(
                    f"sent_override has shape {ovr.shape}; {e_count} episodes of {n} MAVs with "
                    f"{n_sig} signals need {(e_count, MAX_STEPS + 1, n, n_sig)}"
                )
            ovr_slot[:] = np.arange(e_count)
        out = Outcomes(
            reason=np.zeros((e_count, n), np.int8),
            end_step=np.zeros((e_count, n), np.int32),
            end_pos_m=np.zeros((e_count, n, 2)),
            energy=np.zeros((e_count, n)),
            tag_distance_m=np.zeros((e_count, n)),
            target_state=np.zeros(e_count, np.int8),
            target_pos_m=np.zeros((e_count, 2)),
            steps=np.zeros(e_count, np.int32),
        )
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
                out,
                trace_slot,
                trace,
                ovr,
                ovr_slot,
            )
        finally:
            nb.set_parallel_chunksize(previous)
        o_end_pos, o_tpos = out.end_pos_m, out.target_pos_m
        start_d = np.hypot(
            self.starts[None, :, 0] - ep_targets[:, None, 0], self.starts[None, :, 1] - ep_targets[:, None, 1]
        )
        end_d = np.hypot(o_end_pos[..., 0] - o_tpos[:, None, 0], o_end_pos[..., 1] - o_tpos[:, None, 1])
        stats = EpisodeStats(
            end_reason=out.reason,
            end_step=out.end_step,
            end_pos_m=o_end_pos,
            energy_left=out.energy,
            tag_distance_m=out.tag_distance_m,
            start_distance_m=start_d,
            end_distance_m=end_d,
            target_state=out.target_state,
            target_pos_m=o_tpos,
            steps=out.steps,
            diagonal_m=self.grid.diagonal_m,
        )
        return stats, (trace if len(trace_episodes) else None)

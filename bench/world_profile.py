"""Where the batch world's time goes: each phase of a step timed alone over recorded states.

numba inlines every phase of a step into one function per episode, so a sampling profiler sees
one symbol. Instead this records the states of episodes of ``bench/world.py``'s first case
(downtown, 4-MAV teams of the evolved-looking population, fixed target) with the evaluator's
trace, then runs each phase of the step, as the evaluator calls it, over every recorded live
MAV-state in a jitted loop, and reports nanoseconds per live agent-step:

  wire       GPS fix + position round trip of the MAV (and the target's, shared by the team)
  sonar      ``sonar_ranges_m``: the three rays against building edges and the discs
  inputs     range_to_cm, the bearing sector, ``encode_inputs`` (the teammate flag when cooperative)
  network    ``forward_team`` over the team's flying rows (per episode-step, divided by its rows)
  decide     ``decide``, tag trigger, steering wire round trip
  move       ``fly_own``: turn, sin/cos, step, the MAV's own deaths (edge, buildings, energy)
  resolve    ``resolve_step``: collisions, tags, the evader (per episode-step, divided)

The sum is compared with the whole kernel's ns per agent-step on the same episodes (the rest is
the step loop's own bookkeeping, the trace-free control flow and the per-episode set-up).

    python bench/world_profile.py           # ~30 s after compilation
"""

import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from autopilot import controller as ctl  # noqa: E402
from autopilot.controller import _alloc_one, _prepare_one  # noqa: E402
from autopilot.inputs import encode_inputs  # noqa: E402
from autopilot.network import decide, padded_team, tag_fires  # noqa: E402
from evolve.evaluator import BatchEvaluator  # noqa: E402
from maps.jit import kernel  # noqa: E402
from maps.loader import load_map  # noqa: E402
from maps.wire import heading_roundtrip_rad, position_roundtrip_m, range_to_cm, turn_roundtrip_rad  # noqa: E402
from sitl.geometry import heading_sector, sonar_buildings_t  # noqa: E402
from sitl.params import FLYING, TAGGED  # noqa: E402
from sitl.sensors import gps_fix_m  # noqa: E402
from sitl.state import TARGET_STATE, episode_state  # noqa: E402
from sitl.world import SQRT_HALF, TWO_PI, fly_own, resolve_step, sonar_ranges_m  # noqa: E402

REPEATS = 7
PARTS = ("sonar_bld", "sin_cos")  # parts of the phases above them: not added to the sum


@kernel
def _load(tr, sc, s, k, st):
    """State k of traced episode s into ``st`` (what the evaluator holds at the start of step k)."""
    n = st.x_m.shape[0]
    live = 0
    for i in range(n):
        st.x_m[i] = tr.pos_m[s, k, i, 0]
        st.y_m[i] = tr.pos_m[s, k, i, 1]
        h = tr.heading_rad[s, k, i]
        st.heading_rad[i] = h
        st.sin_h[i] = sc[s, k, i, 0]
        st.cos_h[i] = sc[s, k, i, 1]
        st.reason[i] = tr.reason[s, k, i]
        st.flying[i] = st.reason[i] == FLYING
        st.turn_rad[i] = tr.turn_rad[s, k, i]
        st.tag_fired[i] = tr.tag[s, k, i]
        st.energy[i] = 5000.0
        st.end_step[i] = 0
        if st.flying[i]:
            live += 1
    st.target_m[0] = tr.target_m[s, k, 0]
    st.target_m[1] = tr.target_m[s, k, 1]
    st.target[TARGET_STATE] = tr.target_state[s, k]
    st.target[1] = -1
    st.target[2] = -1
    return live


@kernel
def _phase(which, grid, rules, tr, sc, steps, seeds, st, spec, cstate, inp, out0, out1, row_mav, xw, yw):
    """Run phase ``which`` over every recorded state; returns (seconds are measured outside) a
    checksum so that nothing is optimised away, and the live agent-steps."""
    acc = 0.0
    live_total = 0
    n = st.x_m.shape[0]
    lat0 = grid.origin_lat_deg
    lon0 = grid.origin_lon_deg
    for s in range(steps.shape[0]):
        seed = seeds[s]
        for k in range(steps[s]):
            live = _load(tr, sc, s, k, st)
            live_total += live
            if which == 0:
                continue
            if which == 1:  # wire
                for i in range(n):
                    if st.flying[i]:
                        gx, gy = gps_fix_m(rules, seed, k, i, st.x_m[i], st.y_m[i])
                        a, b = position_roundtrip_m(gx, gy, lat0, lon0)
                        acc += a + b
                a, b = position_roundtrip_m(st.target_m[0], st.target_m[1], lat0, lon0)
                acc += a + b
            elif which == 2:  # sonar
                for i in range(n):
                    if st.flying[i]:
                        m0, m1, m2 = sonar_ranges_m(
                            grid, st, i, heading_sector(st.heading_rad[i]), rules.beam_cos, rules.beam_sin
                        )
                        acc += min(m0, 1e9) + min(m1, 1e9) + min(m2, 1e9)
            elif which == 3:  # inputs (from the true position: the cost, not the bits)
                tagged = st.target[TARGET_STATE] == TAGGED
                for i in range(n):
                    if st.flying[i]:
                        r = range_to_cm(st.x_m[i] * 0.1)
                        encode_inputs(
                            st.x_m[i],
                            st.y_m[i],
                            heading_roundtrip_rad(st.heading_rad[i]),
                            st.sin_h[i],
                            st.cos_h[i],
                            st.target_m[0],
                            st.target_m[1],
                            r,
                            r,
                            r,
                            grid.diagonal_m,
                            rules.cooperative,
                            tagged,
                            False,
                            inp[0],
                        )
                        acc += inp[0, 0] + inp[0, 1]
            elif which == 4:  # network
                rows = 0
                for i in range(n):
                    if st.flying[i]:
                        for c in range(inp.shape[1]):
                            inp[rows, c] = 0.1 * (i + c) + 0.001 * k
                        row_mav[rows] = i
                        rows += 1
                ctl.step(spec, cstate, rows, row_mav, inp, out0, out1)
                acc += out0[0] + out1[0]
            elif which == 5:  # decide
                for i in range(n):
                    if st.flying[i]:
                        turn, high = decide(0.3 + 0.0001 * k, 0.4)
                        tag = tag_fires(high, True, rules.tag_rising)
                        acc += turn_roundtrip_rad(turn) + tag
            elif which == 6:  # move
                for i in range(n):
                    st.moved[i] = st.reason[i] == FLYING
                    fly_own(grid, k, i, st, st.turn_rad[i])
                acc += st.x_m[0]
            elif which == 7:  # resolve
                for i in range(n):
                    st.moved[i] = st.reason[i] == FLYING
                    st.x0_m[i] = st.x_m[i]
                    st.y0_m[i] = st.y_m[i]
                if resolve_step(grid, rules, k, seed, st):
                    acc += 1.0
            elif which == 8:  # sonar, building edges only
                for i in range(n):
                    if st.flying[i]:
                        h = st.heading_rad[i]
                        t0, t1, t2 = sonar_buildings_t(
                            grid, st.x_m[i], st.y_m[i], st.sin_h[i], st.cos_h[i], SQRT_HALF, heading_sector(h)
                        )
                        acc += min(t0, 1e9) + min(t1, 1e9) + min(t2, 1e9)
            elif which == 9:  # move, the turn and its sin and cos only
                for i in range(n):
                    if st.flying[i]:
                        h = st.heading_rad[i] + st.turn_rad[i]
                        h = h - TWO_PI * math.floor(h / TWO_PI)
                        acc += math.sin(h) + math.cos(h)
    return acc, live_total


PHASES = ("load", "wire", "sonar", "inputs", "network", "decide", "move", "resolve", "sonar_bld", "sin_cos")


def main() -> int:
    m = load_map("downtown")
    pop = np.load(ROOT / "bench" / "genomes" / "downtown-7-15-2.npz")["population"]
    ev = BatchEvaluator(m, cooperative=False)
    seeds = np.arange(1000, 1004, dtype=np.uint64)
    n_ep = pop.shape[0] * seeds.size
    # Whole kernel, one thread's view: time the generation (median of REPEATS).
    ev.evaluate(pop[:1], seeds)
    cpu = []
    for _ in range(REPEATS):
        t0 = time.process_time()
        stats, _ = ev.evaluate(pop, seeds)
        cpu.append(time.process_time() - t0)
    whole_ns = min(cpu) / int(stats.end_step.sum()) * 1e9  # CPU time: all threads together
    # Record every 4th episode's states.
    sample = np.arange(0, n_ep, 4)
    _, tr = ev.evaluate(pop, seeds, trace_episodes=sample)
    steps = stats.steps[sample].astype(np.int64)
    ep_seeds = np.tile(seeds, pop.shape[0])[sample]
    n = ev.team_size
    st = episode_state(n)
    spec = ev.controller.spec
    m_pad = padded_team(n)
    cstate = _alloc_one(spec, m_pad)
    _prepare_one(spec, pop[0], cstate)
    inp = np.zeros((m_pad, ev.controller.n_in))
    out0, out1 = np.zeros(m_pad), np.zeros(m_pad)
    row_mav = np.zeros(m_pad, dtype=np.int64)
    xw, yw = np.zeros(n), np.zeros(n)
    sc = np.stack([np.sin(tr.heading_rad), np.cos(tr.heading_rad)], axis=-1)
    args = (ev.grid, ev.rules, tr, sc, steps, ep_seeds, st, spec, cstate, inp, out0, out1, row_mav, xw, yw)
    for w in range(len(PHASES)):
        _phase(w, *args)  # compile
    # Round robin over the phases, the least CPU time of each: a machine shared with other jobs
    # slows every phase at times, never speeds one up.
    best = dict.fromkeys(PHASES, np.inf)
    live = 0
    for _ in range(REPEATS):
        for w, name in enumerate(PHASES):
            t0 = time.process_time()
            _, live = _phase(w, *args)
            best[name] = min(best[name], time.process_time() - t0)
    per = {name: t / live * 1e9 for name, t in best.items()}
    print(
        f"# bench/world_profile.py: downtown, fixed target, {sample.size} episodes, {live} live agent-steps"
    )
    base = per["load"]
    total = 0.0
    for name in PHASES[1:]:
        ns = per[name] - base
        if name in PARTS:
            print(f"  of which {name:9s} {ns:6.1f} ns")
            continue
        total += ns
        print(f"{name:8s} {ns:6.1f} ns per agent-step ({ns / whole_ns * 100:4.1f} %)")
    print(f"sum of phases {total:.1f} ns; whole kernel {whole_ns:.1f} ns per agent-step per thread")
    print(f"rest (step loop, bookkeeping, per-episode set-up) {whole_ns - total:.1f} ns")
    return 0


if __name__ == "__main__":
    sys.exit(main())

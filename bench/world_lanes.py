"""The lane experiment of issue 18: the sonar's building scan for W episodes side by side.

The sonar (its building edges the largest part) is the batch world's largest phase
(``bench/world_profile.py``). This asks whether running W episodes in SIMD lanes (structure of
arrays, the same operations in the same order per lane, so the same bits) makes it faster: W
episodes' MAV 0 at the same step are one group; for each of the three rays every lane scans its
own cell-and-sector list, the group to the longest list, a lane past its own list masked to inf
(``sitl.geometry.ray_segment_t`` per lane: the one rule, no copy). The scalar side is
``sitl.geometry.sonar_buildings_t`` state by state in the same order. Both must give the same
bits; the figure is CPU ns per MAV-state (least of interleaved repeats).

    python bench/world_lanes.py            # ~1 minute after compilation
"""

import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from evolve.evaluator import BatchEvaluator  # noqa: E402
from maps.jit import kernel  # noqa: E402
from maps.loader import load_map  # noqa: E402
from sitl.geometry import N_SECTORS, cell_index, heading_sector, ray_segment_t, sonar_buildings_t  # noqa: E402
from sitl.world import SQRT_HALF  # noqa: E402

W = 4  # lanes: AVX2 holds four float64
STEPS = 500  # steps of each episode's MAV 0 (episodes whose MAV 0 flies at least this long)
REPEATS = 7


@kernel(inline=True)
def _lane_ray(grid, key, px, py, dx, dy, start, stop, t):
    """t[l] = nearest building hit along lane l's ray; lanes scan to the longest list."""
    e = grid.edges
    idx = grid.sonar_idx
    longest = 0
    for lane in range(key.shape[0]):
        start[lane] = grid.sonar_start[key[lane]]
        stop[lane] = grid.sonar_start[key[lane] + 1]
        longest = max(longest, stop[lane] - start[lane])
        t[lane] = np.inf
    for n in range(longest):
        for lane in range(key.shape[0]):
            p = start[lane] + n
            ok = p < stop[lane]
            j = idx[p] if ok else 0
            r = ray_segment_t(px[lane], py[lane], dx[lane], dy[lane], e[j, 0], e[j, 1], e[j, 2], e[j, 3])
            t[lane] = min(t[lane], r if ok else np.inf)


@kernel
def lanes(grid, x, y, h, s, c, out, key, dx, dy, start, stop, t):
    """The three rays of states q0 .. q0 + W - 1 (one group) at a time, lane by lane."""
    w = key.shape[0]
    for q0 in range(0, x.shape[0] - w + 1, w):
        for ray in range(3):
            for lane in range(w):
                q = q0 + lane
                sct = heading_sector(h[q])
                if ray == 0:
                    sct = (sct + N_SECTORS - 2) % N_SECTORS
                    dx[lane] = (s[q] - c[q]) * SQRT_HALF
                    dy[lane] = (c[q] + s[q]) * SQRT_HALF
                elif ray == 1:
                    dx[lane] = s[q]
                    dy[lane] = c[q]
                else:
                    sct = (sct + 2) % N_SECTORS
                    dx[lane] = (s[q] + c[q]) * SQRT_HALF
                    dy[lane] = (c[q] - s[q]) * SQRT_HALF
                key[lane] = cell_index(grid, x[q], y[q]) * N_SECTORS + sct
            _lane_ray(grid, key, x[q0 : q0 + w], y[q0 : q0 + w], dx, dy, start, stop, t)
            for lane in range(w):
                out[q0 + lane, ray] = t[lane]


@kernel
def scalar(grid, x, y, h, s, c, out):
    for q in range(x.shape[0]):
        t0, t1, t2 = sonar_buildings_t(grid, x[q], y[q], s[q], c[q], SQRT_HALF, heading_sector(h[q]))
        out[q, 0] = t0
        out[q, 1] = t1
        out[q, 2] = t2


def main() -> int:
    m = load_map("downtown")
    pop = np.load(ROOT / "bench" / "genomes" / "downtown-7-15-2.npz")["population"]
    ev = BatchEvaluator(m, cooperative=False)
    seeds = np.arange(1000, 1004, dtype=np.uint64)
    sample = np.arange(0, pop.shape[0] * seeds.size, 2)
    stats, tr = ev.evaluate(pop, seeds, trace_episodes=sample)
    flies = [s for s in range(sample.size) if (tr.reason[s, :STEPS, 0] == 0).all()]
    flies = flies[: len(flies) // W * W]

    def lane_major(a):  # (groups, W, STEPS) -> state q = (group, step, lane)
        return np.ascontiguousarray(a[flies, :STEPS, 0].reshape(-1, W, STEPS).transpose(0, 2, 1).ravel())

    x, y, h = lane_major(tr.pos_m[..., 0]), lane_major(tr.pos_m[..., 1]), lane_major(tr.heading_rad)
    s, c = np.sin(h), np.cos(h)
    out_s, out_l = np.zeros((x.size, 3)), np.zeros((x.size, 3))
    scratch = (np.zeros(W, np.int64), np.zeros(W), np.zeros(W), np.zeros(W, np.int64), np.zeros(W, np.int64))
    scratch = scratch + (np.zeros(W),)
    best = [np.inf, np.inf]
    for r in range(REPEATS + 1):
        t0 = time.process_time()
        scalar(ev.grid, x, y, h, s, c, out_s)
        t1 = time.process_time()
        lanes(ev.grid, x, y, h, s, c, out_l, *scratch)
        t2 = time.process_time()
        if r:  # the first round compiles
            best = [min(best[0], t1 - t0), min(best[1], t2 - t1)]
    same = np.array_equal(out_s, out_l)
    print(f"# bench/world_lanes.py: MAV 0 of {len(flies)} downtown episodes, {STEPS} steps each, W = {W}")
    print(
        f"sonar building scan: scalar {best[0] / x.size * 1e9:.1f} ns, {W} lanes {best[1] / x.size * 1e9:.1f} ns "
        f"per MAV-state; same bits: {same}"
    )
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())

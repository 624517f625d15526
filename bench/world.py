"""Benchmark of the world model: the batch evaluator beside its baseline and the plain-Python
reference, in one run.

Episodes of the paper's world on the downtown map, 4-MAV teams with sonar, fixed target and
evader, flown by evolved-looking populations (bench/genomes, made by bench/make_genomes.py: teams
that fly long, not random ones that crash at once). Only live agent-steps count (one MAV flying
one step). The baseline (``bench/baseline``: the batch kernel frozen before issue 18) flies the
same generations, its calls alternating with today's so that a load on the machine slows both
alike, and every outcome of the two is checked equal; the reference (tests/reference_world.py)
flies a sample of the same episodes, its outcomes checked equal too.

    python bench/world.py --quick     # < 90 s; last line:
                                      # agent_steps_per_s=N baseline_agent_steps_per_s=B reference_agent_steps_per_s=M
    python bench/world.py             # adds one generation of experiment A (100 x 4) and B (100 x 12), peak memory
"""

import argparse
import dataclasses
import os
import resource
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.baseline.evaluator import BatchEvaluator as BaselineEvaluator  # noqa: E402
from evolve.evaluator import BatchEvaluator  # noqa: E402
from evolve.stats import EpisodeStats  # noqa: E402
from maps.loader import load_map  # noqa: E402
from sitl.outcome import outcome_from_stats  # noqa: E402
from tests.reference_world import RefEpisode  # noqa: E402

GENOMES = ROOT / "bench" / "genomes"
# Repeats of each timed generation; the figure is their median. A generation takes ~0.15 s, and
# single calls on this VM vary by up to 30 % (two vCPUs that are sometimes slower together).
REPEATS_QUICK = 15
REPEATS_FULL = 9


def population(cooperative: bool) -> np.ndarray:
    name = "downtown-9-18-2.npz" if cooperative else "downtown-7-15-2.npz"
    return np.load(GENOMES / name)["population"]


def time_batch(evs, genomes: np.ndarray, seeds: np.ndarray, repeats: int):
    """Wall and CPU times (this process, all threads) of ``repeats`` evaluate calls of each
    evaluator of ``evs`` (the same generation each time; the evaluators take turns, call by call),
    the live agent-steps one call flies, and each evaluator's stats."""
    walls = [[] for _ in evs]
    cpus = [[] for _ in evs]
    stats = [None] * len(evs)
    for _ in range(repeats):
        for n, ev in enumerate(evs):
            t0, c0 = time.perf_counter(), time.process_time()
            stats[n], _ = ev.evaluate(genomes, seeds)
            walls[n].append(time.perf_counter() - t0)
            cpus[n].append(time.process_time() - c0)
    return [np.asarray(w) for w in walls], [np.asarray(c) for c in cpus], int(stats[0].end_step.sum()), stats


def same_stats(a: EpisodeStats, b: EpisodeStats) -> bool:
    """Every outcome field equal, bit for bit (NaN where NaN)."""
    for f in dataclasses.fields(EpisodeStats):
        x, y = np.asarray(getattr(a, f.name)), np.asarray(getattr(b, f.name))
        if x.dtype != y.dtype or not np.array_equal(x, y, equal_nan=x.dtype.kind == "f"):
            return False
    return True


def reference_sample(ev: BatchEvaluator, genomes, seeds, stats, episodes, budget_s: float):
    """Fly the given episodes in the reference until the time budget is spent; compare outcomes.
    Returns (agent-steps, seconds, episodes compared, mismatches)."""
    m = ev.map_data
    tests = len(seeds)
    steps = 0
    t_used = 0.0
    compared = 0
    mismatches = []
    for e in episodes:
        if t_used > budget_s:
            break
        team, test = divmod(int(e), tests)
        seed = int(seeds[test])
        t0 = time.perf_counter()
        ref = RefEpisode(
            m,
            seed,
            cooperative=ev.cooperative,
            evader_divisor=ev.world.evader_divisor,
            target_xy=ev.target_for_seed(seed),
        )
        out = ref.run([float(v) for v in genomes[team]])
        t_used += time.perf_counter() - t0
        steps += sum(mv["end_step"] for mv in out["mavs"])
        fast = outcome_from_stats(stats, int(e), map_name=m.name, seed=seed, cooperative=ev.cooperative)
        compared += 1
        if fast != out:
            mismatches.append(int(e))
    return steps, t_used, compared, mismatches


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="a short run (< 60 s)")
    args = ap.parse_args()
    threads = os.environ.get("NUMBA_NUM_THREADS", str(os.cpu_count()))
    print(f"# bench/world.py on {os.cpu_count()} CPUs, numba threads {threads}")
    m = load_map("downtown")
    pop_a, pop_b = population(False), population(True)

    # Compile once (cached on disk after the first run) outside the timed calls.
    for coop, div in ((False, None), (False, 5.0), (True, None)):
        for cls in (BatchEvaluator, BaselineEvaluator):
            cls(m, cooperative=coop, evader_divisor=div).evaluate(
                (pop_b if coop else pop_a)[:1], np.arange(2, dtype=np.uint64)
            )

    rows = []
    total_steps, total_s, base_s, total_cpu, base_cpu = 0, 0.0, 0.0, 0.0, 0.0
    unequal = []
    ref_steps, ref_s, ref_compared, ref_bad = 0, 0.0, 0, []
    cases = [
        ("fixed target, 100 teams x 4 tests", False, None, pop_a, 4),
        ("evader /5 (A5), 100 teams x 4 tests", False, 5.0, pop_a, 4),
    ]
    if not args.quick:
        cases.append(("cooperative fixed (B), 100 teams x 12 tests", True, None, pop_b, 12))
    ref_budget = 8.0 if args.quick else 30.0
    for label, coop, div, pop, tests in cases:
        ev = BatchEvaluator(m, cooperative=coop, evader_divisor=div)
        ev0 = BaselineEvaluator(m, cooperative=coop, evader_divisor=div)
        seeds = np.arange(1000, 1000 + tests, dtype=np.uint64)
        (walls, walls0), (cpus, cpus0), steps, (stats, stats0) = time_batch(
            (ev, ev0), pop, seeds, repeats=REPEATS_QUICK if args.quick else REPEATS_FULL
        )
        if not same_stats(stats, stats0):
            unequal.append(label)
        wall, wall0 = float(np.median(walls)), float(np.median(walls0))
        # CPU time: the least of the repeats (a load on the machine slows a call, never speeds it up)
        cpu, cpu0 = float(cpus.min()), float(cpus0.min())
        total_steps += steps
        total_s += wall
        base_s += wall0
        total_cpu += cpu
        base_cpu += cpu0
        rows.append((label, wall, steps, stats))
        print(
            f"{label}: {wall:.3f} s per generation (median of {walls.size}), {steps / 1e6:.2f} M live "
            f"agent-steps, {steps / wall / 1e6:.2f} M agent-steps/s (range {steps / walls.max() / 1e6:.2f}-"
            f"{steps / walls.min() / 1e6:.2f}), mean episode {stats.steps.mean():.0f} steps; baseline "
            f"{wall0:.3f} s, {steps / wall0 / 1e6:.2f} M agent-steps/s: {wall0 / wall:.2f}x; CPU "
            f"{cpu / steps * 1e9:.0f} ns per agent-step, baseline {cpu0 / steps * 1e9:.0f} ns: {cpu0 / cpu:.2f}x"
        )
        # Reference: a sample that mixes short and long episodes (every 37th episode).
        sample = np.arange(0, stats.steps.size, 37)
        rs, rt, rc, bad = reference_sample(ev, pop, seeds, stats, sample, ref_budget / len(cases))
        ref_steps += rs
        ref_s += rt
        ref_compared += rc
        ref_bad += [(label, e) for e in bad]
    ref_rate = ref_steps / ref_s if ref_s else float("nan")
    print(
        f"reference: {ref_compared} episodes, {ref_steps} agent-steps in {ref_s:.1f} s; outcomes equal to the "
        f"batch evaluator's: {ref_compared - len(ref_bad)}/{ref_compared}"
    )
    if ref_bad:
        print(f"MISMATCH in episodes: {ref_bad}")
    print(
        f"baseline: outcomes equal to the batch evaluator's in {len(cases) - len(unequal)}/{len(cases)} cases; "
        f"speed-up {base_s / total_s:.2f}x in wall time (medians), {base_cpu / total_cpu:.2f}x in CPU time "
        "(least of the repeats; same episodes, threads and sitting: the steadier figure on a loaded machine)"
    )
    if unequal:
        print(f"MISMATCH against the baseline in: {unequal}")
    if not args.quick:
        peak_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        print(f"peak memory (max RSS of this process): {peak_kib / 1024:.0f} MiB")
    rate, base_rate = total_steps / total_s, total_steps / base_s
    print(
        f"agent_steps_per_s={rate:.0f} baseline_agent_steps_per_s={base_rate:.0f} "
        f"reference_agent_steps_per_s={ref_rate:.0f}"
    )
    return 1 if ref_bad or unequal else 0


if __name__ == "__main__":
    sys.exit(main())

"""An episode's result depends only on the episode: the same (genome, seed, target) gives
identical EpisodeStats (every field, bit for bit, NaN where NaN) whether it runs alone, in a
batch of 7, 64 or 500 at any position, traced or not, and on one numba thread or two.

The batch mixes random genomes (most end within a few dozen steps), circling genomes (long
flights), straight and tag-when-close genomes (which fly through the evader's position, so the
counter-based detection draws are exercised), on defense with an evader at MAV speed / 2 and
the parity set's start poses a few metres off four building walls (so circles last 2336 steps
and the sonar sees walls).
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
from functools import cache
from pathlib import Path

import numba
import numpy as np

from evolve.evaluator import PARALLEL_CHUNK, BatchEvaluator
from evolve.stats import EpisodeStats
from maps.loader import load_map
from sitl.scenario import place_target
from tests.test_world_parity import DEFENSE_WALLS, circling_genome, hand_genome, random_genome

REPO = Path(__file__).resolve().parents[1]
FIELDS = (
    "end_reason",
    "end_step",
    "end_pos_m",
    "energy_left",
    "tag_distance_m",
    "start_distance_m",
    "end_distance_m",
    "target_state",
    "target_pos_m",
    "steps",
)
SEEDS = np.array([0, 1, 2, 3], dtype=np.uint64)
N_TEAMS = 125  # x 4 seeds = 500 episodes


@cache
def evaluator() -> BatchEvaluator:
    return BatchEvaluator(load_map("defense"), evader_divisor=2.0, starts=np.array(DEFENSE_WALLS))


@cache
def targets() -> np.ndarray:
    """Seeds 0 and 1 keep their placements; seeds 2 and 3 put the target 40 m ahead of MAV 0
    and 30 m ahead of MAV 2, on their straight paths (flees, detection draws, captures)."""
    m = load_map("defense")
    st = np.array(DEFENSE_WALLS)
    out = [place_target(m, 0), place_target(m, 1)]
    for i, d in ((0, 40.0), (2, 30.0)):
        x, y, h = st[i]
        out.append((x + d * math.sin(h), y + d * math.cos(h)))
    return np.array(out, dtype=np.float64)


@cache
def genomes() -> np.ndarray:
    diag = evaluator().grid.diagonal_m
    rows = []
    for t in range(N_TEAMS):
        kind = t % 5
        if kind == 0:
            g = circling_genome(False, 500 + t)
        elif kind == 1:
            g = hand_genome(
                False, turn_bias=0.02 * (t % 7 - 3), tag_at_most_m=3 if t % 2 else None, diag_m=diag
            )
        else:
            g = random_genome(False, 700 + t)
            g[136] -= (t % 3) * 1.5  # fewer early tags: longer flights
        rows.append(g)
    return np.array(rows)


def run(team_idx, seed_idx, trace=()) -> EpisodeStats:
    g = genomes()[np.asarray(team_idx)]
    s = np.asarray(seed_idx)
    return evaluator().evaluate(g, SEEDS[s], targets=targets()[s], trace_episodes=trace)[0]


@cache
def full_batch() -> EpisodeStats:
    return run(np.arange(N_TEAMS), np.arange(4))


def episode_index(team: int, seed_idx: int) -> int:
    return team * 4 + seed_idx  # team-major, as the evaluator orders them


def assert_same(a: EpisodeStats, b: EpisodeStats, what: str) -> None:
    assert a.n_episodes == b.n_episodes
    for name in FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and np.array_equal(x, y, equal_nan=x.dtype.kind == "f"), (
            f"{what}: {name} differs"
        )


def dump_batch(path: str) -> None:
    """Entry point of the subprocess: the 500-episode batch, saved field by field."""
    stats = full_batch()
    np.savez(path, threads=numba.get_num_threads(), **{f: getattr(stats, f) for f in FIELDS})


def batch_in_subprocess(threads: int, tmp_path) -> tuple[int, dict]:
    out = tmp_path / f"batch_{threads}.npz"
    env = dict(os.environ, NUMBA_NUM_THREADS=str(threads), PYTHONPATH=str(REPO))
    code = "import sys; from tests.test_world_determinism import dump_batch; dump_batch(sys.argv[1])"
    subprocess.run([sys.executable, "-c", code, str(out)], cwd=REPO, env=env, check=True, timeout=300)
    with np.load(out) as z:
        return int(z["threads"]), {f: z[f] for f in FIELDS}


def test_the_batch_is_varied():
    """The determinism checks below mean something only if the batch has long flights, flees
    (target moved), captures and every end reason."""
    st = full_batch()
    assert st.n_episodes == 500
    assert st.steps.max() > 1000
    moved = np.any(st.target_pos_m != targets()[np.tile(np.arange(4), N_TEAMS)], axis=1)
    assert moved.sum() >= 5
    assert (st.target_state == 2).sum() >= 1
    reasons = set(np.unique(st.end_reason).tolist())
    print(
        f"batch of 500: longest {st.steps.max()} steps, {int((st.steps > 1000).sum())} longer than 1000, "
        f"{int(moved.sum())} with a fleeing target, {int((st.target_state == 2).sum())} captured, "
        f"end reasons {dict(zip(*(v.tolist() for v in np.unique(st.end_reason, return_counts=True)), strict=True))}"
    )
    assert {1, 2, 3, 4, 5} <= reasons, reasons  # tag, edge, building, collision, energy


def test_batch_size_and_position_do_not_change_an_episode():
    full = full_batch()
    rng = np.random.default_rng(2024)
    # batch of 64: 16 teams in a shuffled order x the 4 seeds
    teams64 = rng.permutation(N_TEAMS)[:16]
    b64 = run(teams64, np.arange(4))
    assert b64.n_episodes == 64
    assert_same(b64, full.take([episode_index(t, s) for t in teams64 for s in range(4)]), "batch of 64")
    # batches of 7: 7 teams, one seed each, twice
    for s in (1, 2):
        teams7 = rng.permutation(N_TEAMS)[:7]
        b7 = run(teams7, [s])
        assert b7.n_episodes == 7
        assert_same(b7, full.take([episode_index(t, s) for t in teams7]), f"batch of 7, seed index {s}")
    # batches of one work item of the parallel loop (PARALLEL_CHUNK episodes), one episode more
    # and one less: an item's episodes share a thread, never a result
    for size in (PARALLEL_CHUNK - 1, PARALLEL_CHUNK, PARALLEL_CHUNK + 1):
        teams_k = rng.permutation(N_TEAMS)[:size]
        bk = run(teams_k, [3])
        assert_same(bk, full.take([episode_index(t, 3) for t in teams_k]), f"batch of {size}")
    # batch of 1: every one of the 500 episodes alone
    for t in range(N_TEAMS):
        for s in range(4):
            assert_same(run([t], [s]), full.take([episode_index(t, s)]), f"team {t} seed index {s} alone")


def test_tracing_does_not_change_an_episode():
    teams = np.arange(0, N_TEAMS, 9)
    traced = run(teams, np.arange(4), trace=[0, 5, 17, 4 * len(teams) - 1])
    assert_same(traced, full_batch().take([episode_index(t, s) for t in teams for s in range(4)]), "traced")


def test_one_thread_and_two_threads_give_the_same_episodes(tmp_path):
    threads, one = batch_in_subprocess(1, tmp_path)
    assert threads == 1
    if numba.config.NUMBA_NUM_THREADS >= 2:
        numba.set_num_threads(2)
        try:
            full_batch.cache_clear()
            two = {f: getattr(full_batch(), f) for f in FIELDS}
        finally:
            numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    else:  # a one-core machine: start the two-thread side in a subprocess too
        threads2, two = batch_in_subprocess(2, tmp_path)
        assert threads2 == 2
    for f in FIELDS:
        assert np.array_equal(one[f], two[f], equal_nan=one[f].dtype.kind == "f"), f"{f}: 1 thread vs 2"

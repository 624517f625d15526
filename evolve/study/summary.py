"""A finished run's summary.json: its last history row and its best team flown on fresh placements.

"Best team, fresh": ``best.npz`` (the last generation's best team) flown on
``DEFAULT_FRESH_EPISODES`` episodes whose seeds evolution never used (run seed
``FRESH_SEED_BASE + seed``; a sweep's run seeds are small), in blocks of the experiment's ``tests``
with the same inside/outside split, so fitness is on the training scale (the mean over blocks).
An individual experiment's best team is also flown against ``measures.OTHER_TARGETS`` on the same
placements. ``ensure_summary`` caches it all per run in summary.json, keyed by best.npz's SHA-256,
the number of fresh episodes and ``SUMMARY_VERSION`` (bumped whenever what it holds changes, which
makes every summary be recomputed). Deterministic: no times, no host.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from evolve import run_dir as rd
from evolve.config import ExperimentConfig
from evolve.study.measures import (
    OTHER_TARGETS,
    distance_readings,
    failed_at_wall_pct,
    hit_sensing_pct,
    two_hits_pct,
)
from evolve.study.stats import num
from maps.files import atomic_write_text

DEFAULT_FRESH_EPISODES = 200
FRESH_SEED_BASE = 1 << 62
SUMMARY_FILE = "summary.json"
SUMMARY_FORMAT = "mavswarm-run-summary"
SUMMARY_VERSION = 8  # 3: fresh.distance_readings; 4: the Min. dist readings too; 5: two_hits_pct;
# 6: hit_sensing_pct and success_pct_by_target (individual experiments); 7: evaders /12 and /24 too;
# 8: success against evaders kept clear of walls, and where the evader is when a team fails


def fresh_seeds(run_seed: int, tests: int, episodes: int) -> np.ndarray:
    """(blocks, tests) uint64 episode seeds never used by evolution: block b is
    ``episode_seeds(FRESH_SEED_BASE + run_seed, b, tests)`` (same inside/outside split)."""
    from evolve.seeds import episode_seeds

    blocks = max(1, math.ceil(episodes / tests))
    return np.stack([episode_seeds(FRESH_SEED_BASE + int(run_seed), b, tests) for b in range(blocks)])


def _sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def evaluate_fresh(cfg: ExperimentConfig, run_seed: int, genome: np.ndarray, episodes: int) -> dict[str, Any]:
    """The best team on fresh placements: mean fitness per block of ``tests`` episodes (training
    scale), success / hit / approach %, mean and min closest-tag distance (of the episodes in
    which some MAV tagged)."""
    from evolve.fitness import episode_measures, team_summary
    from evolve.trainer import build_parts
    from sitl.params import END_REASON_NAMES

    parts = build_parts(cfg, run_seed)
    tests = cfg.budget.tests
    seeds = fresh_seeds(run_seed, tests, episodes)
    individual = not cfg.world.cooperative
    genome = np.asarray(genome, dtype=np.float64)[None, :]
    stats, trace = parts.evaluator.evaluate(
        genome, seeds.ravel(), trace_episodes=range(seeds.size) if individual else ()
    )
    fit = np.asarray(parts.fitness_fn(stats, tests), dtype=np.float64)  # one value per block
    summ = team_summary(stats, tests)
    m = episode_measures(stats)
    tag_d = m["alpha"][m["tagged"]]
    out = {
        "episodes": int(seeds.size),
        "blocks": int(seeds.shape[0]),
        "tests": int(tests),
        "seed_base": FRESH_SEED_BASE + int(run_seed),
        "fitness_mean": float(fit.mean()),
        "success_pct": float(np.mean(summ["success_pct"])),
        "hit_pct": float(np.mean(summ["hit_pct"])),
        "two_hits_pct": two_hits_pct(stats),
        "approach_pct": float(np.mean(summ["approach_pct"])),
        "tag_distance_mean_m": num(tag_d.mean()) if tag_d.size else None,
        "tag_distance_min_m": num(tag_d.min()) if tag_d.size else None,
        "distance_readings": distance_readings(stats, tests),
        "agent_steps": int(np.sum(stats.end_step, dtype=np.int64)),
        "steps_mean": float(np.mean(stats.steps)),
        "end_pct": {name: float(np.mean(summ[f"end_{name}_pct"])) for name in END_REASON_NAMES},
    }
    if individual:
        from evolve.evaluator import BatchEvaluator
        from sitl.params import CAPTURED

        out["hit_sensing_pct"] = hit_sensing_pct(stats, trace, cfg.world.sonar_beam_deg)
        ev = parts.evaluator
        from sitl.params import TARGET_CLEARANCE_M

        by_target, by_target_clear, at_wall = {}, {}, {}
        for label, div in OTHER_TARGETS.items():
            # A clearance variant's own world already keeps the evader TARGET_CLEARANCE_M clear: fly it once.
            own_clear = ev.world.evader_clearance_m
            clearances = tuple(
                dict.fromkeys((own_clear,) if div is None else (own_clear, TARGET_CLEARANCE_M))
            )
            for clear in clearances:
                world = ev.world.replace(
                    target="fixed" if div is None else "evader",
                    evader_speed_divisor=div,
                    evader_clearance_m=clear,
                )
                other = BatchEvaluator(world, n_hidden=cfg.network.hidden, controller=ev.controller)
                st, _ = other.evaluate(genome, seeds.ravel())
                pct = float(100.0 * np.mean(st.target_state == CAPTURED))
                if clear == own_clear:
                    by_target[label] = pct
                    if div is not None:
                        at_wall[label] = failed_at_wall_pct(st, ev.map_data)
                if div is not None and clear == TARGET_CLEARANCE_M:
                    by_target_clear[label] = pct
        out["success_pct_by_target"] = by_target
        out["success_pct_by_target_clear"] = by_target_clear  # evaders kept TARGET_CLEARANCE_M off walls
        out["failed_at_wall_pct_by_target"] = at_wall  # with the experiment's own clearance
    return out


def ensure_summary(run_dir: str | Path, fresh_episodes: int = DEFAULT_FRESH_EPISODES) -> dict[str, Any]:
    """``run_dir/summary.json`` of a finished run (written when missing or stale): the last
    history row and ``evaluate_fresh`` of best.npz. Deterministic: no times, no host."""
    from autopilot.genome_file import load_genome

    run_dir = Path(run_dir)
    best = run_dir / rd.BEST_FILE
    sha = _sha256(best)
    path = run_dir / SUMMARY_FILE
    try:
        old = json.loads(path.read_text(encoding="utf-8"))
        if (
            old.get("format") == SUMMARY_FORMAT
            and old.get("version") == SUMMARY_VERSION
            and old.get("best_sha256") == sha
            and old.get("fresh", {}).get("requested") == fresh_episodes
        ):
            return old
    except (OSError, ValueError, AttributeError):
        pass
    cfg = rd.read_run_config(run_dir)
    seed = rd.run_seed_of(run_dir)
    rows = rd.read_history(run_dir / rd.HISTORY_FILE)
    fresh = evaluate_fresh(cfg, seed, load_genome(best).genome, fresh_episodes)
    fresh["requested"] = int(fresh_episodes)
    data = {
        "format": SUMMARY_FORMAT,
        "version": SUMMARY_VERSION,
        "experiment": cfg.name,
        "run_seed": seed,
        "generations": len(rows),
        "best_sha256": sha,
        "last_generation": {k: (num(v) if isinstance(v, float) else v) for k, v in rows[-1].items()},
        "fresh": fresh,
    }
    atomic_write_text(path, json.dumps(data, indent=2, sort_keys=True) + "\n")
    return data

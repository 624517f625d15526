"""The reality-gap study: finished runs' best teams (evolved noiseless) flown with one impairment on.

For each run directory (its config.toml, run.json and best.npz, only read) the best team is flown
on the same held-out placements at every level of one impairment at a time (``IMPAIRMENTS``: GPS,
compass and sonar noise, sonar dropouts, sensor and command link loss and delay, the world keys of
``docs/MODEL.md`` "Sensor impairments" and "Link impairments"), every other key as the run had it.
The placements are ``gap_seeds``: blocks of the experiment's ``tests`` seeds from
``GAP_SEED_BASE``, which no evolution run and no summary.json's fresh flight uses, the same for
every run and level of an experiment (a level's points differ only by the impairment).

Level 0 sets the key to 0, which is the run's own world when it evolved noiseless: that point is
the team's noiseless success, the same episodes bit for bit (a test flies it independently).
Deterministic: the impairments draw from the counter-based RNG keyed by the episode seed, and
nothing here reads a clock or a host. ``summarize`` pools the runs of each experiment: the mean
over runs of each run's success % with its 95 % t-interval, and the Wilson 95 % interval of all
the episodes pooled. ``evolve.study.reality_gap_report`` renders the result.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from evolve import run_dir as rd
from evolve.study.stats import Estimate, wilson

GAP_FORMAT = "mavswarm-reality-gap"
GAP_VERSION = 1
DEFAULT_GAP_EPISODES = 500
GAP_SEED_BASE = (1 << 62) + (1 << 61)  # above summary.FRESH_SEED_BASE + any sweep's run seed


@dataclass(frozen=True)
class Impairment:
    """One world key swept from 0 (off) to clearly harmful: its levels, in the key's own unit."""

    key: str
    label: str
    unit: str
    levels: tuple[float, ...]


# Levels: 0, about the real sensor's figure (docs/MODEL.md's datasheet column), then up to values
# that no evolved team is expected to survive. Delays are steps of the world (sitl.params STEP_S).
IMPAIRMENTS: tuple[Impairment, ...] = (
    Impairment("gps_noise_m", "GPS noise σ", "m", (0.0, 2.0, 5.0, 10.0, 20.0)),
    Impairment("compass_noise_deg", "compass noise σ", "degrees", (0.0, 2.0, 10.0, 30.0, 60.0)),
    Impairment("sonar_noise_cm", "sonar noise σ", "cm", (0.0, 3.0, 30.0, 100.0, 300.0)),
    Impairment("sonar_dropout_p", "sonar dropout", "probability", (0.0, 0.05, 0.2, 0.5, 0.9)),
    Impairment("sensor_link_loss_p", "sensor link loss", "probability", (0.0, 0.1, 0.3, 0.6, 0.9)),
    Impairment("command_link_loss_p", "command link loss", "probability", (0.0, 0.1, 0.3, 0.6, 0.9)),
    Impairment("sensor_link_delay_steps", "sensor link delay", "steps", (0, 1, 3, 10, 30)),
    Impairment("command_link_delay_steps", "command link delay", "steps", (0, 1, 3, 10, 30)),
)


def gap_seeds(tests: int, episodes: int) -> np.ndarray:
    """(blocks, tests) uint64 episode seeds of the study: block b is ``episode_seeds(GAP_SEED_BASE,
    b, tests)`` (each block split inside / outside the enclosure as in training)."""
    from evolve.seeds import episode_seeds

    if int(episodes) < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes!r}")
    blocks = max(1, math.ceil(int(episodes) / int(tests)))
    return np.stack([episode_seeds(GAP_SEED_BASE, b, int(tests)) for b in range(blocks)])


def _level_value(imp: Impairment, level: float) -> float | int:
    return int(level) if imp.key.endswith("_steps") else float(level)


Progress = Callable[[int, int, str], None]


def fly_run(
    run_dir: str | Path,
    episodes: int = DEFAULT_GAP_EPISODES,
    impairments: Sequence[Impairment] = IMPAIRMENTS,
    progress: Progress | None = None,
    done_before: int = 0,
    total: int = 0,
) -> dict[str, Any]:
    """One run's best team at every level of every impairment: per point the episodes, the
    captures and the success %. ``progress(done, total, text)`` is called after each point."""
    from autopilot.genome_file import load_genome
    from evolve.evaluator import BatchEvaluator
    from evolve.generation import build_parts
    from sitl.params import CAPTURED

    run_dir = Path(run_dir)
    cfg = rd.read_run_config(run_dir)
    seed = rd.run_seed_of(run_dir)
    best = run_dir / rd.BEST_FILE
    genome = np.asarray(load_genome(best).genome, dtype=np.float64)[None, :]
    parts = build_parts(cfg, seed)
    if len(parts.evaluators) != 1:
        raise rd.RunDirError(f"{run_dir}: an experiment over several maps is not supported here")
    base = parts.evaluator
    seeds = gap_seeds(cfg.budget.tests, episodes).ravel()
    flown: dict[Any, int] = {}  # world -> captures (level 0 of every key is one world)

    def captures(world) -> int:  # noqa: ANN001 - sitl.settings.WorldSettings
        if world not in flown:
            ev = (
                base
                if world == base.world
                else BatchEvaluator(world, n_hidden=cfg.network.hidden, controller=base.controller)
            )
            stats, _ = ev.evaluate(genome, seeds)
            flown[world] = int(np.sum(stats.target_state == CAPTURED))
        return flown[world]

    n = int(seeds.size)
    points: dict[str, list[dict[str, Any]]] = {}
    done = done_before
    for imp in impairments:
        rows = []
        for level in imp.levels:
            value = _level_value(imp, level)
            k = captures(base.world.replace(**{imp.key: value}))
            rows.append({"level": value, "captured": k, "episodes": n, "success_pct": 100.0 * k / n})
            done += 1
            if progress is not None:
                progress(done, total, f"{cfg.name} s{seed} {imp.key}={value:g}")
        points[imp.key] = rows
    noiseless = captures(base.world)
    return {
        "path": str(run_dir),
        "experiment": cfg.name,
        "run_seed": seed,
        "best_sha256": hashlib.sha256(best.read_bytes()).hexdigest(),
        "tests": int(cfg.budget.tests),
        "episodes": n,
        "noiseless": {"captured": noiseless, "episodes": n, "success_pct": 100.0 * noiseless / n},
        "points": points,
    }


def summarize(runs: Sequence[dict[str, Any]], impairments: Sequence[Impairment] = IMPAIRMENTS) -> dict:
    """Per experiment (in the order first met), per impairment and level: the mean success % over
    its runs with the 95 % t-interval's half-width, and the pooled episodes' Wilson 95 % interval."""
    by_exp: dict[str, list[dict[str, Any]]] = {}
    for r in runs:
        by_exp.setdefault(r["experiment"], []).append(r)
    out: dict[str, Any] = {}
    for name, rs in by_exp.items():
        table: dict[str, list[dict[str, Any]]] = {}
        for imp in impairments:
            rows = []
            for i, level in enumerate(imp.levels):
                pts = [r["points"][imp.key][i] for r in rs]
                est = Estimate.of([p["success_pct"] for p in pts])
                k, n = sum(p["captured"] for p in pts), sum(p["episodes"] for p in pts)
                lo, hi = wilson(k, n)
                rows.append(
                    {
                        "level": _level_value(imp, level),
                        "runs": est.n,
                        "success_pct_mean": est.mean,
                        "success_pct_t95_half": None if math.isnan(est.half) else est.half,
                        "captured": k,
                        "episodes": n,
                        "wilson95_pct": [lo, hi],
                    }
                )
            table[imp.key] = rows
        out[name] = {"runs": len(rs), "episodes_per_run": rs[0]["episodes"], "impairments": table}
    return out


def study(
    run_dirs: Sequence[str | Path],
    episodes: int = DEFAULT_GAP_EPISODES,
    impairments: Sequence[Impairment] = IMPAIRMENTS,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Every run of ``run_dirs`` flown (``fly_run``) and pooled (``summarize``): the whole of
    reality-gap.json but its provenance (which the command adds: its line and wall time)."""
    per_run = sum(len(i.levels) for i in impairments)
    total = per_run * len(run_dirs)
    runs = [
        fly_run(d, episodes, impairments, progress, done_before=j * per_run, total=total)
        for j, d in enumerate(run_dirs)
    ]
    return {
        "format": GAP_FORMAT,
        "version": GAP_VERSION,
        "episodes_requested": int(episodes),
        "seed_base": GAP_SEED_BASE,
        "impairments": [
            {"key": i.key, "label": i.label, "unit": i.unit, "levels": [_level_value(i, v) for v in i.levels]}
            for i in impairments
        ],
        "runs": runs,
        "experiments": summarize(runs, impairments),
    }

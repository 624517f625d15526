"""The transfer study: finished runs' best teams flown on other maps, each map told apart as one
the run trained on ("seen") or one it never saw ("unseen").

For each run directory (its config.toml, run.json and best.npz or best_ever.npz, only read) the
team is flown on every map given, with every other world key as the run had it (the team's start
poses are each map's own) or as the study sets it (``world``: e.g. a team evolved noiseless flown
with sensor noise, or the other way round). The placements are ``transfer_seeds``: pairs of seeds from
``TRANSFER_SEED_BASE`` (one target inside the map's enclosure, one outside), which no evolution
run, no summary.json's fresh flight and no reality-gap study uses, the same for every run and map.
The team was chosen by its run before any of them is drawn.

"Seen" or "unseen" is decided by content, not by name: a map is seen when its content digest
(``MapData.content_sha256``) is that of a map the run's evaluators fly (``world.map`` or every
entry of ``world.maps``), so a copy of a training map under another name is still seen.

A map "reaches" a target success % when the Wilson 95 % lower bound of its captures meets it
(ISSUE-NOTES, "beyond results"). ``summarize`` pools the runs of each experiment per map: the mean
over runs with its 95 % t-interval's half-width, and the pooled episodes' Wilson interval.
Deterministic: nothing here reads a clock or a host. ``evolve.study.transfer_report`` renders it.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from evolve import run_dir as rd
from evolve.study.stats import Estimate, wilson

TRANSFER_FORMAT = "mavswarm-transfer"
TRANSFER_VERSION = 1
DEFAULT_TRANSFER_EPISODES = 1000
DEFAULT_TARGET_PCT = 80.0
TRANSFER_SEED_BASE = (1 << 62) + (1 << 60)  # apart from summary's (1 << 62) + run seed and the gap's
TEAMS = {"best": rd.BEST_FILE, "best-ever": rd.BEST_EVER_FILE}

Progress = Callable[[int, int, str], None]


def transfer_seeds(episodes: int) -> np.ndarray:
    """(episodes,) uint64 seeds, ``episodes`` rounded up to even: pair b is ``episode_seeds(
    TRANSFER_SEED_BASE, b, 2)``, one target inside the enclosure (even seed) and one outside."""
    from evolve.seeds import episode_seeds

    if int(episodes) < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes!r}")
    pairs = math.ceil(int(episodes) / 2)
    return np.concatenate([episode_seeds(TRANSFER_SEED_BASE, b, 2) for b in range(pairs)])


def reached(wilson95_pct: Sequence[float], target_pct: float) -> bool:
    """Whether a success % reaches ``target_pct``: its Wilson 95 % lower bound meets it."""
    return float(wilson95_pct[0]) >= float(target_pct)


def _map_point(k: int, n: int, target_pct: float) -> dict[str, Any]:
    lo, hi = wilson(k, n)
    return {
        "captured": k,
        "episodes": n,
        "success_pct": 100.0 * k / n,
        "wilson95_pct": [lo, hi],
        "reached": reached((lo, hi), target_pct),
    }


def fly_run(
    run_dir: str | Path,
    maps: Sequence[str],
    episodes: int = DEFAULT_TRANSFER_EPISODES,
    team: str = "best",
    target_pct: float = DEFAULT_TARGET_PCT,
    progress: Progress | None = None,
    done_before: int = 0,
    total: int = 0,
    labels: Sequence[str] | None = None,
    world: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """One run's team (``team``: "best" = best.npz, "best-ever" = best_ever.npz) on every map of
    ``maps`` (packaged names or .geojson paths): per map its label (``labels``, default the map
    as given), digest, whether the run trained on it, the episodes, captures, success % and
    Wilson interval. ``world``: world keys set over the run's own (e.g. ``{"gps_noise_m": 2.0}``),
    checked as ``--set`` checks them (``evolve.config.with_overrides``; a ``ConfigError`` names
    the key). ``progress(done, total, text)`` after each map. A map that cannot be loaded raises
    ``maps.loader.MapError`` naming it."""
    from autopilot.genome_file import load_genome
    from evolve.config import map_worlds, with_overrides
    from evolve.evaluator import BatchEvaluator
    from evolve.generation import build_parts
    from sitl.params import CAPTURED

    run_dir = Path(run_dir)
    cfg = rd.read_run_config(run_dir)
    seed = rd.run_seed_of(run_dir)
    team_file = run_dir / TEAMS[team]
    genome = np.asarray(load_genome(team_file).genome, dtype=np.float64)[None, :]
    trained = {w.load_map().content_sha256 for w in map_worlds(cfg)}
    base = build_parts(with_overrides(cfg, **dict(world or {})), seed).evaluator
    seeds = transfer_seeds(episodes)
    rows = []
    labels = list(maps) if labels is None else list(labels)
    for j, name in enumerate(maps):
        world = base.world.replace(map=str(name))
        digest = world.load_map().content_sha256
        ev = BatchEvaluator(world, n_hidden=cfg.network.hidden, controller=base.controller)
        stats, _ = ev.evaluate(genome, seeds)
        k = int(np.sum(stats.target_state == CAPTURED))
        rows.append(
            {
                "map": str(labels[j]),
                "map_sha256": digest,
                "seen": digest in trained,
                **_map_point(k, seeds.size, target_pct),
            }
        )
        if progress is not None:
            progress(done_before + j + 1, total, f"{cfg.name} s{seed} {Path(str(name)).stem}")
    return {
        "path": str(run_dir),
        "experiment": cfg.name,
        "run_seed": seed,
        "team": team,
        "team_sha256": hashlib.sha256(team_file.read_bytes()).hexdigest(),
        "trained_on": sorted(trained),
        "episodes": int(seeds.size),
        "maps": rows,
    }


def summarize(runs: Sequence[dict[str, Any]], target_pct: float = DEFAULT_TARGET_PCT) -> dict[str, Any]:
    """Per experiment (in the order first met) and map (in the order given): the mean success %
    over its runs with the 95 % t-interval's half-width, the pooled episodes' Wilson interval,
    whether the pool reaches ``target_pct``, and whether any run trained on the map. Then every
    unseen map's episodes pooled together (its mean over runs and maps, with no t-interval: the
    maps differ by design)."""
    by_exp: dict[str, list[dict[str, Any]]] = {}
    for r in runs:
        by_exp.setdefault(r["experiment"], []).append(r)
    out: dict[str, Any] = {}
    for name, rs in by_exp.items():
        rows = []
        for i, first in enumerate(rs[0]["maps"]):
            pts = [r["maps"][i] for r in rs]
            rows.append(_pooled(pts, target_pct) | {"map": first["map"], "seen": any(p["seen"] for p in pts)})
        unseen = [p for r in rs for p in r["maps"] if not p["seen"]]
        pooled = _pooled(unseen, target_pct) | {"success_pct_t95_half": None} if unseen else None
        out[name] = {"runs": len(rs), "maps": rows, "unseen_pooled": pooled}
    return out


def _pooled(pts: Sequence[dict[str, Any]], target_pct: float) -> dict[str, Any]:
    est = Estimate.of([p["success_pct"] for p in pts])
    k, n = sum(p["captured"] for p in pts), sum(p["episodes"] for p in pts)
    point = _map_point(k, n, target_pct)
    return {
        "points": est.n,
        "success_pct_mean": est.mean,
        "success_pct_t95_half": None if math.isnan(est.half) else est.half,
        "captured": k,
        "episodes": n,
        "wilson95_pct": point["wilson95_pct"],
        "reached": point["reached"],
    }


def study(
    run_dirs: Sequence[str | Path],
    maps: Sequence[str],
    episodes: int = DEFAULT_TRANSFER_EPISODES,
    team: str = "best",
    target_pct: float = DEFAULT_TARGET_PCT,
    progress: Progress | None = None,
    labels: Sequence[str] | None = None,
    world: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Every run of ``run_dirs`` flown on every map (``fly_run``) and pooled (``summarize``): the
    whole of transfer.json but its provenance (which the command adds)."""
    total = len(maps) * len(run_dirs)
    runs = [
        fly_run(d, maps, episodes, team, target_pct, progress, j * len(maps), total, labels, world)
        for j, d in enumerate(run_dirs)
    ]
    return {
        "format": TRANSFER_FORMAT,
        "version": TRANSFER_VERSION,
        "episodes_requested": int(episodes),
        "seed_base": TRANSFER_SEED_BASE,
        "team": team,
        "target_pct": float(target_pct),
        "world": dict(world or {}),
        "runs": runs,
        "experiments": summarize(runs, target_pct),
    }

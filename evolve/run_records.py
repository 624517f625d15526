"""The records a run writes about itself beside its checkpoints: the genome files of its best
teams (best.npz: the last generation's best; best_ever.npz: the optimizer's best-ever, whose
generation ``best_ever_generation`` finds in the history rows) and run.json (status, budget,
provenance, sessions, the last session's timings). Every write is atomic; what the files hold is
described in ``evolve.run_dir`` and docs/file-formats.md.
"""

from __future__ import annotations

import math
import os
import sys
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from autopilot.genome_file import GenomeFile, save_genome
from autopilot.network import Layout
from evolve import provenance as pv
from evolve import run_dir as rd
from evolve.config import ExperimentConfig, map_is_file
from evolve.generation import Parts
from evolve.opt_state import OptState
from evolve.run_types import Timings
from evolve.seeds import episode_seeds
from maps.files import FILE_MODE, atomic_write_json
from maps.mapdata import MapData


def best_ever_generation(rows: list[dict[str, float]], best_fitness: float) -> int:
    """The generation of the optimizer's best-ever team: the first whose best fitness equals it
    (the optimizer keeps the first of equal scores); -1 when no row has it."""
    for row in rows:
        if float(row["fitness_max"]) == best_fitness:
            return int(row["generation"])
    return -1


def write_best(
    run_dir: Path,
    cfg: ExperimentConfig,
    run_seed: int,
    parts: Parts,
    generation: int,
    genome: np.ndarray,
    fitness: float,
) -> None:
    """best.npz: the best team of ``generation`` (the run's last so far)."""
    what = "best team of the generation (first of ties) on that generation's tests"
    write_team(run_dir, cfg, run_seed, parts, rd.BEST_FILE, generation, genome, fitness, what)


def write_best_ever(
    run_dir: Path, cfg: ExperimentConfig, run_seed: int, parts: Parts, state: OptState, generation: int
) -> None:
    """best_ever.npz: the optimizer's best-ever team (``OptState.best_genome``), found in
    ``generation``; none while no finite fitness has been seen. Its bytes depend on (config,
    seed, generations done) only: the genome and fitness come from the optimizer's state, the
    generation from them."""
    if not math.isfinite(state.best_fitness) or generation < 0:
        return
    what = (
        f"best team of generations 0..{state.generation - 1} (the highest fitness of any team, "
        "the first to reach it), on the tests of its generation"
    )
    extra = {"fitness": float(state.best_fitness), "best_of_generations": int(state.generation)}
    genome, fitness = state.best_genome, state.best_fitness
    write_team(run_dir, cfg, run_seed, parts, rd.BEST_EVER_FILE, generation, genome, fitness, what, extra)


def write_team(
    run_dir: Path,
    cfg: ExperimentConfig,
    run_seed: int,
    parts: Parts,
    name: str,
    generation: int,
    genome: np.ndarray,
    fitness: float,
    what: str,
    extra: dict[str, Any] | None = None,
) -> None:
    """Write a team of generation ``generation`` to ``name`` in the run directory: the one
    place a run's genome files (best.npz, best_ever.npz) are built."""
    seeds = episode_seeds(run_seed, generation, parts.tests)
    provenance = {
        "source": "mav-gs evolve",
        "experiment": cfg.name,
        "run_seed": run_seed,
        "generation": int(generation),
        "what": what,
        "episode_seeds": [int(s) for s in seeds],
        "config_sha256": rd.config_sha256(cfg),
        "mavswarm": pv.version("mavswarm"),
        **(extra or {}),
    }
    c = parts.layout
    path = save_genome(
        run_dir / name,
        GenomeFile(
            genome=genome,
            layout=Layout(c.n_in, c.n_hidden, c.n_out),
            experiment=cfg.name,
            fitness=float(fitness),
            provenance=provenance,
            tag_trigger=cfg.network.tag_trigger,
            controller=c.name,
            scenario=parts.evaluator.world.to_record(),  # replay and the swarm fly it by default
        ),
    )
    os.chmod(path, FILE_MODE)


def write_run_json(
    run_dir: Path,
    cfg: ExperimentConfig,
    run_seed: int,
    status: str,
    generations_done: int,
    session: dict[str, Any] | None,
    timings: Timings,
    started: float,
    *,
    keep_old: bool,
    git: Any,
    map_data: MapData | None,
    maps_data: tuple[MapData, ...] | None = None,
) -> None:
    """run.json. ``keep_old``: carry over the existing file's sessions, creation time and map
    record (a resume, or a session under way); ``session``, when given, replaces the last
    session of the same start or is appended. ``maps_data``: every map of ``world.maps``, recorded
    as ``maps`` (a run without world.maps has no such entry)."""
    old = rd.read_run_json(run_dir) if keep_old else None
    sessions = list(old.get("sessions", [])) if old else []
    if session is not None:
        if sessions and sessions[-1].get("started_utc") == session["started_utc"]:
            sessions[-1] = dict(session)
        else:
            sessions.append(dict(session))
    per_gen = timings.total_s / timings.generations if timings.generations else None
    data = {
        "format": rd.RUN_FORMAT,
        "experiment": cfg.name,
        "run_seed": run_seed,
        "status": status,
        "generations_done": int(generations_done),
        "generations": cfg.budget.generations,
        "created_utc": (old or {}).get(
            "created_utc", datetime.fromtimestamp(started, UTC).isoformat(timespec="seconds")
        ),
        "updated_utc": pv.utc_now(),
        "command": sys.argv,
        "versions": pv.versions(),
        "host": pv.host(),
        "git": git,
        "map": pv.map_record(map_data, rd.MAP_FILE if map_is_file(cfg.world.map) else None)
        if map_data is not None
        else (old or {}).get("map"),
        **_maps_entry(cfg, maps_data, old),
        "sessions": sessions,
        "last_session_timing_s": {
            "generations": timings.generations,
            "per_generation": per_gen,
            "ask": timings.ask_s,
            "evaluate": timings.evaluate_s,
            "tell": timings.tell_s,
            "history": timings.history_s,
            "record": timings.record_s,
            "checkpoint": timings.checkpoint_s,
            "agent_steps": timings.agent_steps,
            "agent_steps_per_s": timings.agent_steps / timings.evaluate_s if timings.evaluate_s else None,
        },
    }
    atomic_write_json(run_dir / rd.RUN_FILE, data)


def _maps_entry(cfg: ExperimentConfig, maps_data: tuple[MapData, ...] | None, old: dict | None) -> dict:
    """run.json's ``maps``: a map record per entry of ``world.maps`` (none without the key)."""
    if not cfg.world.maps:
        return {}
    if maps_data is None:
        return {"maps": (old or {}).get("maps")} if (old or {}).get("maps") is not None else {}
    return {
        "maps": [
            pv.map_record(m, rd.map_copy_name(k, True) if map_is_file(v) else None)
            for k, (v, m) in enumerate(zip(cfg.world.maps, maps_data))
        ]
    }

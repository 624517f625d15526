"""Replaying one generation of an evolution run: ``resolve_replay(run_dir, generation, test)``
recomputes generation G from the nearest checkpoint at or below it and returns the best team of G
with the episode seed of test T (a ``ReplaySource``): what ``mav-gs replay DIR --generation G
--test T`` flies. Apart from ``evolve/run_dir.py`` because it runs the trainer, which imports the
run directory's files.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from evolve import trainer
from evolve.run_dir import (
    HISTORY_FILE,
    RunDirError,
    config_sha256,
    iter_checkpoints_desc,
    read_checkpoint,
    read_history,
    read_run_config,
    run_seed_of,
)
from sitl.settings import WorldSettings, world_keys


@dataclass(frozen=True, eq=False)
class ReplaySource:
    """One test of one generation of a run, as ``mav-gs replay`` flies it.

    genome          (G,) float64, the best team of ``generation`` (first of ties), as evaluated
    layout          its controller (autopilot.controller.Controller: name, sizes)
    world           the run's world settings (``evolve.config.world_settings`` of its config)
    seed            the episode seed of test ``test`` in ``generation``
    experiment      the experiment's name
    """

    genome: np.ndarray
    layout: Any  # autopilot.controller.Controller
    world: WorldSettings
    seed: int
    experiment: str
    generation: int = 0
    test: int = 0
    team: int = 0
    fitness: float = math.nan

    # The world keys read off the source (``rs.sonar_beam_deg``, ``rs.tag_trigger``, ...), and two
    # by the names replay's callers have always used.
    def __getattr__(self, name: str) -> Any:
        if name in _WORLD_KEYS:
            return getattr(self.world, name)
        raise AttributeError(name)

    @property
    def map_name(self) -> str:
        return self.world.map

    @property
    def evader_divisor(self) -> float | None:
        return self.world.evader_divisor


_WORLD_KEYS = frozenset(f.name for f in world_keys())


def resolve_replay(run_dir: str | Path, generation: int, test: int) -> ReplaySource:
    """The best team of generation ``generation`` on test ``test`` of the run in ``run_dir``,
    recomputed exactly: the population is rebuilt from the nearest valid checkpoint at or below
    the generation (or from the run seed), then the generation is evaluated as evolution did."""
    run_dir = Path(run_dir)
    cfg = read_run_config(run_dir)
    run_seed = run_seed_of(run_dir)
    rows = read_history(run_dir / HISTORY_FILE) if (run_dir / HISTORY_FILE).is_file() else []
    done = len(rows)
    if int(generation) != generation or not 0 <= generation < max(done, 1) or done == 0:
        have = f"generations 0..{done - 1}" if done else "no generations yet"
        raise RunDirError(f"{run_dir}: --generation {generation} is not in this run ({have})")
    if int(test) != test or not 0 <= test < cfg.budget.tests:
        raise RunDirError(
            f"{run_dir}: --test {test} is not in 0..{cfg.budget.tests - 1} ({cfg.budget.tests} tests)"
        )
    parts = trainer.build_parts(cfg, run_seed)
    state = None
    for _, path in iter_checkpoints_desc(run_dir, at_most=int(generation)):
        try:
            ckpt = read_checkpoint(path)
        except RunDirError:
            continue
        if ckpt.run_seed == run_seed and ckpt.config_sha256 == config_sha256(cfg):
            state = ckpt.state
            break
    if state is None:
        state = parts.optimizer.init()
    while state.generation < generation:
        result = trainer.evaluate_generation(parts, state)
        state = parts.optimizer.tell(state, result.fitness)
    result = trainer.evaluate_generation(parts, state)
    team = result.best_team
    return ReplaySource(
        genome=result.genomes[team].copy(),
        layout=parts.layout,
        world=parts.evaluator_of_test(test).world,  # the map test T flies on (world.maps)
        seed=int(result.seeds[int(test)]),
        experiment=cfg.name,
        generation=int(generation),
        test=int(test),
        team=team,
        fitness=float(result.fitness[team]),
    )

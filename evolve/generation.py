"""The parts of one run and one generation of it: the optimizer a config names, the wired parts
(``build_parts``: evaluator, optimizer, fitness, controller, from (config, run seed) alone), the
evaluation of a generation on its episode seeds, its history.csv row, and the re-flight of a
team with a step trace.

Everyone in generation g is scored on the same ``tests`` episodes, seeded by
``episode_seeds(run_seed, g, tests)``; fitness is higher-is-better. The run that loops over
generations is ``evolve.trainer``; replay re-evaluates generations with these same parts.

Several maps (``world.maps``, M of them): the run has one evaluator per map, and test j of every
generation flies on map j mod M with the seed it has without maps (so with 4 tests on 2 maps each
map gets one test inside its enclosure and one outside). A generation is evaluated as M batches,
one per map in the maps' order, whose episodes are put back in the team-major order of one batch
(episode e = team * tests + test); an episode never depends on its batch, so the result is the
one a single world holding every map would give. Without ``world.maps`` the one evaluator runs
one batch, as before the key existed.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np

from autopilot.controller import Controller, make_controller
from autopilot.network import layout_for
from evolve.config import ExperimentConfig, map_worlds
from evolve.evaluator import BatchEvaluator, Trace
from evolve.fitness import FitnessFn, fitness_for, team_summary
from evolve.library_optimizers import make_library_optimizer
from evolve.opt_state import OptState
from evolve.optimizers import (
    Optimizer,
    PaperGA,
    PaperGAParams,
    VariantC,
    VariantCParams,
)
from evolve.seeds import episode_seeds
from evolve.stats import EpisodeStats
from maps.mapdata import MapData
from sitl.outcome import outcome_from_stats


def make_optimizer(cfg: ExperimentConfig, layout: Controller, run_seed: int) -> Optimizer:
    """The optimizer that ``cfg.optimizer`` names, else the GA of ``cfg.ga``, for genomes of the
    controller ``layout``."""
    ga = cfg.ga
    slices = layout.neuron_slices()
    if cfg.optimizer is not None:
        opt = cfg.optimizer
        return make_library_optimizer(
            opt.name, dict(opt.settings), ga.population, layout.genome_length, slices, run_seed
        )
    if ga.algorithm == "paper":
        params = PaperGAParams(
            pop_size=ga.population,
            n_parents=ga.parents,
            copies=ga.copies,
            p_mutation=ga.mutation_rate,
            mutation_range=ga.mutation_range,
        )
        return PaperGA(params, layout.genome_length, slices, run_seed)
    if ga.algorithm == "variant_c":
        params_c = VariantCParams(
            pop_size=ga.population,
            n_pairs=ga.pairs,
            n_immigrants=ga.immigrants,
            n_mutated_neurons=ga.mutated_neurons,
            mutation_range=ga.mutation_range,
            sigma_scaling=ga.sigma_scaling,
        )
        return VariantC(params_c, layout.genome_length, slices, run_seed)
    raise ValueError(f"unknown ga.algorithm {ga.algorithm!r}")


@dataclass(eq=False)
class Parts:
    """Everything one run wires together, built from (config, run seed) alone."""

    cfg: ExperimentConfig
    run_seed: int
    map_data: MapData  # the first map's
    evaluator: BatchEvaluator  # the first map's: what a run without world.maps has alone
    optimizer: Optimizer
    fitness_fn: FitnessFn
    layout: Controller  # the controller: genome length, neuron slices, spec
    evaluators: tuple[BatchEvaluator, ...] = ()  # one per map of world.maps, in order; () = (evaluator,)

    def __post_init__(self) -> None:
        if not self.evaluators:
            self.evaluators = (self.evaluator,)

    @property
    def tests(self) -> int:
        return self.cfg.budget.tests

    def evaluator_of_test(self, test: int) -> BatchEvaluator:
        """The evaluator (map) that test ``test`` of every generation flies on: map test mod M."""
        return self.evaluators[int(test) % len(self.evaluators)]


def build_parts(cfg: ExperimentConfig, run_seed: int) -> Parts:
    worlds = map_worlds(cfg)
    lay = layout_for(worlds[0].cooperative, cfg.network.hidden, worlds[0].signals)
    layout = make_controller(cfg.network.controller, lay.n_in, lay.n_hidden, lay.n_out)
    evaluators = tuple(BatchEvaluator(w, n_hidden=cfg.network.hidden, controller=layout) for w in worlds)
    evaluator = evaluators[0]
    return Parts(
        cfg=cfg,
        run_seed=int(run_seed),
        map_data=evaluator.map_data,
        evaluator=evaluator,
        optimizer=make_optimizer(cfg, layout, run_seed),
        fitness_fn=fitness_for(
            cfg.fitness.kind,
            cfg.fitness.beta_without_tag,
            cfg.fitness.beta_approached_only,
            cfg.fitness.beta_of,
        ),
        layout=layout,
        evaluators=evaluators,
    )


def evaluate_on_maps(
    evaluators: tuple[BatchEvaluator, ...], genomes: np.ndarray, seeds: np.ndarray
) -> EpisodeStats:
    """Every team of ``genomes`` (T, G) on every seed of ``seeds`` (tests,), test j on
    ``evaluators[j mod M]``: one batch per map, put back in team-major order (module docstring).
    With one evaluator this is its ``evaluate``, unchanged."""
    if len(evaluators) == 1:
        return evaluators[0].evaluate(genomes, seeds)[0]
    seeds = np.asarray(seeds, dtype=np.uint64).ravel()
    tests, m = seeds.shape[0], len(evaluators)
    n_teams = np.atleast_2d(genomes).shape[0]
    parts, order = [], []
    for k, ev in enumerate(evaluators):
        idx = np.arange(k, tests, m)
        parts.append(ev.evaluate(genomes, seeds[idx])[0])  # team-major over this map's tests
        order.append(np.arange(n_teams)[:, None] * tests + idx[None, :])  # their places in the whole
    where = np.concatenate([o.ravel() for o in order])  # episode i of the concatenation goes to where[i]
    inverse = np.empty_like(where)
    inverse[where] = np.arange(where.shape[0])
    return EpisodeStats.concat(parts).take(inverse)


@dataclass(eq=False)
class GenerationResult:
    """One evaluated generation: genomes (T, G), seeds (tests,) uint64, stats of T * tests
    episodes (team-major), fitness (T,) higher-is-better, and the wall time of each part."""

    generation: int
    genomes: np.ndarray
    seeds: np.ndarray
    stats: EpisodeStats
    fitness: np.ndarray
    ask_s: float = 0.0
    evaluate_s: float = 0.0

    @property
    def best_team(self) -> int:
        """Index of the highest fitness (first of ties; NaN counts as worst, as the optimizer ranks)."""
        return int(np.argmax(np.where(np.isnan(self.fitness), -np.inf, self.fitness)))


def evaluate_generation(parts: Parts, state: OptState) -> GenerationResult:
    """Evaluate the population of ``state.generation`` on that generation's episode seeds."""
    t0 = time.perf_counter()
    genomes = parts.optimizer.ask(state)
    t1 = time.perf_counter()
    seeds = episode_seeds(parts.run_seed, state.generation, parts.tests)
    stats = evaluate_on_maps(parts.evaluators, genomes, seeds)
    fitness = np.asarray(parts.fitness_fn(stats, parts.tests), dtype=np.float64)
    t2 = time.perf_counter()
    return GenerationResult(
        state.generation, genomes, seeds, stats, fitness, ask_s=t1 - t0, evaluate_s=t2 - t1
    )


def _nanmean(x: np.ndarray) -> float:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return float(np.nanmean(x)) if np.any(np.isfinite(x)) else math.nan


def history_row(parts: Parts, result: GenerationResult, best_so_far: float) -> dict[str, float | int]:
    """The history.csv row of a generation (columns: ``evolve.run_dir.history_columns``)."""
    summary = team_summary(result.stats, parts.tests)
    best = result.best_team
    row: dict[str, float | int] = {
        "generation": int(result.generation),
        "fitness_max": float(result.fitness[best]),
        "fitness_mean": float(np.mean(result.fitness)),
        "fitness_best_so_far": float(best_so_far),
        "success_pct": float(np.mean(summary["success_pct"])),
    }
    if parts.cfg.world.cooperative:
        row["hit_pct"] = float(np.mean(summary["hit_pct"]))
        row["approach_pct"] = float(np.mean(summary["approach_pct"]))
    tag_min = summary["tag_distance_min_m"]
    row["tag_distance_mean_m"] = _nanmean(summary["tag_distance_mean_m"])
    row["tag_distance_min_m"] = float(np.nanmin(tag_min)) if np.any(np.isfinite(tag_min)) else math.nan
    row["best_team"] = best
    row["best_team_success_pct"] = float(summary["success_pct"][best])
    row["steps_mean"] = float(np.mean(result.stats.steps))
    row["agent_steps"] = int(np.sum(result.stats.end_step, dtype=np.int64))
    return row


def fly_best(
    parts: Parts, genome: np.ndarray, generation: int, test: int = 0
) -> tuple[Trace, dict[str, Any]]:
    """Re-fly ``genome`` on test ``test`` of ``generation`` with a step trace: (trace, outcome dict).
    The episode is the one evolution scored (an episode never depends on its batch), on the map
    of that test (``Parts.evaluator_of_test``)."""
    seed = int(episode_seeds(parts.run_seed, generation, parts.tests)[test])
    evaluator = parts.evaluator_of_test(test)
    stats, trace = evaluator.evaluate(genome[None, :], np.array([seed], dtype=np.uint64), trace_episodes=[0])
    assert trace is not None
    outcome = outcome_from_stats(
        stats, 0, map_name=evaluator.map_data.name, seed=seed, cooperative=parts.cfg.world.cooperative
    )
    outcome["generation"] = int(generation)
    outcome["test"] = int(test)
    return trace, outcome
